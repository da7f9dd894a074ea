"""From a measurement (live result or stored record) to J*(w), the Prony series, J(t) and the
moduli. The numerics are the pure functions of this package; this module only gathers their
inputs and packs the results (the JSON fields of `spmdaq measure/analyze --json`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from spmdaq.analysis.indentation import Indentation, indentation_from_captures
from spmdaq.analysis.lee_radok import ComplianceSpectrum, estimate_complex_compliance_periodic
from spmdaq.analysis.prony_fit import PronyFit, coherence_weights, fit_prony

CREEP_T_MIN = 1 / 4500.0  # s: the upper bound of the measured band (seed, Fig. 4)
CREEP_T_MAX = 6.0  # s: one copy of the record
CREEP_POINTS = 200
FIT_BANDS = 400  # log-spaced bands the spectrum is averaged into for the Prony fit


@dataclass
class AnalysisInputs:
    """Everything the analysis needs, in SI units (deflection and z in m)."""

    sample_rate: float
    copy_length: int
    copies: int
    first: int  # index of the first AI sample answering copy 0
    spring_constant: float
    tip_radius: float
    poisson: float
    band_hz: tuple[float, float]
    prony_terms: int
    d: dict[str, np.ndarray]  # site -> deflection (m), whole capture
    z: dict[str, np.ndarray]  # site -> z sensor (m), whole capture
    ao: dict[str, np.ndarray]  # site -> AO volts
    curves: dict[str, tuple[np.ndarray, np.ndarray]]  # site -> (z, deflection) extension, m


@dataclass
class AnalysisResult:
    indentation: Indentation
    spectrum: ComplianceSpectrum
    fit: PronyFit
    creep_t: np.ndarray
    creep_j: np.ndarray

    def as_json(self) -> dict[str, Any]:
        s = self.fit.series
        return {
            "prony": {"J0": float(s.J0), "Ji": [float(x) for x in s.Ji],
                      "tau_i": [float(x) for x in s.tau_i],
                      "J0_std": float(self.fit.J0_std),
                      "Ji_std": [float(x) for x in self.fit.Ji_std],
                      "tau_std": [float(x) for x in self.fit.tau_std]},
            "creep": {"t": self.creep_t.tolist(), "J": self.creep_j.tolist()},
            "moduli": {"instantaneous": float(s.instantaneous_modulus()),
                       "relaxed": float(s.relaxed_modulus())},
            "band_hz": [float(self.spectrum.band[0]), float(self.spectrum.band[1])],
            "static_indentation": self.indentation.static_indentation,
            "normal_load": self.indentation.normal_load,
            "fit_residual": float(self.fit.residual_rms_relative),
        }


def log_bands(freq: np.ndarray, j: np.ndarray, weights: np.ndarray,
              n_bands: int = FIT_BANDS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weighted averages of the spectrum in log-spaced bands, for the fit.

    A 6 s copy gives ~27 000 bins between 1 Hz and 4.5 kHz, crowded at high frequency; J*
    is smooth on the scale of a band (~1 % in frequency), so averaging loses nothing and
    gives every decade the same say in the fit. Returns (freq Hz, J, summed weights).
    """
    edges = np.geomspace(freq[0], freq[-1] * (1 + 1e-12), n_bands + 1)
    idx = np.clip(np.searchsorted(edges, freq, side="right") - 1, 0, n_bands - 1)
    w = np.where(np.isfinite(weights), weights, 0.0) + 1e-300
    wsum = np.bincount(idx, w, n_bands)
    used = np.bincount(idx, minlength=n_bands) > 0
    f_avg = np.bincount(idx, w * freq, n_bands)[used] / wsum[used]
    j_avg = (np.bincount(idx, w * j.real, n_bands)[used]
             + 1j * np.bincount(idx, w * j.imag, n_bands)[used]) / wsum[used]
    return f_avg, j_avg, wsum[used]


def analyze(inp: AnalysisInputs) -> AnalysisResult:
    """Indentation -> complex compliance (periodic cross-spectral average over the steady
    copies) -> Prony fit weighted by coherence -> creep compliance and moduli."""
    from spmdaq.calibration import contact_point

    L, fs = inp.copy_length, inp.sample_rate
    steady = slice(inp.first + L, inp.first + inp.copies * L)
    # PDMS: a fitted power-law onset (Hertz is biased by creep at finite approach speed);
    # sapphire: linear onset, deflection follows z.
    contact = {"pdms": contact_point(*inp.curves["pdms"], model="power").contact_z,
               "sapphire": contact_point(*inp.curves["sapphire"], model="linear").contact_z}
    ind = indentation_from_captures(
        d_pdms=inp.d["pdms"][steady], d_sapphire=inp.d["sapphire"][steady],
        z_pdms=inp.z["pdms"][steady], z_sapphire=inp.z["sapphire"][steady],
        contact_pdms=contact["pdms"], contact_sapphire=contact["sapphire"],
        spring_constant=inp.spring_constant, ao_pdms=inp.ao["pdms"],
        ao_sapphire=inp.ao["sapphire"])
    spectrum = estimate_complex_compliance_periodic(
        ind.force, ind.indentation, fs, L, inp.tip_radius, inp.poisson, band=inp.band_hz)
    weights = coherence_weights(spectrum.coherence, spectrum.n_averages)
    f_fit, j_fit, w_fit = log_bands(spectrum.freq_hz, spectrum.J, weights)
    fit = fit_prony(f_fit, j_fit, n_terms=inp.prony_terms,
                    weights=w_fit if np.all(np.isfinite(w_fit)) and np.any(w_fit) else None)
    t = np.geomspace(CREEP_T_MIN, CREEP_T_MAX, CREEP_POINTS)
    return AnalysisResult(ind, spectrum, fit, t, fit.series.creep_compliance(t))


def inputs_from_result(result, cfg: dict) -> AnalysisInputs:
    """Inputs from a live MeasurementResult of the broadband plan."""
    cal = result.calibration
    zscale = cfg["calibration"]["z_sensor_nm_per_volt"] * 1e-9
    lay = result.layout
    d = {s: c["deflection"] * cal.invols for s, c in result.captures.items()}
    z = {s: c["zsensor"] * zscale for s, c in result.captures.items()}
    ao = {s: c["ao"] for s, c in result.captures.items()}
    curves = {}
    for site, fc in result.force_curves.items():
        ext = fc.extension
        curves[site] = (fc.z[ext], fc.deflection_volts[ext] * cal.invols)
    a = cfg["analysis"]
    return AnalysisInputs(cfg["measure"]["sample_rate"], lay["copy_length"], lay["copies"],
                          lay["preroll"] + lay["latency"], cal.spring_constant,
                          a["tip_radius"], a["poisson"], tuple(a["band_hz"]),
                          a["prony_terms"], d, z, ao, curves)


def inputs_from_record(reader) -> AnalysisInputs:
    """Inputs from a stored run record (`spmdaq.record.open_record`)."""
    cfg = reader.config["measurement"]
    calib = reader["calibration"].attrs
    invols = float(calib["invols_nm_per_volt"]) * 1e-9
    zscale = cfg["calibration"]["z_sensor_nm_per_volt"] * 1e-9
    d, z, ao, curves = {}, {}, {}, {}
    lay = None
    for site in ("pdms", "sapphire"):
        group = f"capture/{site}"
        if group not in reader:
            raise ValueError(f"the record has no {group}: the measurement did not get that "
                             "far (see its step log)")
        cap = reader[group]
        lay = cap.attrs
        d[site] = cap["deflection"] * invols
        z[site] = cap["zsensor"] * zscale
        ao[site] = cap["ao"]
        fc = reader[cap.attrs.get("force_curve") or f"approach/{site}/force_curve"]
        ext = slice(int(fc.attrs["extend_start"]), int(fc.attrs["extend_stop"]))
        curves[site] = (fc["z"][ext], fc["deflection"][ext] * invols)
    a = cfg["analysis"]
    return AnalysisInputs(cfg["measure"]["sample_rate"], int(lay["copy_length"]),
                          int(lay["copies"]), int(lay["preroll"]) + int(lay["latency"]),
                          float(calib["spring_constant"]), a["tip_radius"], a["poisson"],
                          tuple(a["band_hz"]), a["prony_terms"], d, z, ao, curves)


def analyze_record(path) -> dict[str, Any]:
    """`spmdaq analyze`: re-analyse a stored record offline (the record is not changed)."""
    from spmdaq.record import open_record

    with open_record(path) as reader:
        inputs = inputs_from_record(reader)
    return analyze(inputs).as_json()


def record_analysis(record, res: AnalysisResult) -> None:
    sp = res.spectrum
    record.write_arrays("analysis", {
        "freq": sp.freq_hz, "J_real": sp.J.real, "J_imag": sp.J.imag,
        "coherence": sp.coherence, "creep_t": res.creep_t, "creep_J": res.creep_j,
        "indentation": res.indentation.indentation, "force": res.indentation.force},
        units={"freq": "Hz", "J_real": "1/Pa", "J_imag": "1/Pa", "coherence": "1",
               "creep_t": "s", "creep_J": "1/Pa", "indentation": "m", "force": "N"},
        attrs={"static_indentation": res.indentation.static_indentation,
               "contact_pdms": res.indentation.contact_pdms,
               "contact_sapphire": res.indentation.contact_sapphire})
    record.write_json("analysis", "result", res.as_json())


def analyze_result(result, cfg: dict, *, record=None, reporter=None) -> dict[str, Any]:
    """Analyse a live measurement; record and return the JSON fields."""
    if reporter is not None:
        reporter("analysis", "analysis: complex compliance and Prony fit")
    res = analyze(inputs_from_result(result, cfg))
    if record is not None:
        record_analysis(record, res)
    return res.as_json()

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
    fit = fit_prony(spectrum.freq_hz, spectrum.J, n_terms=inp.prony_terms,
                    weights=weights if np.all(np.isfinite(weights)) else None)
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

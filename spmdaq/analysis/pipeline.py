"""From a measurement (live result or stored record) to J*(w), the fitted model, J(t) with
its uncertainty and the moduli. The numerics are `spmdaq.analysis.point.analyze_point`
(pure, also what a map calls per pixel); this module only gathers its inputs and packs and
records the results (the JSON fields of `spmdaq measure/analyze --json`). Records and results
come in as objects (a `spmdaq.record` reader or writer, a plan's result): this module opens
no file; `spmdaq.measure.offline` does that for `spmdaq analyze`."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from spmdaq.analysis.point import (
    CREEP_POINTS,
    CREEP_T_MAX,
    CREEP_T_MIN,
    AnalysisSettings,
    CaptureLayout,
    PointCalibration,
    PointResult,
    SiteData,
    analyze_point,
    log_bands,
)
from spmdaq.calibration.chain import calibrated_config

__all__ = ["CREEP_POINTS", "CREEP_T_MAX", "CREEP_T_MIN", "PointInputs", "analyze",
           "analyze_result", "calibration_from_attrs", "inputs_from_record",
           "inputs_from_result", "log_bands", "record_analysis", "with_analysis", "drive_mark",
           "drive_mark_from_record", "drive_mark_from_result"]

SAMPLE, REFERENCE = "pdms", "sapphire"  # the record's site names of the seed's method


class PointInputs:
    """Everything `analyze_point` takes, gathered from a result or a record."""

    def __init__(self, sample: SiteData, reference: SiteData, layout: CaptureLayout,
                 calibration: PointCalibration, settings: AnalysisSettings) -> None:
        self.sample, self.reference = sample, reference
        self.layout, self.calibration, self.settings = layout, calibration, settings


def calibration_from_attrs(attrs: Mapping[str, Any], cfg: Mapping[str, Any],
                           thermal_attrs: Mapping[str, Any] | None = None) -> PointCalibration:
    """PointCalibration from the record's /calibration attributes (resonance and Q from
    them, else /calibration/thermal, else calibration.resonance_hz / quality_factor)."""
    c = cfg.get("calibration", {})
    th = thermal_attrs or {}

    def get(name, default=float("nan")):
        for src in (attrs, th):
            if name in src:
                return float(src[name])
        return float(default)

    source = str(attrs.get("source", "configured"))
    return PointCalibration(
        spring_constant=float(attrs["spring_constant"]),
        invols=float(attrs["invols_nm_per_volt"]) * 1e-9,
        resonance_hz=get("resonance_hz", c.get("resonance_hz", float("nan"))),
        quality_factor=get("quality_factor", c.get("quality_factor", float("nan"))),
        spring_constant_rel_std=get("spring_constant_rel_std", 0.0),
        invols_rel_std=get("invols_rel_std", 0.0),
        resonance_rel_std=get("resonance_rel_std", 0.0),
        quality_factor_rel_std=get("quality_factor_rel_std", 0.0),
        thermal=source == "calibrated", chain=chain_attrs(attrs))


def chain_attrs(attrs: Mapping[str, Any]) -> tuple[tuple[str, Any], ...]:
    """The /calibration attributes the uncertainty chain reads (spmdaq.calibration.chain:
    its inputs' relative stds, the tip fit's sensitivities `*_sens_*`, "source")."""
    from spmdaq.calibration.chain import CORRELATION, INPUTS

    keep = set(INPUTS.values()) | {"source", CORRELATION}
    return tuple(sorted((str(k), v if isinstance(v, str) else float(v))
                        for k, v in attrs.items()
                        if k in keep or "_sens_" in str(k)))


def _layout(cfg: Mapping[str, Any], lay: Mapping[str, Any]) -> CaptureLayout:
    return CaptureLayout(float(cfg["measure"]["sample_rate"]), int(lay["copy_length"]),
                         int(lay["copies"]), int(lay["preroll"]) + int(lay["latency"]))


def inputs_from_result(result, cfg: dict) -> PointInputs:
    """Inputs from a live MeasurementResult of the broadband plan."""
    cal = result.calibration
    cfg = calibrated_config(cfg, cal.record_attrs())  # calibrated z scale and tip
    zscale = cfg["calibration"]["z_sensor_nm_per_volt"] * 1e-9
    sites = {}
    for site in (SAMPLE, REFERENCE):
        c = result.captures[site]
        fc = result.force_curves[site]
        after = result.force_curves.get(f"{site}_after")  # drift (issue 21)
        sites[site] = SiteData(
            c["deflection"] * cal.invols, c["zsensor"] * zscale, c["ao"], np.asarray(fc.z),
            fc.deflection_volts * cal.invols, (fc.extend_start, fc.extend_stop),
            after_curve=None if after is None else (
                np.asarray(after.z), after.deflection_volts * cal.invols,
                (after.extend_start, after.extend_stop)),
            counters=(int(getattr(fc, "first_counter", -1)),
                      int(getattr(result, "capture_counters", {}).get(site, -1)),
                      int(getattr(after, "first_counter", -1))))
    pc = calibration_from_attrs(cal.record_attrs(), cfg)
    return PointInputs(sites[SAMPLE], sites[REFERENCE], _layout(cfg, result.layout), pc,
                       AnalysisSettings.from_config(cfg))


def inputs_from_record(reader, cfg: dict | None = None) -> PointInputs:
    """Inputs from a stored run record (`spmdaq.record.open_record`); `cfg` overrides the
    record's measurement config (e.g. other [analysis] settings)."""
    cfg = cfg or reader.config["measurement"]
    calib = reader.attrs("calibration")
    cfg = calibrated_config(cfg, calib)  # calibrated z scale and tip (spmdaq.calibration.chain)
    thermal = reader.attrs("calibration/thermal") if "calibration/thermal" in reader else {}
    invols = float(calib["invols_nm_per_volt"]) * 1e-9
    zscale = cfg["calibration"]["z_sensor_nm_per_volt"] * 1e-9
    sites, lay = {}, None
    for site in (SAMPLE, REFERENCE):
        group = f"capture/{site}"
        if group not in reader:
            raise ValueError(f"the record has no {group}: the measurement did not get that "
                             "far (see its step log)")
        cap = reader[group]
        lay = cap.attrs
        fc_group = cap.attrs.get("force_curve") or f"approach/{site}/force_curve"
        fc = reader[fc_group]
        # the force curve after the capture, for the drift of the contact (issue 21)
        after = reader[f"{fc_group}_after"] if f"{fc_group}_after" in reader else None
        sites[site] = SiteData(
            np.asarray(cap["deflection"]) * invols, np.asarray(cap["zsensor"]) * zscale,
            np.asarray(cap["ao"]), np.asarray(fc["z"]), np.asarray(fc["deflection"]) * invols,
            (int(fc.attrs["extend_start"]), int(fc.attrs["extend_stop"])),
            after_curve=None if after is None else (
                np.asarray(after["z"]), np.asarray(after["deflection"]) * invols,
                (int(after.attrs["extend_start"]), int(after.attrs["extend_stop"]))),
            counters=(int(fc.attrs.get("first_counter", -1)),
                      int(cap.attrs.get("first_counter", -1)),
                      int(after.attrs.get("first_counter", -1)) if after is not None else -1))
    return PointInputs(sites[SAMPLE], sites[REFERENCE], _layout(cfg, lay),
                       calibration_from_attrs(calib, cfg, thermal),
                       AnalysisSettings.from_config(cfg))


def analyze(inp: PointInputs) -> PointResult:
    """analyze_point on the gathered inputs; a failed analysis is a ValueError (one line).
    The FFTs are numpy's (bit-equal to scipy.fft's single-threaded ones; scipy.fft's
    import, ~0.2 s, cost more than its threads saved on a record's 2-row transforms)."""
    res = analyze_point(inp.sample, inp.reference, layout=inp.layout,
                        calibration=inp.calibration, settings=inp.settings)
    if not res.ok:
        raise ValueError(res.status.removeprefix("failed: "))
    return res


def with_analysis(cfg: dict, analysis_cfg: Mapping[str, Any] | None) -> dict:
    """A copy of the measurement config `cfg` whose [analysis] and [calibration] tables are
    updated from `analysis_cfg` (`cfg` itself when there is nothing to change)."""
    if not analysis_cfg:
        return cfg
    import copy

    out = copy.deepcopy(cfg)
    for table in ("analysis", "calibration"):
        if table in analysis_cfg:
            out.setdefault(table, {}).update(analysis_cfg[table])
    return out


def record_analysis(record, res: PointResult) -> None:
    record.write_arrays("analysis", {
        "freq": res.freq_hz, "J_real": res.J.real, "J_imag": res.J.imag,
        "coherence": res.coherence, "creep_t": res.creep_t, "creep_J": res.creep_J,
        "creep_J_std": res.creep_J_std,
        "indentation": res.indentation, "force": res.force},
        units={"freq": "Hz", "J_real": "1/Pa", "J_imag": "1/Pa", "coherence": "1",
               "creep_t": "s", "creep_J": "1/Pa", "creep_J_std": "1/Pa", "indentation": "m",
               "force": "N"},
        attrs={"static_indentation": res.static_indentation,
               "contact_pdms": res.contact_sample,
               "contact_sapphire": res.contact_reference,
               "adhesion_force": res.adhesion_force})
    record.write_json("analysis", "result", res.as_json())


def drive_mark(drive_limited: bool, in_band_error: float, reachable_error: float,
               limited_freq_hz: np.ndarray | None = None) -> dict[str, Any]:
    """The `drive` field of the analysis JSON: whether MIIC's drive was limited by the AO
    (issue 22), the in-band tracking error it reached against the target and against what
    the limits allow (fractions), and the band (Hz) of the bins the limits cut. A
    drive-limited result had less excitation in those bins than designed: its coherence
    weights there are lower, and a consumer weighting results against each other should use
    this mark."""
    f = np.asarray(limited_freq_hz if limited_freq_hz is not None else [], dtype=float)
    return {"drive_limited": bool(drive_limited),
            "in_band_error": float(in_band_error),
            "reachable_error": float(reachable_error),
            "limited_bins": int(f.size),
            "limited_band_hz": [float(f.min()), float(f.max())] if f.size else None}


def analyze_result(result, cfg: dict, *, record=None, reporter=None) -> dict[str, Any]:
    """Analyse a live measurement; record and return the JSON fields."""
    if reporter is not None:
        reporter("analysis", "analysis: complex compliance and model fit")
    res = analyze(inputs_from_result(result, cfg))
    if record is not None:
        record_analysis(record, res)
    out = res.as_json()
    out["drive"] = drive_mark_from_result(result)
    return out


def drive_mark_from_result(result) -> dict[str, Any]:
    """`drive_mark` of a live measurement (a MeasurementResult): the same fields as
    `drive_mark_from_record` gives for its record."""
    return drive_mark(getattr(result, "miic_drive_limited", False),
                      getattr(result, "miic_in_band_error", float("nan")),
                      getattr(result, "miic_reachable_error", float("nan")),
                      getattr(result, "miic_limited_freq_hz", None))


def drive_mark_from_record(reader) -> dict[str, Any] | None:
    """`drive_mark` from a record's /miic/limits group (None for a record without it)."""
    if "miic/limits" not in reader:
        return None
    g = reader["miic/limits"]
    a = g.attrs
    return drive_mark(bool(a.get("drive_limited", False)),
                      float(a.get("in_band_error", float("nan"))),
                      float(a.get("reachable_error", float("nan"))),
                      np.asarray(g["frequency"]) if "frequency" in g else None)

"""The seed paper's broadband measurement as a plan (no I/O: it yields `Msg`s).

calibrate (sapphire force curve -> deflection sensitivity; free thermal noise -> spring
constant) -> approach PDMS to the normal load, force curve -> MIIC: probe, then triggered
finite runs of the cascaded record until the tracking error is small -> play the converged
drive on PDMS -> park the drive at 0 V, retract -> stage to sapphire -> approach to the same
normal load, force curve -> play the same drive -> park, retract.

Every run is a finite, target-triggered run counted in samples, so the same seed gives the
same record.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from spmdaq import calibration as cal
from spmdaq.calibration.chain import budget as calibration_budget
from spmdaq.calibration.chain import calibrated_config
from spmdaq.calibration.chain import covariance as calibration_covariance
from spmdaq.miic import (
    DriveLimitError,
    DriveLimits,
    MiicLearner,
    Step,
    choose_alpha,
    estimate_frequency_response,
)
from spmdaq.plans import calibration_steps as steps
from spmdaq.plans.msg import Plan, msg
from spmdaq.plans.resume import ResumeState
from spmdaq.protocol.errors import SpmdaqError
from spmdaq.signals import band_limited_white_noise, design_excitation

BOTH = ("deflection", "zsensor")
TAIL = 16  # samples of periodic continuation after the last copy (covers the latency)


class MeasurementError(SpmdaqError, RuntimeError):
    """The measurement cannot go on (lost contact, approach failed, MIIC diverged, ...)."""


@dataclass
class Calibration:
    """Spring constant (N/m) and deflection sensitivity (nm/V), and where they came from."""

    spring_constant: float
    invols_nm_per_volt: float
    source: str  # "calibrated" or "configured"
    thermal: Any = None
    invols_fit: Any = None
    resonance_hz: float = float("nan")  # free resonance (thermal fit, or configured)
    quality_factor: float = float("nan")
    uncertainty: dict = field(default_factory=dict)  # relative std: <name>_rel_std -> value
    # the rest of the chain (docs/record-format.md, /calibration): z-sensor scale, tip, their
    # sources and the tip fit's sensitivities
    chain: dict = field(default_factory=dict)

    @property
    def invols(self) -> float:
        """Deflection sensitivity in m/V."""
        return self.invols_nm_per_volt * 1e-9

    def set_chain(self, attrs: dict[str, Any]) -> None:
        """Take the chain's attributes (z sensor, tip, elementary uncertainties) and set the
        marginal relative stds spring_constant_rel_std and invols_rel_std through it."""
        for key, value in attrs.items():
            (self.uncertainty if str(key).endswith("_rel_std") else self.chain)[key] = value
        rel = calibration_budget(self.record_attrs()).rel_std()
        self.uncertainty["spring_constant_rel_std"] = rel["spring_constant"]
        self.uncertainty["invols_rel_std"] = rel["invols"]
        self.uncertainty["z_sensor_rel_std"] = rel["z_sensor"]
        self.uncertainty["tip_radius_rel_std"] = rel["tip_radius"]
        self.uncertainty["tip_half_angle_rel_std"] = rel["tip_half_angle"]

    def record_attrs(self) -> dict[str, Any]:
        """The /calibration attributes (also what a resumed run reads back)."""
        return {"source": self.source, "spring_constant": self.spring_constant,
                "invols_nm_per_volt": self.invols_nm_per_volt,
                "resonance_hz": self.resonance_hz, "quality_factor": self.quality_factor,
                **self.chain, **self.uncertainty}

    @classmethod
    def from_attrs(cls, a: dict) -> Calibration:
        """From /calibration attributes (a resumed run); missing resonance/Q stay NaN."""
        unc = {k: float(v) for k, v in a.items() if str(k).endswith("_rel_std")}
        base = {"source", "spring_constant", "invols_nm_per_volt", "resonance_hz",
                "quality_factor", "covariance_names", "invols_r2"}
        chain = {str(k): (v if isinstance(v, str) else float(v)) for k, v in a.items()
                 if k not in base and not str(k).endswith("_rel_std")
                 and isinstance(v, str | int | float | np.floating | np.integer)}
        return cls(float(a["spring_constant"]), float(a["invols_nm_per_volt"]),
                   str(a["source"]), resonance_hz=float(a.get("resonance_hz", float("nan"))),
                   quality_factor=float(a.get("quality_factor", float("nan"))),
                   uncertainty=unc, chain=chain)


@dataclass
class ForceCurve:
    site: str
    ao: np.ndarray  # V
    z: np.ndarray  # m, z sensor
    deflection_volts: np.ndarray  # V
    extend_start: int  # index where the extension (re-approach) begins
    extend_stop: int  # index where it ends (the most extended point)
    group: str = ""  # where the record keeps it
    first_counter: int = -1  # sample counter of its first AI sample (-1: unknown)

    @property
    def extension(self) -> slice:
        return slice(self.extend_start, self.extend_stop)


@dataclass
class MeasurementResult:
    calibration: Calibration
    excitation: Any
    miic_steps: list[Step] = field(default_factory=list)
    miic_recorded: list[dict] = field(default_factory=list)  # trials of an earlier session
    miic_verdict: str = ""
    # issue 22: the drive limits bound; the in-band error the best drive reached against z_d
    # and against what the limits let it reach (weight the result by these)
    miic_drive_limited: bool = False
    miic_in_band_error: float = float("nan")
    miic_reachable_error: float = float("nan")
    # the frequencies (Hz) of the bins the limits cut (the /miic/limits `frequency` dataset)
    miic_limited_freq_hz: np.ndarray | None = None
    drive: np.ndarray | None = None  # V, one copy of the converged drive
    force_curves: dict[str, ForceCurve] = field(default_factory=dict)
    capture_counters: dict[str, int] = field(default_factory=dict)  # site -> first counter
    captures: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    layout: dict[str, int] = field(default_factory=dict)  # preroll, copy_length, copies, ...


def ramp(start: float, end: float, n: int) -> np.ndarray:
    """Raised-cosine ramp of n samples from `start` to `end` (V), both ends with zero slope."""
    if n <= 0:
        return np.zeros(0)
    s = 0.5 - 0.5 * np.cos(np.pi * np.arange(1, n + 1) / n)
    return start + (end - start) * s


def trial_waveform(u_copy: np.ndarray, copies: int, hold: float, preroll: int) -> np.ndarray:
    """AO volts of one trial: ramp from `hold` to u[0], `copies` copies, a short tail."""
    return np.concatenate([ramp(hold, u_copy[0], preroll), np.tile(u_copy, copies),
                           u_copy[:TAIL]])


def copies_of(deflection_volts: np.ndarray, *, preroll: int, copy_length: int, copies: int,
              latency: int) -> np.ndarray:
    """The AI samples that answer the copies of a trial (AI n answers AO n - latency)."""
    start = preroll + latency
    out = deflection_volts[start:start + copies * copy_length]
    if len(out) != copies * copy_length:
        raise MeasurementError("capture is shorter than the trial it answers")
    return out


def _params(cfg: dict) -> dict[str, Any]:
    m, ex = cfg["measure"], cfg["excitation"]
    fs = m["sample_rate"]
    return {"fs": fs, "preroll": int(round(ex["preroll"] * fs)), "copies": ex["copies"],
            "normal_load": m["normal_load"], "seed": m["seed"]}


def force_curve(site: str, cfg: dict, latency: int, stretch: float = 1.0) -> Plan:
    """Retract the sample with the piezo past contact and extend back to the setpoint
    (`stretch` x the configured retract, at the same speed)."""
    c = cfg["calibration"]
    fs = cfg["measure"]["sample_rate"]
    ao = cal.force_curve_waveform(fs, retract_volts=c["force_curve_retract_volts"] * stretch,
                                  duration=c["force_curve_duration"] * stretch,
                                  overshoot_volts=c["force_curve_overshoot_volts"],
                                  dwell=c.get("force_curve_dwell", 0.0))
    extend_start = cal.extension_start(ao, latency_samples=latency)
    extend_stop = int(np.argmax(ao)) + latency
    capture = yield msg("run", ao, BOTH)
    z = capture.volts["zsensor"] * c["z_sensor_nm_per_volt"] * 1e-9
    return ForceCurve(site, ao, z, capture.volts["deflection"], extend_start, extend_stop,
                      first_counter=int(getattr(capture, "first_counter", -1)))


def approach(site: str, cfg: dict, latency: int, group: str | None = None) -> Plan:
    """Coarse approach on `site` to the normal-load setpoint, then a force curve, recorded
    under `group` (default approach/<site>)."""
    group = group or f"approach/{site}"
    a = cfg["approach"]
    reached = yield msg("approach", cfg["measure"]["normal_load"], a["max_travel"])
    if not reached:
        raise MeasurementError(f"approach on {site} did not reach the "
                               f"{cfg['measure']['normal_load'] * 1e9:g} nm setpoint within "
                               f"{a['max_travel'] * 1e6:g} um of travel")
    curve = yield from force_curve(site, cfg, latency)
    # a deep indent (stiff lever, sharp tip, soft sample) may keep the tip in contact over
    # the whole retract: no free baseline, no contact point. Retract further (same speed)
    # while the AO range allows.
    stretch = 1.0
    while not _has_free_baseline(curve):
        stretch *= RETRACT_STRETCH
        volts = cfg["calibration"]["force_curve_retract_volts"] * stretch
        if volts > -cfg["measure"]["ao_min"]:
            raise MeasurementError(
                f"the force curve on {site} never frees the tip, even retracted "
                f"{volts / RETRACT_STRETCH:g} V: lower measure.normal_load")
        yield msg("progress", "warning", f"force curve on {site}: the tip stayed in contact; "
                  f"retracting {volts:g} V")
        curve = yield from force_curve(site, cfg, latency, stretch)
    curve.group = f"{group}/force_curve"
    yield _record_curve(curve)
    yield msg("checkpoint", group.replace("/", "_"))
    return curve


def _record_curve(curve: ForceCurve):
    """The message that keeps `curve` in the record, in its group."""
    return msg("record", curve.group, {"ao": curve.ao, "z": curve.z,
                                       "deflection": curve.deflection_volts},
               attrs={"extend_start": curve.extend_start, "extend_stop": curve.extend_stop,
                      "site": curve.site, "first_counter": curve.first_counter},
               units={"ao": "V", "z": "m", "deflection": "V"})


def force_curve_after(site: str, cfg: dict, latency: int, result: MeasurementResult) -> Plan:
    """A force curve right after the capture on `site`, recorded next to the approach's
    (`<its group>_after`): the tip-sample drift over MIIC's minutes moves the contact point
    by nanometres, and the analysis interpolates it between the two curves to the capture
    (`spmdaq.calibration.drift_interpolated_contact`, docs/analysis.md)."""
    before = result.force_curves.get(site)
    curve = yield from force_curve(site, cfg, latency)
    base = before.group if before is not None and before.group else \
        f"approach/{site}/force_curve"
    curve.group = f"{base}_after"
    yield _record_curve(curve)
    result.force_curves[f"{site}_after"] = curve


#: Factor by which `approach` lengthens a force curve that never freed the tip.
RETRACT_STRETCH = 1.6


def _has_free_baseline(curve: ForceCurve) -> bool:
    """Whether the extension starts out of contact: over its first FREE_FRACTION of z the
    deflection is flat (slope below FREE_SLOPE of the in-contact slope over its last 30 %)."""
    ext = curve.extension
    z, d = curve.z[ext], curve.deflection_volts[ext]
    if z.size < 50 or not z[-1] > z[0]:
        return True  # not judged here: the analysis reports a bad curve
    lo = z <= z[0] + FREE_FRACTION * (z[-1] - z[0])
    hi = z >= z[-1] - 0.3 * (z[-1] - z[0])
    if np.count_nonzero(lo) < 10 or np.count_nonzero(hi) < 10:
        return True
    s_lo = np.polyfit(z[lo], d[lo], 1)[0]
    s_hi = np.polyfit(z[hi], d[hi], 1)[0]
    return not s_hi > 0 or abs(s_lo) < FREE_SLOPE * s_hi


#: `_has_free_baseline`: the start of the extension that must be free, and how flat.
FREE_FRACTION = 0.08
FREE_SLOPE = 0.15


def calibrate(cfg: dict, latency: int, resume: ResumeState | None = None) -> Plan:
    """The calibration chain (docs/calibration.md): the z sensor on the step standard, the
    deflection sensitivity on sapphire, the thermal-noise spring constant, the tip on the
    reference elastomer. A standard's step runs where the stage offers its site (else the
    nominal value with its prior); calibration.skip keeps the configured k and invols."""
    c = cfg["calibration"]
    resume = resume or ResumeState()
    if resume.calibration is not None:
        yield msg("progress", "step", f"calibration: taken from the {resume.origin}")
        result = Calibration.from_attrs(resume.calibration)
        yield msg("sensitivity", result.invols_nm_per_volt)
        if not resume.recorded:  # handed in: the record keeps what the run used
            yield msg("record", "calibration", {}, attrs=result.record_attrs())
            yield msg("checkpoint", "calibration")
            yield msg("move_to", "pdms")
        return result
    # approaches before the calibration convert their load with the configured sensitivity
    yield msg("sensitivity", c["invols_nm_per_volt"])
    sites = yield msg("sites")
    if c["zsensor"] and steps.sites_offered(sites, c["step_site"]):
        chain = yield from steps.zsensor_step(cfg, latency, resume.group)
    else:
        chain = steps.nominal_zsensor(cfg)
    zcfg = calibrated_config(cfg, chain)  # the force curves below read z with the new scale
    if c["skip"]:
        result = Calibration(c["spring_constant"], c["invols_nm_per_volt"], "configured",
                             resonance_hz=c.get("resonance_hz", float("nan")),
                             quality_factor=c.get("quality_factor", float("nan")))
        chain.update({"spring_constant_prior_rel_std": c["spring_constant_uncertainty"],
                      "invols_prior_rel_std": c["invols_uncertainty"]})
    else:
        result = yield from sensitivity_and_thermal(zcfg, latency, resume)
        chain.update(result.uncertainty)
    if c["tip"] and steps.sites_offered(sites, c["tip_site"]):
        chain.update((yield from steps.tip_step(
            zcfg, latency, spring_constant=result.spring_constant,
            invols_nm_per_volt=result.invols_nm_per_volt,
            z_sensor_nm_per_volt=chain["z_sensor_nm_per_volt"], group=resume.group)))
    else:
        chain.update(steps.nominal_tip(cfg))
    result.set_chain(chain)
    names, cov = calibration_covariance(result.record_attrs())
    yield msg("record", "calibration", {"covariance": cov},
              attrs={**result.record_attrs(), "covariance_names": list(names),
                     "invols_r2": getattr(result.invols_fit, "r2", float("nan"))})
    yield msg("checkpoint", "calibration")
    yield msg("move_to", "pdms")
    return result


def sensitivity_and_thermal(cfg: dict, latency: int, resume: ResumeState | None = None
                            ) -> Plan:
    """Deflection sensitivity on sapphire, then the thermal-noise spring constant; returns a
    Calibration whose `uncertainty` holds the elementary shares (docs/calibration.md)."""
    inv, invols_rel = yield from sensitivity_step(cfg, latency, resume)
    yield msg("retract", cfg["approach"]["retract_distance"])
    thermal, shares = yield from thermal_step(cfg, inv.invols_nm_per_volt)
    return Calibration(thermal.spring_constant, inv.invols_nm_per_volt, "calibrated",
                       thermal, inv, resonance_hz=thermal.resonance_hz,
                       quality_factor=thermal.quality_factor,
                       uncertainty={**shares, "invols_fit_rel_std": invols_rel})


def sensitivity_step(cfg: dict, latency: int, resume: ResumeState | None = None) -> Plan:
    """Deflection sensitivity from the sapphire force curve (z from the z sensor at
    calibration.z_sensor_nm_per_volt); returns (InvolsFit, relative std of the slope fit).
    Later approaches convert their load with it."""
    resume = resume or ResumeState()
    yield msg("progress", "step", "calibration: deflection sensitivity on sapphire")
    yield msg("move_to", "sapphire")
    curve = yield from approach("sapphire", cfg, latency,
                                group=resume.group("calibration/sapphire"))
    ext = curve.extension
    inv = cal.invols_from_force_curve(curve.z[ext], curve.deflection_volts[ext])
    yield msg("sensitivity", inv.invols_nm_per_volt)  # later approaches: the calibrated one
    n_inv, r2 = max(getattr(inv, "n_points", 3), 3), min(getattr(inv, "r2", 1.0), 1.0)
    invols_rel = float(np.sqrt(max(1.0 - r2, 0.0) / (max(r2, 1e-12) * (n_inv - 2))))
    return inv, invols_rel


def thermal_step(cfg: dict, invols_nm_per_volt: float) -> Plan:
    """Thermal noise of the free (retracted) lever -> spring constant with the optical-lever
    factor calibration.thermal_correction and the AI filter in the model; records
    calibration/thermal and returns (ThermalFit, elementary relative stds: fit, lever model,
    temperature, resonance, Q)."""
    c = cfg["calibration"]
    yield msg("progress", "step", "calibration: thermal noise of the free cantilever")
    fs = cfg["measure"]["sample_rate"]
    n = int(round(c["thermal_duration"] * fs))
    capture = yield msg("run", np.zeros(n), ("deflection",))
    d = capture.volts["deflection"] * float(invols_nm_per_volt) * 1e-9
    thermal = cal.thermal_spring_constant(d, fs, c["temperature"],
                                          correction=c["thermal_correction"],
                                          ai_filter_hz=c.get("ai_filter_hz", 0.0),
                                          ai_filter_order=c.get("ai_filter_order", 4))
    thermal_std = cal.thermal_fit_std(thermal)
    yield msg("record", "calibration/thermal",
              {"deflection": capture.volts["deflection"], "freq": thermal.freq_hz,
               "psd": thermal.psd},
              attrs={"spring_constant": thermal.spring_constant,
                     "resonance_hz": thermal.resonance_hz,
                     "quality_factor": thermal.quality_factor,
                     "correction": thermal.correction, "temperature": c["temperature"],
                     "invols_nm_per_volt": float(invols_nm_per_volt)},
              units={"deflection": "V", "freq": "Hz", "psd": "m^2/Hz"})
    return thermal, {"spring_constant_fit_rel_std": thermal_std["spring_constant"],
                     "lever_model_rel_std": c["lever_model_uncertainty"],
                     "temperature_rel_std": c["temperature_uncertainty"] / c["temperature"],
                     "resonance_rel_std": thermal_std["resonance_hz"],
                     "quality_factor_rel_std": thermal_std["quality_factor"]}


def park(hold: float, cfg: dict) -> Plan:
    """Ramp the drive from `hold` to 0 V (the approach reference)."""
    n = max(int(round(cfg["excitation"]["preroll"] * cfg["measure"]["sample_rate"])), 2)
    yield msg("run", ramp(hold, 0.0, n), ("deflection",))


def learn(cfg: dict, calib: Calibration, result: MeasurementResult, latency: int,
          resume: ResumeState | None = None) -> Plan:
    """MIIC on the current site: probe, then iterate Eq. 1 until converged. A resumed run
    reuses the recorded probe and goes on from the last recorded drive."""
    resume = resume or ResumeState()
    p = _params(cfg)
    ex, mi = cfg["excitation"], cfg["miic"]
    exc = design_excitation(sample_rate=p["fs"], duration=ex["duration"],
                            cutoff_hz=ex["cutoff_hz"], rms=ex["rms"],
                            normal_load=p["normal_load"], copies=p["copies"], seed=p["seed"])
    result.excitation = exc
    zd = exc.copy
    L = len(zd)
    layout = {"preroll": p["preroll"], "copy_length": L, "copies": p["copies"],
              "latency": latency, "tail": TAIL}
    result.layout = layout

    def measure(u: np.ndarray, hold: float):
        capture = yield msg("run", trial_waveform(u, p["copies"], hold, p["preroll"]),
                            ("deflection",))
        volts = copies_of(capture.volts["deflection"], preroll=p["preroll"], copy_length=L,
                          copies=p["copies"], latency=latency)
        z = volts * calib.invols
        if z[L:].min() <= 0:
            raise MeasurementError(
                f"the tip lost contact during a trial (minimum deflection "
                f"{z[L:].min() * 1e9:.2f} nm): raise measure.normal_load or lower "
                "excitation.rms")
        return z

    if resume.probe is not None and resume.probe_data is not None:
        # the learner's prior and per-bin first gains come back from the recorded probe, by
        # the same functions on the same samples as in the interrupted session
        response = estimate_frequency_response(
            resume.probe_data["drive"], resume.probe_data["response"], copies=p["copies"],
            sample_rate=p["fs"], cutoff_hz=ex["cutoff_hz"])
        choice = choose_alpha(response, zd)
        alpha, dc_input, dc_gain = choice.alpha_spectrum, choice.dc_input, choice.dc_gain
        prior = response
        hold = 0.0
        if not resume.recorded:  # handed in: record the probe the learner's gains come from
            yield msg("record", "miic/probe", dict(resume.probe_data),
                      attrs={"alpha": choice.alpha, "dc_input": choice.dc_input,
                             "dc_gain": choice.dc_gain, "peak_gain": choice.peak_gain},
                      units={"drive": "V", "response": "m"})
        yield msg("progress", "step", f"MIIC: going on from trial {resume.next_iteration - 1}"
                  f" of the {resume.origin}")
    elif resume.probe is not None:  # a record without the probe's samples
        a = resume.probe
        alpha, dc_input, dc_gain = float(a["alpha"]), float(a["dc_input"]), float(a["dc_gain"])
        prior = None
        hold = 0.0
        yield msg("progress", "step", f"MIIC: going on from recorded trial "
                  f"{resume.next_iteration - 1} (resumed run)")
    else:
        yield msg("progress", "step", "MIIC: probing the scanner with broadband noise")
        probe = band_limited_white_noise(L, p["fs"], ex["cutoff_hz"], mi["probe_rms"],
                                         p["seed"] + 1)
        z_probe = yield from measure(probe, 0.0)
        response = estimate_frequency_response(probe, z_probe, copies=p["copies"],
                                               sample_rate=p["fs"], cutoff_hz=ex["cutoff_hz"])
        choice = choose_alpha(response, zd)
        # the per-bin first trial: the probe's measured inverse (issue 14), and the probe's
        # gain where a trial's own output is too small to divide by
        alpha, dc_input, dc_gain = choice.alpha_spectrum, choice.dc_input, choice.dc_gain
        prior = response
        yield msg("record", "miic/probe", {"drive": probe, "response": z_probe},
                  attrs={"alpha": choice.alpha, "dc_input": choice.dc_input,
                         "dc_gain": choice.dc_gain, "peak_gain": choice.peak_gain},
                  units={"drive": "V", "response": "m"})
        hold = probe[TAIL - 1]
    lim = cfg["measure"]
    limits = yield from drive_limits(cfg)

    def new_learner(initial_input: np.ndarray | None = None,
                    first_iteration: int = 0) -> MiicLearner:
        return MiicLearner(zd, sample_rate=p["fs"], cutoff_hz=ex["cutoff_hz"],
                           alpha=alpha, dc_input=dc_input, dc_gain=dc_gain,
                           ao_limits=(lim["ao_min"], lim["ao_max"]),
                           copies=p["copies"], target_error=mi["target_error"],
                           max_iterations=mi["max_iterations"],
                           initial_input=initial_input, first_iteration=first_iteration,
                           prior=prior, limits=limits,
                           limit_strategy=mi.get("limit_strategy", "bins"))

    replay = resume.probe is not None and prior is not None  # fresh, then the record's trials
    try:
        learner = (new_learner() if replay or resume.probe is None else
                   new_learner(resume.last_drive, resume.next_iteration))
        u = learner.first_input()
    except DriveLimitError as exc_:  # not even the first, projected drive can be played
        raise MeasurementError(f"MIIC cannot play any drive inside the AO limits: {exc_}"
                               ) from None
    verdict = "iteration_limit"
    if replay:
        learner, u, done = _replay_trials(learner, u, resume, new_learner)
        if done is not None:  # the interrupted session had finished learning
            result.miic_verdict = str(done.verdict)
            result.drive = learner.best_input
            return hold
    while True:
        z = yield from measure(u, hold)
        hold = u[TAIL - 1]
        try:
            step = learner.update(z)
        except DriveLimitError as exc_:  # the next drive cannot be played: keep the best
            verdict = "drive_limited"
            yield msg("progress", "warning", f"MIIC stopped: {exc_}")
            break
        result.miic_steps.append(step)
        yield msg("record", f"miic/iteration_{step.iteration:03d}",
                  {"drive": u, "response": z}, attrs=trial_attrs(step),
                  units={"drive": "V", "response": "m"})
        yield msg("progress", "miic", step)
        yield msg("checkpoint", f"miic_{step.iteration:03d}")
        if step.done:
            verdict = str(step.verdict)
            break
        u = step.next_input
    result.miic_verdict = verdict
    result.drive = learner.best_input
    yield from _limits_report(learner, result, limits, verdict)
    if verdict == "diverging":
        yield msg("progress", "warning", "MIIC error grew twice in a row; using the best "
                  "drive so far")
    elif verdict == "noise_floor":
        floor = result.miic_steps[-1].noise_floor
        yield msg("progress", "warning", f"MIIC stopped at its noise floor: the steady copies' "
                  f"spread implies {floor:.2%} in-band error, above the target "
                  f"{mi['target_error']:.2%}; more copies or less noise lower it")
    return hold


def trial_attrs(step: Step) -> dict[str, Any]:
    """The /miic/iteration_NNN attributes of one MIIC trial (errors dimensionless)."""
    m = step.metrics
    head = step.headroom
    return {"rms_error": m.in_band, "rms_error_full_band": m.full_band,
            "max_error": m.max_error, "dc_error": m.dc_error, "verdict": str(step.verdict),
            "updated_bins": int(step.update_mask.sum()), "noise_floor": step.noise_floor,
            # issue 22: against what the limits let the played drive reach; the limited bins
            # and the next drive's headroom to the limits (V, V/sample, fraction)
            "reachable_error": step.reachable_error,
            "limited_bins": int(np.count_nonzero(step.limited)) if step.limited is not None
            else 0,
            "projected": bool(step.projected),
            "headroom_range_v": head.range_v if head is not None else float("nan"),
            "headroom_slew_v_per_sample": (head.slew_v_per_sample if head is not None
                                           else float("nan")),
            "headroom": head.fraction if head is not None else float("nan")}


def drive_limits(cfg: dict) -> Plan:
    """The limits MIIC keeps every drive in: the target's limits in force (its SET_LIMITS
    values, read back with the status) inside the configured measure.ao_min/ao_max/ao_slew,
    and one AO code (range and bits from IDENTIFY). Returns a spmdaq.miic.DriveLimits."""
    m = cfg["measure"]
    lo, hi, slew = float(m["ao_min"]), float(m["ao_max"]), float(m["ao_slew"])
    status = yield msg("status")
    lim = getattr(status, "limits", None)
    if lim is not None:
        lo, hi = max(lo, float(lim.ao_min_v)), min(hi, float(lim.ao_max_v))
        slew = min(slew, float(lim.ao_slew_v_per_sample))
    info = yield msg("identify")
    code = 0.0
    channels = getattr(info, "channels", ())
    ao = next((c for c in channels if getattr(c, "direction", "") == "ao"), None)
    if ao is not None and ao.ranges:
        a, b = ao.ranges[0]
        code = (float(b) - float(a)) / 2.0 ** int(ao.bits)
    return DriveLimits(lo, hi, slew, code)


def _limits_report(learner: MiicLearner, result: MeasurementResult, limits: DriveLimits,
                   verdict: str) -> Plan:
    """What the limits did (issue 22): the result's marks, /miic/limits, one warning line."""
    steps = result.miic_steps
    best = learner.best_metrics
    result.miic_in_band_error = best.in_band if best is not None else float("nan")
    last = steps[-1] if steps else None
    result.miic_drive_limited = verdict == "drive_limited" or bool(
        last is not None and last.drive_limited)
    if last is None:
        return
    result.miic_reachable_error = float(last.reachable_error)
    limited = last.limited if last.limited is not None else np.zeros(0, dtype=bool)
    freq = learner.frequencies[limited] if limited.size else np.zeros(0)
    scale = last.target_scale[limited] if last.target_scale is not None else np.zeros(0)
    result.miic_limited_freq_hz = freq
    head = limits.headroom(learner.best_input)
    yield msg("record", "miic/limits", {"frequency": freq, "target_scale": scale},
              attrs={"ao_min": limits.ao_min, "ao_max": limits.ao_max,
                     "ao_slew": limits.slew, "ao_code": limits.resolution,
                     "strategy": learner.limit_strategy,
                     "drive_limited": result.miic_drive_limited,
                     "limited_bins": int(freq.size),
                     "in_band_error": result.miic_in_band_error,
                     "reachable_error": result.miic_reachable_error,
                     "headroom_range_v": head.range_v,
                     "headroom_slew_v_per_sample": head.slew_v_per_sample,
                     "headroom": head.fraction},
              units={"frequency": "Hz", "target_scale": "1"})
    if result.miic_drive_limited:
        band = (f"{freq.min() / 1e3:.2f}-{freq.max() / 1e3:.2f} kHz" if freq.size else "none")
        yield msg("progress", "warning",
                  f"MIIC drive-limited: the AO limits ({limits.ao_min:g}..{limits.ao_max:g} V, "
                  f"{limits.slew:g} V/sample) cut the drive in {freq.size} bins ({band}, "
                  f"down to {float(scale.min()) if scale.size else 1.0:.0%} of the target); "
                  f"reached {result.miic_in_band_error:.2%} in-band error against z_d, "
                  f"{result.miic_reachable_error:.2%} against what the limits allow; drive "
                  f"headroom {head.range_v:.3g} V range, {head.slew_v_per_sample:.3g} V/sample "
                  f"slew")


def _replay_trials(learner: MiicLearner, u: np.ndarray, resume: ResumeState,
                   new_learner: Callable[..., MiicLearner]):
    """Feed the recorded trials (drive, response) of an interrupted session through a fresh
    learner, so that it holds the state it had (gains, secant history, best drive) and the
    next trial is the one that session would have played. Returns (learner, next drive,
    the final Step if learning had finished, else None). A record whose trials do not
    replay (another learner or configuration) goes on from its last drive instead."""
    trials = resume.miic_trials
    replays = len(trials) == resume.next_iteration and bool(trials)
    step = None
    for trial in trials if replays else ():
        if not np.array_equal(trial["drive"], u):
            replays = False
            break
        try:
            step = learner.update(trial["response"])
        except ValueError:  # not the trials this learner would have made
            replays = False
            break
        if step.done:
            return learner, u, step
        u = step.next_input
    if replays:
        return learner, u, None
    warm = new_learner(resume.last_drive, resume.next_iteration)
    return warm, warm.first_input(), None


def play(site: str, cfg: dict, result: MeasurementResult) -> Plan:
    """Play the converged drive from 0 V on `site` and keep both AI channels."""
    lay = result.layout
    ao = trial_waveform(result.drive, lay["copies"], 0.0, lay["preroll"])
    capture = yield msg("run", ao, BOTH)
    arrays = {"ao": ao, "deflection": capture.volts["deflection"],
              "zsensor": capture.volts["zsensor"]}
    result.captures[site] = arrays
    result.capture_counters[site] = int(capture.first_counter)
    curve = result.force_curves.get(site)
    yield msg("record", f"capture/{site}", arrays,
              attrs={**lay, "site": site, "first_counter": capture.first_counter,
                     "force_curve": curve.group if curve is not None else ""},
              units={"ao": "V", "deflection": "V", "zsensor": "V"})
    yield msg("checkpoint", f"capture_{site}")
    yield from park(ao[-1], cfg)


def _restore_site(site: str, resume: ResumeState, result: MeasurementResult) -> None:
    """Put a capture and its force curve from the record into the result (resumed run)."""
    cap = resume.captures[site]
    attrs = cap["attrs"]
    result.captures[site] = {k: np.asarray(cap[k]) for k in ("ao", "deflection", "zsensor")}
    result.capture_counters[site] = int(attrs.get("first_counter", -1))
    result.layout = {k: int(attrs[k]) for k in ("preroll", "copy_length", "copies", "latency",
                                                  "tail")}
    fc = resume.force_curves[site]
    result.force_curves[site] = ForceCurve(
        site, np.asarray(fc["ao"]), np.asarray(fc["z"]), np.asarray(fc["deflection"]),
        int(fc["attrs"]["extend_start"]), int(fc["attrs"]["extend_stop"]),
        str(attrs.get("force_curve", "")), int(fc["attrs"].get("first_counter", -1)))
    after = resume.force_curves.get(f"{site}_after")
    if after is not None:  # the force curve after the capture (drift, issue 21)
        result.force_curves[f"{site}_after"] = ForceCurve(
            site, np.asarray(after["ao"]), np.asarray(after["z"]),
            np.asarray(after["deflection"]), int(after["attrs"]["extend_start"]),
            int(after["attrs"]["extend_stop"]), "",
            int(after["attrs"].get("first_counter", -1)))
    if result.drive is None:
        lay = result.layout
        result.drive = result.captures[site]["ao"][lay["preroll"]:lay["preroll"]
                                                   + lay["copy_length"]]


def broadband_measurement(cfg: dict, resume: ResumeState | None = None) -> Plan:
    """The whole sequence; returns a MeasurementResult. With `resume`, what the record of an
    interrupted run already holds is taken from it and the rest is done."""
    resume = resume or ResumeState()
    yield msg("reset", cfg["measure"]["seed"])
    info = yield msg("identify")
    latency = info.latency_samples
    calib = yield from calibrate(cfg, latency, resume)
    cfg = calibrated_config(cfg, calib.record_attrs())  # the calibrated z scale from here on
    result = MeasurementResult(calib, None)
    result.miic_recorded = resume.miic_metrics
    if "pdms" in resume.captures:
        _restore_site("pdms", resume, result)
        last = resume.miic_metrics[-1] if resume.miic_metrics else {}
        result.miic_verdict = str(last.get("verdict", "restored"))
    else:
        yield msg("progress", "step", "approach on PDMS")
        result.force_curves["pdms"] = yield from approach(
            "pdms", cfg, latency, group=resume.group("approach/pdms"))
        hold = yield from learn(cfg, calib, result, latency, resume)
        yield from park(hold, cfg)
        yield msg("progress", "step", "playing the converged drive on PDMS")
        yield from play("pdms", cfg, result)
        yield from force_curve_after("pdms", cfg, latency, result)
        yield msg("retract", cfg["approach"]["retract_distance"])
    if "sapphire" in resume.captures:
        _restore_site("sapphire", resume, result)
        return result
    yield msg("progress", "step", "stage to the sapphire reference")
    yield msg("move_to", "sapphire")
    result.force_curves["sapphire"] = yield from approach(
        "sapphire", cfg, latency, group=resume.group("approach/sapphire"))
    yield msg("progress", "step", "playing the same drive on sapphire")
    yield from play("sapphire", cfg, result)
    yield msg("retract", cfg["approach"]["retract_distance"])
    return result

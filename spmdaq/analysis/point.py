"""One point's viscoelastic analysis as a pure function: `analyze_point`.

Inputs are numpy arrays of one point's two captures (the sample, e.g. PDMS, and the hard
reference, e.g. sapphire, played with the same drive), their force curves, the calibration
and the analysis settings; the output is a `PointResult` with J*(w), the fitted model, the
best Prony series, J(t) on a grid with its standard uncertainty, the moduli with theirs, the
adhesion (pull-off) force, the static indentation and the fit residual. Any failure gives a
result full of NaNs and a status string instead of an exception, so a Dask graph mapping it
over the pixels of a map never aborts (`status == "ok"` otherwise).

Steps: contact points from the extension curves -> indentation h = d_ref - d_sample + static
-> tip-sample force from the deflection with the cantilever's dynamics
(`spmdaq.analysis.cantilever`: beam read by an optical lever, point mass, or massless) plus
the adhesive pull -> J*(w) from F{f(h)} = (1 - nu^2) J* P with the tip's geometry function
(`spmdaq.contact.geometry`), periodic cross-spectra over the steady copies, times the
adhesion regime's stiffness ratio (JKR-DMT by the Tabor parameter, `spmdaq.contact.adhesion`)
-> model fit (`spmdaq.analysis.models`) -> the receding-contact (Ting) correction and a refit
(`spmdaq.analysis.receding`) -> J(t), moduli -> uncertainties through the calibration chain
(`spmdaq.analysis.uncertainty`). SI units throughout (m, N, s, Hz, Pa, 1/Pa); AO in volts.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from spmdaq.analysis.bands import log_bands
from spmdaq.analysis.cantilever import CANTILEVER_MODELS, PIEZO_SIDES, ForceModel
from spmdaq.analysis.indentation import indentation_from_captures
from spmdaq.analysis.lee_radok import PeriodicCompliance
from spmdaq.analysis.models import MODEL_KINDS, ModelFit, fit_model, refit_model
from spmdaq.analysis.prony_fit import coherence_weights
from spmdaq.analysis.uncertainty import (
    THERMAL_K_SYSTEMATIC,
    THERMAL_STD_SCATTER,
    output_sensitivities,
    propagate,
)
from spmdaq.calibration.chain import INPUTS, CalibrationBudget, budget
from spmdaq.contact.adhesion import adhesive_stiffness_ratio, pull_off_force
from spmdaq.contact.geometry import (
    TabulatedLaw,
    geometry_function,
    geometry_log_slopes,
    tip_shape,
)

__all__ = ["CREEP_POINTS", "CREEP_T_MAX", "CREEP_T_MIN", "AnalysisSettings", "CaptureLayout",
           "PointCalibration", "PointResult", "SiteData", "analyze_point", "log_bands"]

CREEP_T_MIN = 1 / 4500.0  # s: the upper bound of the measured band (seed, Fig. 4)
CREEP_T_MAX = 6.0  # s: one copy of the record
CREEP_POINTS = 200
RECEDING = ("ting", "creep_form")
#: Standard uncertainty of the receding-contact correction, as a share of its size (the
#: fitted material it is computed with, the MDR discretisation: docs/analysis.md).
RECEDING_CORRECTION_SHARE = 0.25
#: Relative standard uncertainty taken for the receding-contact bias when it cannot be
#: corrected (a fitted material that does not creep): the size of the correction on the
#: realistic bench (+0.5 .. +1.5 % in |J*|, docs/analysis.md).
RECEDING_UNCORRECTED = 0.015


@dataclass(frozen=True, eq=False)
class SiteData:
    """One site's data of one point: deflection (m) and z sensor (m) of the whole capture,
    the AO drive (V), and its force curve (z in m, deflection in m, the extension's
    [start, stop) indices; the retract is everything before the extension)."""

    deflection: np.ndarray
    zsensor: np.ndarray
    ao: np.ndarray
    curve_z: np.ndarray
    curve_deflection: np.ndarray
    extend: tuple[int, int]
    # issue 21: a force curve taken right after the capture (z m, deflection m, extension)
    # and the sample counters of (the curve before, the capture's first AI sample, the curve
    # after), -1 unknown: the contact is interpolated to the capture for the tip-sample drift
    after_curve: tuple[np.ndarray, np.ndarray, tuple[int, int]] | None = None
    counters: tuple[int, int, int] = (-1, -1, -1)


@dataclass(frozen=True)
class CaptureLayout:
    """sample_rate (S/s), copy_length (samples), copies, first: index of the first AI sample
    that answers copy 0 (preroll + latency)."""

    sample_rate: float
    copy_length: int
    copies: int
    first: int


@dataclass(frozen=True)
class PointCalibration:
    """What the calibration gave: spring constant (N/m), deflection sensitivity invols (m/V),
    free resonance (Hz) and quality factor, their relative standard uncertainties, and
    whether k came from the thermal noise read through invols (k ~ 1/invols^2)."""

    spring_constant: float
    invols: float = float("nan")
    resonance_hz: float = float("nan")
    quality_factor: float = float("nan")
    spring_constant_rel_std: float = 0.0
    invols_rel_std: float = 0.0
    resonance_rel_std: float = 0.0
    quality_factor_rel_std: float = 0.0
    thermal: bool = False
    # the calibration chain's /calibration attributes (spmdaq.calibration.chain: its
    # inputs' relative stds, the tip fit's sensitivities, "source"), as (name, value) pairs;
    # what they leave out comes from the configuration's priors (`chain_budget`)
    chain: tuple[tuple[str, Any], ...] = ()


@dataclass(frozen=True)
class AnalysisSettings:
    """The [analysis] table (plus calibration.z_sensor_uncertainty), SI units."""

    band_hz: tuple[float, float] = (1.0, 4500.0)
    prony_terms: int = 0
    model: str = "auto"
    tip_shape: str = "paraboloid"
    tip_radius: float = 57e-9
    tip_half_angle_deg: float = 20.0
    poisson: float = 0.5
    cantilever_model: str = "quasi_static"
    piezo_actuates: str = "sample"
    tip_radius_uncertainty: float = 0.0
    tip_half_angle_uncertainty: float = 0.0  # relative std of tip_half_angle_deg (cone)
    z_sensor_uncertainty: float = 0.0
    # fit weights: "coherence" (2 n g^2 / (1 - g^2) per bin) or "uniform" (every bin alike:
    # for short periods with few bins per log band, where a 2-copy coherence is noise)
    fit_weights: str = "coherence"
    # receding phases of the drive: "ting" (the creep-form estimate corrected by the
    # unilateral contact's forward model, spmdaq.analysis.receding) or "creep_form" (none)
    receding_contact: str = "ting"
    # adhesion: "auto" (the JKR-DMT regime the measured pull-off and the tip imply, by the
    # Tabor parameter) or "dmt" (a constant offset, no stiffness change: the operator knows
    # the contact is DMT-like, e.g. a stiff or weakly adhesive sample)
    adhesion_model: str = "auto"

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any]) -> AnalysisSettings:
        """From a measurement config (`spmdaq.measure.config`); missing keys: defaults."""
        a = cfg.get("analysis", {})
        c = cfg.get("calibration", {})
        kw = {k: a[k] for k in ("prony_terms", "model", "tip_shape", "tip_radius",
                                "tip_half_angle_deg", "poisson", "cantilever_model",
                                "piezo_actuates", "tip_radius_uncertainty", "fit_weights",
                                "receding_contact", "adhesion_model",
                                "tip_half_angle_uncertainty")
              if k in a}
        if "band_hz" in a:
            kw["band_hz"] = (float(a["band_hz"][0]), float(a["band_hz"][1]))
        if "z_sensor_uncertainty" in c:
            kw["z_sensor_uncertainty"] = float(c["z_sensor_uncertainty"])
        return cls(**kw)

    def validate(self) -> None:
        tip_shape(self.tip_shape)
        if self.model not in MODEL_KINDS:
            raise ValueError(f"analysis.model must be one of {MODEL_KINDS}, got {self.model!r}")
        if self.cantilever_model not in CANTILEVER_MODELS:
            raise ValueError(f"analysis.cantilever_model must be one of {CANTILEVER_MODELS}")
        if self.piezo_actuates not in PIEZO_SIDES:
            raise ValueError(f"analysis.piezo_actuates must be one of {PIEZO_SIDES}")
        if self.fit_weights not in ("coherence", "uniform"):
            raise ValueError("analysis.fit_weights must be 'coherence' or 'uniform'")
        if self.receding_contact not in RECEDING:
            raise ValueError(f"analysis.receding_contact must be one of {RECEDING}")


@dataclass(eq=False)
class PointResult:
    """Result of `analyze_point`; NaN-filled with status != "ok" on failure.

    freq_hz, J (1/Pa, complex), coherence: the spectrum in the band; model: the chosen
    ModelFit (None on failure); prony: the best Prony ModelFit; creep_t (s), creep_J,
    creep_J_std (1/Pa); instantaneous/relaxed moduli and their std (Pa); adhesion_force
    (N, pull-off on the sample); static_indentation (m); normal_load (N); fit_residual
    (relative rms misfit); uncertainty_budget: per reported quantity (J_1ms,
    instantaneous_modulus, relaxed_modulus) its relative std and each input's share of its
    variance (spmdaq.analysis.uncertainty);
    indentation, force: the analysed time series (m, N).
    """

    status: str
    freq_hz: np.ndarray
    J: np.ndarray
    coherence: np.ndarray
    creep_t: np.ndarray
    creep_J: np.ndarray
    creep_J_std: np.ndarray
    instantaneous: float = math.nan
    instantaneous_std: float = math.nan
    relaxed: float = math.nan
    relaxed_std: float = math.nan
    adhesion_force: float = math.nan
    static_indentation: float = math.nan
    normal_load: float = math.nan
    fit_residual: float = math.nan
    band: tuple[float, float] = (math.nan, math.nan)
    model: ModelFit | None = None
    prony: ModelFit | None = None
    contact_sample: float = math.nan
    contact_reference: float = math.nan
    indentation: np.ndarray | None = None
    force: np.ndarray | None = None
    uncertainty_budget: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    def as_json(self) -> dict[str, Any]:
        """The JSON fields of `spmdaq measure/analyze --json`."""
        def fl(x):
            return None if x is None or not np.isfinite(x) else float(x)

        out: dict[str, Any] = {
            "status": self.status,
            "creep": {"t": self.creep_t.tolist(), "J": [fl(x) for x in self.creep_J],
                      "J_std": [fl(x) for x in self.creep_J_std]},
            "moduli": {"instantaneous": fl(self.instantaneous),
                       "relaxed": fl(self.relaxed),
                       "instantaneous_std": fl(self.instantaneous_std),
                       "relaxed_std": fl(self.relaxed_std)},
            "band_hz": [fl(self.band[0]), fl(self.band[1])],
            "static_indentation": fl(self.static_indentation),
            "normal_load": fl(self.normal_load),
            "adhesion_force": fl(self.adhesion_force),
            "fit_residual": fl(self.fit_residual),
            "uncertainty_budget": {
                q: {"relative_std": fl(b["relative_std"]),
                    "shares": {k: fl(v) for k, v in b["shares"].items()}}
                for q, b in self.uncertainty_budget.items()},
        }
        if self.model is not None:
            out["model"] = {"kind": self.model.kind, "params": self.model.params,
                            "bic": {k: fl(v) for k, v in self.model.candidates.items()}}
        else:
            out["model"] = {"kind": None, "params": {}}
        if self.prony is not None and self.prony.prony is not None:
            f = self.prony.prony
            s = f.series
            out["prony"] = {"J0": float(s.J0), "Ji": [float(x) for x in s.Ji],
                            "tau_i": [float(x) for x in s.tau_i],
                            "J0_std": float(f.J0_std),
                            "Ji_std": [float(x) for x in f.Ji_std],
                            "tau_std": [float(x) for x in f.tau_std]}
        else:
            out["prony"] = {"J0": None, "Ji": [], "tau_i": [], "J0_std": None, "Ji_std": [],
                            "tau_std": []}
        return out


def failed_result(status: str, n_t: int = CREEP_POINTS) -> PointResult:
    """A NaN result carrying `status` (one line)."""
    t = np.geomspace(CREEP_T_MIN, CREEP_T_MAX, n_t)
    nan = np.full(n_t, np.nan)
    empty = np.zeros(0)
    return PointResult(status, empty, empty.astype(complex), empty, t, nan, nan.copy())


class _Spectrum:
    """J*(w) of the point as a function of the calibration inputs (for the nominal result
    and for the finite-difference sensitivities of the uncertainty budget)."""

    def __init__(self, sample: SiteData, reference: SiteData, layout: CaptureLayout,
                 cal: PointCalibration, st: AnalysisSettings, contact_s: float,
                 contact_r: float, adhesion: float) -> None:
        self.s, self.r, self.lay, self.cal, self.st = sample, reference, layout, cal, st
        self.contact = (contact_s, contact_r)
        self.adhesion = adhesion
        self.type_b: dict[str, float] = {}
        self.receding: np.ndarray | None = None  # J*_ting / J*_creep per bin, once computed
        L = layout.copy_length
        self.steady = slice(layout.first + L, layout.first + layout.copies * L)
        self._stages: dict[tuple, tuple] = {}
        self._checked: tuple | None = None

    def _stage(self, invols_scale: float, z_scale: float, dzc_sample: float,
               dzc_reference: float, radius_scale: float, angle_scale: float):
        """(indentation, ForceModel, tabulated f(h), PeriodicCompliance) of these data
        scales: what does not depend on k, the resonance and Q. The nominal one is kept, so
        the budget's resonance / Q moves re-run only the force and its spectrum."""
        key = (invols_scale, z_scale, dzc_sample, dzc_reference, radius_scale, angle_scale)
        if key in self._stages:
            return self._stages[key]
        st, lay, sl = self.st, self.lay, self.steady
        ds = self.s.deflection[sl] * invols_scale
        dr = self.r.deflection[sl] * invols_scale
        zs = self.s.zsensor[sl] * z_scale
        zr = self.r.zsensor[sl] * z_scale
        check = self._checked != (z_scale,)  # the drives' alignment, once per z scale
        ind = indentation_from_captures(
            d_pdms=ds, d_sapphire=dr, z_pdms=zs, z_sapphire=zr,
            contact_pdms=self.contact[0] * z_scale + dzc_sample,
            contact_sapphire=self.contact[1] * z_scale + dzc_reference,
            spring_constant=1.0, ao_pdms=self.s.ao if check else None,
            ao_sapphire=self.r.ao if check else None)
        self._checked = (z_scale,)
        h = ind.indentation
        x = None
        if st.cantilever_model in ("oscillator", "beam"):
            x = -ds if st.piezo_actuates == "sample" else h
        forces = ForceModel(ds, x, sample_rate=lay.sample_rate, model=st.cantilever_model)
        radius, angle = tip_parameters(self.cal, st)
        geom = _tabulated(st.tip_shape, radius * radius_scale, angle * angle_scale, h)
        estimator = PeriodicCompliance(h, lay.sample_rate, lay.copy_length, radius,
                                       st.poisson, band=st.band_hz, geometry=geom)
        stage = (ind, forces, geom, estimator)
        if all(v == 1.0 for v in key[:2] + key[4:]) and key[2] == key[3] == 0.0:
            self._stages[key] = stage
        return stage

    def __call__(self, *, k_scale: float = 1.0, invols_scale: float = 1.0,
                 f0_scale: float = 1.0, q_scale: float = 1.0, z_scale: float = 1.0,
                 radius_scale: float = 1.0, angle_scale: float = 1.0, dzc_sample: float = 0.0,
                 dzc_reference: float = 0.0, full: bool = False):
        st, cal = self.st, self.cal
        k = cal.spring_constant * k_scale
        if cal.thermal:
            k = k / invols_scale**2  # k = k_B T / <d^2>, d read through invols
        ind, forces, geom, estimator = self._stage(invols_scale, z_scale, dzc_sample,
                                                   dzc_reference, radius_scale, angle_scale)
        h = ind.indentation
        force = forces(spring_constant=k, resonance_hz=cal.resonance_hz * f0_scale,
                       quality_factor=cal.quality_factor * q_scale)
        force = force + self.adhesion  # the sample carries the adhesive pull too
        radius, angle = tip_parameters(cal, st)
        spec = estimator(force)
        self.last = (force, h, geom, radius)
        if self.receding is not None:
            from dataclasses import replace

            spec = replace(spec, J=spec.J / self.receding)
        if self.adhesion > 0 and st.adhesion_model == "auto":
            spec, ratio = _adhesive(spec, float(ind.static_indentation), self.adhesion,
                                    st.poisson, st.tip_shape, radius * radius_scale,
                                    angle * angle_scale)
            # the correction's model (JKR-DMT interpolation, quasi-elastic edge) is taken as
            # uncertain by its whole size, rectangular: std = |ratio - 1| / sqrt(3)
            self.type_b = {"adhesion_model": float(np.mean(np.abs(ratio - 1.0))) / np.sqrt(3)}
        if full:
            from dataclasses import replace

            qs = k * ind.force  # the stage's ind.force is the deflection (k = 1)
            return spec, replace(ind, force=qs, normal_load=float(np.mean(qs))), force
        return spec


#: Points of the table f(h) is interpolated from (on [0, top], top >= 1.5 max h): the laws that
#: solve for the contact radius (sphere, sphero-cone) cost ~50 ms per 10^4 samples exactly,
#: a table of this size is exact to ~1e-8 of f on the record's range.
GEOMETRY_TABLE = 20001
#: Table tops per octave: the top is the smallest 2^(k / TOPS_PER_OCTAVE) m at or above
#: 1.5 max h (at most 9 % above it), so records of similar depth (a map's pixels) share a
#: table.
TOPS_PER_OCTAVE = 8


def _tabulated(shape: str, radius: float, angle: float, h: np.ndarray) -> TabulatedLaw:
    """f(h) of the tip law (`geometry_function(shape, tip_radius=radius m,
    tip_half_angle_deg=angle)`) by linear interpolation on GEOMETRY_TABLE points of [0, top],
    top the TOPS_PER_OCTAVE ladder's step at or above 1.5 max h (m -> m^2; h < 0 counts as
    0, beyond the table the exact law; `spmdaq.contact.geometry.TabulatedLaw`, whose
    docstring states the accuracy). The last few tables are kept."""
    top = 1.5 * max(float(np.max(h)), 1e-12)
    k = math.ceil(TOPS_PER_OCTAVE * math.log2(top))
    if 2.0 ** (k / TOPS_PER_OCTAVE) < top:  # log2's rounding
        k += 1
    return _table(shape, float(radius), float(angle), 2.0 ** (k / TOPS_PER_OCTAVE))


@functools.lru_cache(maxsize=8)
def _table(shape: str, radius: float, angle: float, top: float) -> TabulatedLaw:
    law = TabulatedLaw(geometry_function(shape, tip_radius=radius, tip_half_angle_deg=angle),
                       top, GEOMETRY_TABLE)
    for a in (law.grid, law.table, law._slope):
        a.setflags(write=False)
    return law


def _receding_bias(spectrum_of: _Spectrum, series, spec) -> np.ndarray:
    """b(w) on the spectrum's bins for the nominal data (spmdaq.analysis.receding)."""
    from spmdaq.analysis.prony import PronySeries
    from spmdaq.analysis.receding import receding_bias

    # the forward model needs a material that creeps (J_i <= 0, J(0) > 0): a fit's spurious
    # rising terms (at the band's edges) are dropped for it
    ji = np.minimum(np.asarray(series.Ji, float), 0.0)
    if not series.J0 + ji.sum() > 0:
        raise ValueError("the fitted material does not creep: no receding-contact correction")
    series = PronySeries(series.J0, ji, np.asarray(series.tau_i, float))
    _, h, geom, radius = spectrum_of.last
    st, lay = spectrum_of.st, spectrum_of.lay
    L = lay.copy_length
    # one steady copy settles the contact's memory, the next gives the bias (a ratio of two
    # estimates on the same h(t): one copy suffices, and costs a third of the record)
    h_run = np.concatenate([h[:L], h[:L]])

    estimators: dict[int, tuple] = {}  # both forces are estimated on one h: its FFTs once

    def estimate(force, hh):
        if id(hh) not in estimators:
            estimators[id(hh)] = (hh, PeriodicCompliance(hh, lay.sample_rate, L, radius,
                                                         st.poisson, band=st.band_hz,
                                                         geometry=geom))
        sp = estimators[id(hh)][1](force)
        return sp.freq_hz, sp.J

    f, b = receding_bias(h_run, lay.sample_rate, L, series, st.poisson, geom, estimate)
    if f.shape != spec.freq_hz.shape:
        raise ValueError("the receding-contact correction's bins differ from the spectrum's")
    return b


def tip_parameters(cal: PointCalibration, st: AnalysisSettings) -> tuple[float, float]:
    """(tip radius m, half angle deg) of the analysis: analysis.tip_radius and
    tip_half_angle_deg (the tip calibration's values where it ran: the pipeline puts them
    there, `spmdaq.calibration.chain.calibrated_config`)."""
    return float(st.tip_radius), float(st.tip_half_angle_deg)


#: The adhesive stiffness correction is tabulated over this many contact moduli spanning
#: the spectrum's |J*| and interpolated in log E*.
ADHESION_GRID = 9


def _adhesive(spec, h_mean: float, pull_off: float, poisson: float, shape: str,
              radius: float, angle: float):
    """J*(w) with the adhesion regime's stiffness change (spmdaq.contact.adhesion): the
    adhesive contact at the mean indentation is stiffer or softer than the adhesion-free law
    by `ratio`, so the compliance the law's f'(h) implies is ratio times the estimate. The
    contact modulus at each frequency is 1 / ((1 - nu^2) |J*|) (quasi-elastic edge)."""
    from dataclasses import replace

    e_star = 1.0 / ((1.0 - poisson**2) * np.abs(spec.J))
    lo, hi = float(np.min(e_star)), float(np.max(e_star))
    grid = np.geomspace(lo, hi, ADHESION_GRID) if hi > lo * (1 + 1e-9) else np.array([lo])
    ratios = np.atleast_1d(adhesive_stiffness_ratio(
        h_mean, pull_off=pull_off, contact_modulus=grid, tip_radius=radius, shape=shape,
        tip_half_angle_deg=angle)["ratio"])
    ratio = np.interp(np.log(e_star), np.log(grid), ratios) if grid.size > 1 else \
        np.full(e_star.shape, ratios[0])
    return replace(spec, J=spec.J * ratio), ratio


def chain_budget(cal: PointCalibration, st: AnalysisSettings) -> CalibrationBudget:
    """The calibration chain of this point (`spmdaq.calibration.chain.budget`): the record's
    chain attributes, completed with the configuration's priors for what was not
    calibrated: the z-sensor prior (calibration.z_sensor_uncertainty), the tip's
    (analysis.tip_radius_uncertainty / tip_half_angle_uncertainty, for the parameters the
    tip law takes), and for a calibration without its own chain attributes k's and
    invols' stds (a thermal fit's times THERMAL_STD_SCATTER, the lever model
    THERMAL_K_SYSTEMATIC)."""
    attrs: dict[str, Any] = dict(cal.chain)
    attrs.setdefault("source", "calibrated" if cal.thermal else "configured")
    has = {n for n, a in INPUTS.items() if a in attrs}
    if not has & {"z_certificate", "z_fit", "z_prior"}:
        attrs[INPUTS["z_prior"]] = st.z_sensor_uncertainty
    if attrs["source"] == "calibrated":
        if "invols_fit" not in has:
            attrs[INPUTS["invols_fit"]] = cal.invols_rel_std
        if "k_fit" not in has:
            attrs[INPUTS["k_fit"]] = THERMAL_STD_SCATTER * cal.spring_constant_rel_std
        if "lever_model" not in has:
            attrs[INPUTS["lever_model"]] = THERMAL_K_SYSTEMATIC
    else:
        if "invols_prior" not in has:
            attrs[INPUTS["invols_prior"]] = cal.invols_rel_std
        if "k_prior" not in has:
            attrs[INPUTS["k_prior"]] = cal.spring_constant_rel_std
    params = tip_shape(st.tip_shape).params
    if "tip_radius" in params and "tip_fit" not in has and "tip_prior" not in has:
        attrs[INPUTS["tip_prior"]] = st.tip_radius_uncertainty
    if "tip_half_angle_deg" in params and "angle_fit" not in has and "angle_prior" not in has:
        attrs[INPUTS["angle_prior"]] = st.tip_half_angle_uncertainty
    return budget(attrs)


def analyze_point(sample: SiteData, reference: SiteData, *, layout: CaptureLayout,
                  calibration: PointCalibration, settings: AnalysisSettings,
                  creep_t: np.ndarray | None = None) -> PointResult:
    """The whole analysis of one point (see the module docstring). Never raises for bad
    data: the result's status says what went wrong (one line) and its numbers are NaN.

    sample, reference: the two sites' SiteData (same drive); layout: where the copies are;
    calibration: k, invols, resonance, Q and their relative uncertainties; settings: the
    [analysis] keys; creep_t: times (s) of J(t), default 200 log-spaced from 1/4500 to 6 s.
    """
    t = np.geomspace(CREEP_T_MIN, CREEP_T_MAX, CREEP_POINTS) if creep_t is None else \
        np.asarray(creep_t, float)
    try:
        return _analyze(sample, reference, layout, calibration, settings, t)
    except (ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
        msg = " ".join(str(exc).split()) or type(exc).__name__
        return failed_result(f"failed: {msg}", t.size)


def curve_contact(z: np.ndarray, d: np.ndarray, adhesion: float, spring_constant: float, *,
                  model: str = "power", snap: bool = True) -> tuple[float, float]:
    """Contact z (m) and its std (m) of a force curve's extension (z, deflection in m):
    with an adhesion (N, > 0) the snap-in where the tip touches (DMT); otherwise the fitted
    onset (`model`), whose small snap-in step, if `snap`, is the uncertainty floor."""
    from spmdaq.calibration import contact_point, contact_point_std, snap_in_contact

    found = snap_in_contact(z, d, adhesion / spring_constant) if adhesion > 0 else None
    if found is not None:
        return found
    # an adhesion too small to tell from the retract still leaves a small snap-in step at the
    # touch: fitted with the onset (within ~1 nm), its depth taken as the uncertainty floor
    fit = contact_point(z, d, model=model, snap=snap)
    return fit.contact_z, float(np.hypot(contact_point_std(z, d, fit), fit.snap_step))


def _drift_contact(sample: SiteData, layout: CaptureLayout, zc_before: float,
                   std_before: float, adhesion: float, cal: PointCalibration
                   ) -> tuple[float, float]:
    """The sample's contact z (m) and its std at the middle of the analysed copies, between
    the force curve before the capture and the one after it (tip-sample drift)."""
    from spmdaq.calibration import (
        drift_interpolated_contact,
    )

    z_all, d_all, (a, b) = sample.after_curve
    z, d = np.asarray(z_all)[a:b], np.asarray(d_all)[a:b]
    zc_after, std_after = curve_contact(z, d, adhesion, cal.spring_constant)
    t_before, t_capture, t_after = sample.counters
    (b0, b1), (a0, a1) = sample.extend, (a, b)
    mid = layout.first + layout.copy_length * (1 + 0.5 * (layout.copies - 1))
    return drift_interpolated_contact(
        (t_before + 0.5 * (b0 + b1) if t_before >= 0 else -1, zc_before, std_before),
        (t_after + 0.5 * (a0 + a1) if t_after >= 0 else -1, zc_after, std_after),
        t_capture + mid if t_capture >= 0 else -1)


def _analyze(sample: SiteData, reference: SiteData, layout: CaptureLayout,
             cal: PointCalibration, st: AnalysisSettings, t: np.ndarray) -> PointResult:

    st.validate()
    if layout.copies < 3:
        raise ValueError("need at least 3 copies (one settles, two are analysed)")
    zc = {}
    zc_std = {}
    a0 = sample.extend[0]
    adhesion = pull_off_force(sample.curve_deflection[:a0], cal.spring_constant) \
        if a0 >= 20 else 0.0
    for name, site, model in (("sample", sample, "power"), ("reference", reference, "linear")):
        a, b = site.extend
        z, d = site.curve_z[a:b], site.curve_deflection[a:b]
        zc[name], zc_std[name] = curve_contact(z, d, adhesion if name == "sample" else 0.0,
                                               cal.spring_constant, model=model,
                                               snap=name == "sample")
    if sample.after_curve is not None:  # the drift between the curves (issue 21)
        zc["sample"], zc_std["sample"] = _drift_contact(sample, layout, zc["sample"],
                                                        zc_std["sample"], adhesion, cal)
    spectrum_of = _Spectrum(sample, reference, layout, cal, st, zc["sample"], zc["reference"],
                            adhesion)
    spec, ind, force = spectrum_of(full=True)
    weights = coherence_weights(spec.coherence, spec.n_averages) \
        if st.fit_weights == "coherence" else np.ones_like(spec.freq_hz)
    f_fit, j_fit, w_fit = log_bands(spec.freq_hz, spec.J, weights)
    if not (np.all(np.isfinite(w_fit)) and np.any(w_fit > 0)):
        w_fit = np.ones_like(f_fit)
    chosen, prony = fit_model(f_fit, j_fit, w_fit, model=st.model,
                              prony_terms=st.prony_terms)
    receding_type_b = {}
    b = None
    if st.receding_contact == "ting" and prony.prony is not None:
        try:
            b = _receding_bias(spectrum_of, prony.prony.series, spec)
        except ValueError:  # a fit that does not creep: no forward model, the bias as a
            receding_type_b = {"receding_contact": RECEDING_UNCORRECTED}  # type-B term
    if b is not None:
        from dataclasses import replace

        spectrum_of.receding = b
        spec = replace(spec, J=spec.J / b)
        f_fit, j_fit, w_fit2 = log_bands(spec.freq_hz, spec.J, weights)
        w_fit = w_fit2 if np.all(np.isfinite(w_fit2)) and np.any(w_fit2 > 0) else w_fit
        chosen, prony = refit_model(f_fit, j_fit, w_fit, model=chosen.kind,
                                    prony_terms=st.prony_terms,
                                    start=prony.prony.series)
        receding_type_b = {"receding_contact": RECEDING_CORRECTION_SHARE * float(
            np.sqrt(np.mean(np.abs(b - 1.0) ** 2)))}
    h_mean = float(ind.static_indentation)
    radius, angle = tip_parameters(cal, st)
    slopes = geometry_log_slopes(st.tip_shape, h_mean, tip_radius=radius,
                                 tip_half_angle_deg=angle)
    sl = spectrum_of.steady
    d_part = float(np.mean(reference.deflection[sl]) - np.mean(sample.deflection[sl]))
    sens = output_sensitivities(mean_indentation=h_mean, deflection_part=d_part,
                                log_slopes=slopes)
    chain = chain_budget(cal, st)
    lever = {} if st.cantilever_model == "quasi_static" else {
        "resonance": cal.resonance_rel_std * (THERMAL_STD_SCATTER if cal.thermal else 1.0),
        "quality_factor": cal.quality_factor_rel_std * (THERMAL_STD_SCATTER if cal.thermal
                                                        else 1.0)}

    def fit_weights(sp):
        return coherence_weights(sp.coherence, sp.n_averages) \
            if st.fit_weights == "coherence" else np.ones_like(sp.freq_hz)

    unc = propagate(chosen, spectrum_of, f_fit, j_fit, w_fit, t, chain, sens,
                    contacts={"contact_sample": zc_std.get("sample", 0.0),
                              "contact_reference": zc_std.get("reference", 0.0)},
                    lever=lever, fit_weights=fit_weights,
                    type_b={**spectrum_of.type_b, **receding_type_b})
    j_t = chosen.creep(t, chosen.theta)
    j0, jinf = chosen.limits(chosen.theta)
    return PointResult(
        status="ok", freq_hz=spec.freq_hz, J=spec.J, coherence=spec.coherence,
        creep_t=t, creep_J=j_t, creep_J_std=unc.creep_std,
        instantaneous=1.0 / j0, instantaneous_std=unc.j0_std / j0**2,
        relaxed=1.0 / jinf, relaxed_std=unc.jinf_std / jinf**2,
        adhesion_force=float(adhesion), static_indentation=ind.static_indentation,
        normal_load=float(np.mean(force)) - float(adhesion), fit_residual=chosen.residual_rms,
        band=spec.band, model=chosen, prony=prony, contact_sample=zc["sample"],
        contact_reference=zc["reference"], indentation=ind.indentation, force=force,
        uncertainty_budget=unc.budget)

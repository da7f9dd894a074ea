"""Configuration of a measurement (`spmdaq measure --config FILE`).

One TOML file may hold both the measurement tables below and the emulator's tables
(`daq`, `piezo`, `cantilever`, `samples`, `stage`, `noise`, `engine`, see
`spmdaq emulate --print-config`); the emulator tables apply only to the embedded emulator.
Units are SI unless a key says otherwise.
"""

from __future__ import annotations

import copy
import math
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from spmdaq.analysis.cantilever import CANTILEVER_MODELS
from spmdaq.contact.geometry import TIP_SHAPES
from spmdaq.protocol.errors import ConfigurationError

EMULATOR_TABLES = ("daq", "piezo", "cantilever", "samples", "stage", "noise", "engine",
                   "faults", "variation", "contact")

DEFAULTS: dict[str, dict[str, Any]] = {
    "measure": {
        "sample_rate": 50e3,  # S/s
        "normal_load": 10e-9,  # m of deflection: approach setpoint and mean of z_d
        "seed": 0,  # excitation and emulator noise
        "ao_min": -10.0,  # V, host safety limits on the piezo drive
        "ao_max": 10.0,
        "ao_slew": 1.0,  # V/sample
        "deflection_max": 8.0,  # V, tip-crash limit (aborts the run in the target)
    },
    "excitation": {
        "cutoff_hz": 4500.0,
        "duration": 6.0,  # s per copy
        "rms": 2e-9,  # m of deflection
        "copies": 3,
        "preroll": 0.05,  # s, smooth ramp from the held AO value into the drive
    },
    "miic": {
        "max_iterations": 10,
        "target_error": 0.01,  # in-band relative RMS error
        "probe_rms": 0.01,  # V, broadband probe that chooses alpha
        # where the desired output needs more drive than the AO limits allow (issue 22):
        # "bins" scales the target in the bins the projection cut, "global" the whole target
        "limit_strategy": "bins",
    },
    "calibration": {
        "skip": False,  # use the configured values below instead of calibrating
        "spring_constant": 0.065,  # N/m, used when skipped
        "invols_nm_per_volt": 85.0,  # used when skipped
        "z_sensor_nm_per_volt": 100.0,  # factory calibration of the z position sensor
        "temperature": 295.0,  # K
        "thermal_duration": 30.0,  # s of free-cantilever thermal noise (k to ~0.6 % rms)
        # k = thermal_correction k_B T / <d*^2>: 0.817 for the first mode of a rectangular
        # lever read by an optical lever with static invols (Butt & Jaschke 1995); 1 for a
        # point mass read at its end
        "thermal_correction": 0.817,
        "lever_model_uncertainty": 0.02,  # relative std of that factor (real lever vs model)
        "temperature_uncertainty": 1.0,  # K, standard uncertainty of the lever's temperature
        # priors of the configured k and invols, used when calibration.skip = true
        "spring_constant_uncertainty": 0.10,  # relative std (datasheet k: +/- 10 %)
        "invols_uncertainty": 0.05,  # relative std
        # z sensor on a step-height standard (docs/calibration.md): the stage site, the lateral
        # distance from the step edge of each approach (lower terrace at -x, upper at +x) and
        # the standard's certificate
        "zsensor": True,  # calibrate the z sensor where the stage offers step_site
        "step_site": "step_standard",
        "step_offset": 2e-6,  # m
        "step_height": 100.0e-9,  # m, certified step height
        # the certificate's standard uncertainty: a certificate's "100.0 +/- 0.5 nm" is an
        # expanded uncertainty U = k u (k = 2, ~95 %; JCGM 100:2008 7.2.2-7.2.4), so u = U / 2
        "step_height_std": 0.25e-9,  # m
        # the force curves on the two terraces: their own retract, so that the retracted tip
        # clears the step however short the measurement's (e.g. a map's) force curves are
        "step_retract_volts": 4.0,  # V
        "step_force_curve_duration": 0.4,  # s
        "step_overshoot_volts": 1.0,  # V
        # tip radius (and half angle) on a reference elastomer of certified modulus
        "tip": True,  # calibrate the tip where the stage offers tip_site
        "tip_site": "ref_elastomer",
        "tip_loads": [10e-9, 40e-9, 120e-9],  # m of deflection: maximum loads of the curves
        "reference_modulus": 2.5e6,  # Pa, certified Young's modulus
        "reference_modulus_rel_std": 0.01,  # relative standard uncertainty (certificate 2 %, k = 2)
        "reference_poisson": 0.5,
        # the tip calibration's own force curves (a map's short pixel curves would not free
        # the tip from the elastomer): first retract, its duration, overshoot and dwell
        "tip_retract_volts": 4.0,  # V (grown x1.6 until the curve frees the tip)
        "tip_force_curve_duration": 0.4,  # s at tip_retract_volts
        # V past the approach position. 6 V reaches the soft sample's working depth (~80 nm,
        # where its geometry function is used; 1 V stops near the cap, R cos^2(alpha) ~ 38 nm,
        # and radius and angle then trade off: J(t) up to 7 % off, docs/analysis.md "The
        # fleet"), but the piezo's creep after that excursion can pull the tip off a lightly
        # loaded contact in the MIIC trials that follow (open): 1 V stays the default
        "tip_overshoot_volts": 1.0,
        "tip_force_curve_dwell": 0.2,  # s
        "force_curve_retract_volts": 4.0,
        "force_curve_overshoot_volts": 1.0,  # extend past 0 V: hysteresis shortens the return
        "force_curve_duration": 0.4,  # s for the whole retract-and-extend curve
        "force_curve_dwell": 0.2,  # s held retracted before the extension (surface recovery)
        "resonance_hz": 10000.0,  # Hz, free resonance, used when skipped (else thermal fit)
        "quality_factor": 20.0,  # free Q, used when skipped (else thermal fit)
        "z_sensor_uncertainty": 0.01,  # relative std of the factory z-sensor scale (prior)
        # the DAQ's AI anti-alias filter, which the thermal fit divides out: a fact of the card.
        # Unless the file sets them, both come from the device (IDENTIFY's channel record, or
        # DAQmx AI.Lowpass.CutoffFreq); 0 Hz = no filter
        "ai_filter_hz": 0.0,  # Hz, Butterworth corner
        "ai_filter_order": 4,  # Butterworth order
    },
    "approach": {
        "max_travel": 25e-6,  # m of coarse z travel
        "retract_distance": 2e-6,  # m
        "timeout": 60.0,  # s
    },
    "analysis": {
        "band_hz": [1.0, 4500.0],  # Hz, usable band of the complex compliance
        "model": "auto",  # "prony" | "kww" | "auto" (lower BIC), docs/analysis.md
        "prony_terms": 0,  # 0: number of Prony terms picked from the data (BIC); N > 0 forces N
        # the operator's tip: a spherically capped cone (Briscoe) by default, as real tips
        # are; also "paraboloid" | "sphere" | "cone" | "pyramid3" | "pyramid4"
        "tip_shape": "sphero_cone",
        "tip_radius": 57e-9,  # m, nominal (datasheet); the tip calibration replaces it
        "tip_half_angle_deg": 35.0,  # deg, nominal half-opening angle of the cone
        "tip_radius_uncertainty": 0.15,  # relative std of the nominal radius (prior)
        "tip_half_angle_uncertainty": 0.05,  # relative std of the nominal half angle (prior)
        "poisson": 0.5,  # of the soft sample (PDMS)
        # "beam" (rectangular lever, optical-lever readout) | "oscillator" | "quasi_static"
        # (the seed's P = k d)
        "cantilever_model": "beam",
        "piezo_actuates": "tip",  # "tip" (tip-scanning head) | "sample"
        # the drive's receding phases: "ting" (creep-form estimate corrected by a forward
        # model of the unilateral contact, docs/analysis.md) | "creep_form" (no correction)
        "receding_contact": "ting",
        "adhesion_model": "auto",  # "auto" (JKR-DMT by the Tabor parameter) | "dmt"
    },
    "nidaqmx": {  # channel roles on a nidaqmx:// device (docs/nidaqmx.md): the card's
        # terminals; a role named in the --device URL's query wins over this table
        "ao": "ao0",  # AO terminal driving the piezo amplifier
        "deflection": "ai0",  # AI terminal of the deflection signal
        "zsensor": "ai1",  # AI terminal of the z position sensor
    },
    "map": {  # spmdaq map (docs/maps.md); the tables above apply to its setup and pixels
        "period": 0.25,  # s, one copy of the per-pixel drive (f_lo = 1/period)
        "reference": "sapphire",  # the hard reference site the drive is learned and played on
        "retract_distance": 100e-9,  # m, coarse lift between pixels
        "preroll": 0.01,  # s, ramp into the drive per pixel (and the park ramp)
        # per-pixel force curve (contact point, adhesion): at the single point's extension
        # speed (~25 V/s); a 2x faster one biases the contact point on creeping PDMS
        # and with it J(t) by ~4 %
        "force_curve_duration": 0.19,  # s
        "force_curve_retract_volts": 2.0,  # V: frees the tip (100 nm at 50 nm/V)
        "force_curve_overshoot_volts": 0.4,  # V
        # the retract is fast and the curve dwells retracted before the extension: on an
        # adhesive viscoelastic phase the surface must recover from its indent before the
        # re-touch (spmdaq/maps/force_curve.py); 0.02 + 0.059 s replace the 0.079 s retract
        "force_curve_retract_time": 0.02,  # s
        "force_curve_dwell": 0.059,  # s
        "model": "prony",  # per-pixel model (the analysis table's choice, fixed for speed)
        "prony_terms": 4,  # per-pixel Prony terms (0 = picked by BIC per pixel, ~50x slower)
    },
}

_POSITIVE = {"calibration.step_offset", "calibration.step_height",
             "calibration.step_retract_volts", "calibration.step_force_curve_duration",
             "calibration.tip_retract_volts", "calibration.tip_force_curve_duration",
             "calibration.reference_modulus", "measure.sample_rate", "measure.normal_load",
             "excitation.cutoff_hz",
             "excitation.duration", "excitation.rms", "miic.probe_rms",
             "calibration.spring_constant", "calibration.invols_nm_per_volt",
             "calibration.z_sensor_nm_per_volt", "calibration.temperature",
             "calibration.thermal_duration", "calibration.thermal_correction",
             "calibration.force_curve_retract_volts", "calibration.force_curve_overshoot_volts",
             "calibration.force_curve_duration",
             "approach.max_travel", "analysis.tip_radius", "approach.retract_distance",
             "calibration.resonance_hz", "calibration.quality_factor",
             "analysis.tip_half_angle_deg",
             "approach.timeout",
             "measure.ao_slew", "measure.deflection_max", "miic.target_error",
             "map.period", "map.retract_distance", "map.force_curve_duration",
             "map.force_curve_retract_volts", "map.force_curve_retract_time"}


#: List keys of any length >= 1, every element > 0.
_POSITIVE_LISTS = {"calibration.tip_loads"}

#: Keys that take one of a few words.
CHOICES = {"analysis.model": ("prony", "kww", "auto"),
           "analysis.tip_shape": tuple(TIP_SHAPES),  # spmdaq.contact's registered laws
           "analysis.cantilever_model": CANTILEVER_MODELS,
           "analysis.piezo_actuates": ("tip", "sample"),
           "analysis.receding_contact": ("ting", "creep_form"),
           "analysis.adhesion_model": ("auto", "dmt"),
           "miic.limit_strategy": ("bins", "global")}

#: Relative uncertainties: >= 0 and < 1.
_RELATIVE = {"calibration.z_sensor_uncertainty", "calibration.lever_model_uncertainty",
             "calibration.spring_constant_uncertainty", "calibration.invols_uncertainty",
             "calibration.reference_modulus_rel_std", "analysis.tip_radius_uncertainty",
             "analysis.tip_half_angle_uncertainty"}
_NON_NEGATIVE = {"calibration.ai_filter_hz", "calibration.temperature_uncertainty",
                 "calibration.step_height_std", "calibration.force_curve_dwell",
                 "map.force_curve_dwell"}


#: Keys naming an NI card's terminal: the kind ('ao' or 'ai') followed by its number.
_TERMINALS = {"nidaqmx.ao": "ao", "nidaqmx.deflection": "ai", "nidaqmx.zsensor": "ai"}


class MeasureConfigError(ConfigurationError):
    """A measurement configuration key is unknown or has a bad value (the key is named;
    ``request`` is the key, ``value`` the value given, where one key is at fault)."""


def _check(table: str, key: str, value: Any, default: Any) -> Any:
    try:
        return _check_value(table, key, value, default)
    except MeasureConfigError as exc:
        exc.request, exc.value = f"{table}.{key}", value
        raise


def _check_value(table: str, key: str, value: Any, default: Any) -> Any:
    name = f"{table}.{key}"
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise MeasureConfigError(f"config key '{name}' = {value!r}: must be true or false")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise MeasureConfigError(f"config key '{name}' = {value!r}: must be an integer >= 0")
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(
                value):
            raise MeasureConfigError(f"config key '{name}' = {value!r}: must be a number")
        if name in _POSITIVE and value <= 0:
            raise MeasureConfigError(f"config key '{name}' = {value!r}: must be > 0")
        if name in _NON_NEGATIVE and value < 0:
            raise MeasureConfigError(f"config key '{name}' = {value!r}: must be >= 0")
        if name in _RELATIVE and not 0 <= value < 1:
            raise MeasureConfigError(f"config key '{name}' = {value!r}: must be a relative "
                                     "uncertainty in [0, 1)")
        return float(value)
    if isinstance(default, list) and name in _POSITIVE_LISTS:
        if not isinstance(value, list) or not value or not all(
                isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)
                and x > 0 for x in value):
            raise MeasureConfigError(f"config key '{name}' = {value!r}: must be a non-empty "
                                     "list of numbers > 0")
        return [float(x) for x in value]
    if isinstance(default, list):
        if not isinstance(value, list) or len(value) != len(default) or not all(
                isinstance(x, int | float) and not isinstance(x, bool) for x in value):
            raise MeasureConfigError(f"config key '{name}' = {value!r}: must be a list of "
                                     f"{len(default)} numbers")
        return [float(x) for x in value]
    if name in _TERMINALS:
        kind = _TERMINALS[name]
        if not (isinstance(value, str) and value.startswith(kind) and value[2:].isdigit()):
            raise MeasureConfigError(f"config key '{name}' = {value!r}: must be an "
                                     f"{kind.upper()} terminal name like '{default}'")
        return value
    if name in CHOICES and value not in CHOICES[name]:
        raise MeasureConfigError(f"config key '{name}' = {value!r}: must be one of "
                                 + ", ".join(repr(c) for c in CHOICES[name]))
    return value


def parse_measure_config(tables: Mapping[str, Any]) -> tuple[dict[str, dict[str, Any]],
                                                              dict[str, Any]]:
    """Split a TOML document into (measurement config with defaults, emulator overrides)."""
    measure = copy.deepcopy(DEFAULTS)
    emulator: dict[str, Any] = {}
    for table, content in tables.items():
        if table in EMULATOR_TABLES:
            emulator[table] = content
            continue
        if table not in DEFAULTS or not isinstance(content, Mapping):
            raise MeasureConfigError(f"unknown config table '{table}'", request=table)
        for key, value in content.items():
            if key not in DEFAULTS[table]:
                raise MeasureConfigError(f"unknown config key '{table}.{key}'",
                                         request=f"{table}.{key}", value=value)
            measure[table][key] = _check(table, key, value, DEFAULTS[table][key])
    ex = measure["excitation"]
    if ex["copies"] < 3:
        raise MeasureConfigError("config key 'excitation.copies' must be >= 3 (the first "
                                 "copy absorbs transients, two steady copies estimate noise)")
    if ex["cutoff_hz"] >= measure["measure"]["sample_rate"] / 2:
        raise MeasureConfigError("config key 'excitation.cutoff_hz' must be below Nyquist")
    if measure["nidaqmx"]["deflection"] == measure["nidaqmx"]["zsensor"]:
        raise MeasureConfigError("config keys 'nidaqmx.deflection' and 'nidaqmx.zsensor' "
                                 "name the same terminal")
    lo, hi = measure["analysis"]["band_hz"]
    if not 0 < lo < hi:
        raise MeasureConfigError("config key 'analysis.band_hz' must be [lo, hi] with 0 < lo < hi")
    return measure, emulator


def load_measure_config(path: str | Path | None = None) -> tuple[dict[str, dict[str, Any]],
                                                                 dict[str, Any]]:
    """Defaults, or the defaults overridden by the TOML file at `path`."""
    if path is None:
        return parse_measure_config({})
    return parse_measure_config(read_toml(path))


def read_toml(path: str | Path) -> dict[str, Any]:
    """The tables of the TOML file at `path`; MeasureConfigError if unreadable or not TOML."""
    try:
        return tomllib.loads(Path(path).read_text())
    except OSError as exc:
        raise MeasureConfigError(f"cannot read config file {path}: {exc.strerror}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise MeasureConfigError(f"config file {path} is not valid TOML: {exc}") from exc

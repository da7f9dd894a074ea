"""Emulator configuration: one TOML file, defaults shipped beside this module.

`load_config()` returns the defaults; `load_config(path)` overrides any subset of them. Every
key is checked: unknown keys and bad values are refused with a `ConfigError` naming the key.
"""

from __future__ import annotations

import copy
import math
import tomllib
from collections.abc import Callable, Mapping
from importlib import resources
from pathlib import Path
from typing import Any

from spmdaq.protocol.errors import ConfigurationError

DEFAULT_CONFIG_TEXT = resources.files(__package__).joinpath("default_config.toml").read_text()

SAMPLE_RATE_RANGE = (10e3, 200e3)
CLOCKS = ("realtime", "freerun")
DYNAMICS = ("quasi_static", "oscillator")
ACTUATES = ("sample", "tip")
TIP_SHAPES = ("paraboloid", "sphere", "cone", "sphero_cone")
CANTILEVER_MODELS = ("point_mass", "beam")
CONTACT_MODELS = ("mdr", "creep_form")
MATERIAL_MODELS = ("prony", "kww")


class ConfigError(ConfigurationError):  # a ValueError, and a spmdaq.SpmdaqError
    """A configuration key is unknown or has a bad value; the message names the key."""


def _positive(v: float) -> bool:
    return v > 0


def _non_negative(v: float) -> bool:
    return v >= 0


def _fraction(v: float) -> bool:
    return 0 <= v < 1


def _poisson(v: float) -> bool:
    return -1 < v <= 0.5


def _any(v: float) -> bool:
    return True


# key -> (kind, check, what the check demands). kind: float, int, str, floats (list of float).
_Rule = tuple[str, Callable[[Any], bool], str]
SCHEMA: dict[str, _Rule] = {
    "daq.sample_rate": ("float", lambda v: SAMPLE_RATE_RANGE[0] <= v <= SAMPLE_RATE_RANGE[1],
                        "between 10e3 and 200e3 S/s"),
    "daq.ao_range": ("float", _positive, "> 0 V"),
    "daq.ai_range": ("float", _positive, "> 0 V"),
    "daq.bits": ("int", lambda v: 8 <= v <= 16, "between 8 and 16 (codes travel as int16)"),
    "daq.latency_samples": ("int", lambda v: 1 <= v <= 64, "between 1 and 64 samples"),
    "daq.ai_filter_hz": ("float", _non_negative, ">= 0 Hz (0 = no anti-alias filter)"),
    "piezo.gain_nm_per_volt": ("float", _positive, "> 0 nm/V"),
    "piezo.resonance_hz": ("float", _positive, "> 0 Hz"),
    "piezo.damping_ratio": ("float", lambda v: 0 < v < 1, "between 0 and 1"),
    "piezo.higher_modes_hz": ("floats", lambda v: all(x > 0 for x in v), "> 0 Hz each"),
    "piezo.higher_modes_damping": ("floats", lambda v: all(0 < x < 1 for x in v),
                                   "between 0 and 1 each"),
    "piezo.higher_modes_weight": ("floats", lambda v: all(0 <= x for x in v) and sum(v) < 1,
                                  ">= 0 each and summing to < 1"),
    "piezo.hysteresis_width": ("float", lambda v: 0 <= v <= 0.3, "between 0 and 0.3"),
    "piezo.hysteresis_operators": ("int", lambda v: 1 <= v <= 64, "between 1 and 64"),
    "piezo.creep_fraction": ("float", _fraction, "between 0 and 1"),
    "piezo.creep_tau": ("float", _positive, "> 0 s"),
    "piezo.z_sensor_nm_per_volt": ("float", _positive, "> 0 nm/V"),
    "piezo.creep_per_decade": ("float", lambda v: 0 <= v <= 0.05, "between 0 and 0.05"),
    "piezo.creep_reference_s": ("float", lambda v: 1e-3 <= v <= 100, "between 1e-3 and 100 s"),
    "piezo.z_sensor_nonlinearity": ("float", lambda v: -0.05 <= v <= 0.05,
                                    "between -0.05 and 0.05 (of the stroke)"),
    "noise.z_drift_rate": ("float", _any, "a rate in m/s"),
    "noise.z_drift_random_walk": ("float", _non_negative, ">= 0 m/sqrt(s)"),
    "piezo.actuates": ("str", lambda v: v in ACTUATES, "'sample' or 'tip'"),
    "cantilever.spring_constant": ("float", _positive, "> 0 N/m"),
    "cantilever.invols_nm_per_volt": ("float", _positive, "> 0 nm/V"),
    "cantilever.tip_radius": ("float", _positive, "> 0 m"),
    "cantilever.tip_shape": ("str", lambda v: v in TIP_SHAPES,
                             "'paraboloid', 'sphere', 'cone' or 'sphero_cone'"),
    "cantilever.tip_half_angle_deg": ("float", lambda v: 0 < v < 90, "between 0 and 90 degrees"),
    "cantilever.dynamics": ("str", lambda v: v in DYNAMICS, "'quasi_static' or 'oscillator'"),
    "cantilever.integrator": ("str", lambda v: v in ("exact", "bdf2"), "'exact' or 'bdf2'"),
    "cantilever.free_resonance_hz": ("float", _positive, "> 0 Hz"),
    "cantilever.quality_factor": ("float", lambda v: v > 0.5, "> 0.5"),
    "cantilever.temperature": ("float", _non_negative, ">= 0 K"),
    "cantilever.model": ("str", lambda v: v in CANTILEVER_MODELS, "'point_mass' or 'beam'"),
    "cantilever.higher_modes_quality_factor": ("floats", lambda v: len(v) == 2
                                               and all(x > 0.5 for x in v),
                                               "two quality factors > 0.5 (modes 2 and 3)"),
    "contact.model": ("str", lambda v: v in CONTACT_MODELS, "'mdr' or 'creep_form'"),
    "contact.mdr_elements": ("int", lambda v: 16 <= v <= 20000, "between 16 and 20000"),
    "contact.mdr_max_depth": ("float", _positive, "> 0 m"),
    "contact.tabor_z0": ("float", _positive, "> 0 m"),
    "samples.pdms.work_of_adhesion": ("float", _non_negative, ">= 0 J/m^2"),
    "samples.sapphire.work_of_adhesion": ("float", _non_negative, ">= 0 J/m^2"),
    "samples.pdms.J0": ("float", _positive, "> 0 1/Pa"),
    "samples.pdms.Ji": ("floats", lambda v: len(v) > 0, "a non-empty list (1/Pa)"),
    "samples.pdms.tau_i": ("floats", lambda v: len(v) > 0 and all(x > 0 for x in v),
                           "a non-empty list of retardation times > 0 s"),
    "samples.pdms.poisson": ("float", _poisson, "between -1 and 0.5"),
    "samples.pdms.surface_height": ("float", _any, "a height in m"),
    "samples.pdms.model": ("str", lambda v: v in MATERIAL_MODELS, "'prony' or 'kww'"),
    "samples.pdms.Jg": ("float", _positive, "> 0 1/Pa"),
    "samples.pdms.Je": ("float", _positive, "> 0 1/Pa"),
    "samples.pdms.tau": ("float", _positive, "> 0 s"),
    "samples.pdms.beta": ("float", lambda v: 0.1 <= v <= 1, "between 0.1 and 1"),
    "samples.pdms.adhesion_force": ("float", _non_negative, ">= 0 N"),
    "samples.sapphire.youngs_modulus": ("float", _positive, "> 0 Pa"),
    "samples.sapphire.poisson": ("float", _poisson, "between -1 and 0.5"),
    "samples.sapphire.surface_height": ("float", _any, "a height in m"),
    "samples.sapphire.adhesion_force": ("float", _non_negative, ">= 0 N"),
    "stage.move_time": ("float", _non_negative, ">= 0 s"),
    "stage.xy_speed": ("float", _positive, "> 0 m/s"),
    "stage.z_speed": ("float", _positive, "> 0 m/s"),
    "stage.z_start": ("float", _any, "a position in m"),
    "noise.deflection_rms": ("float", _non_negative, ">= 0 m"),
    "noise.drift_rate_rms": ("float", _non_negative, ">= 0 m/sqrt(s)"),
    "noise.z_sensor_rms": ("float", _non_negative, ">= 0 m"),
    "noise.seed": ("int", lambda v: 0 <= v < 2**63, "between 0 and 2**63 - 1"),
    "faults.corrupt_rate": ("float", lambda v: 0 <= v < 1, "between 0 and 1"),
    "faults.drop_rate": ("float", lambda v: 0 <= v < 1, "between 0 and 1"),
    "faults.stall_at_sample": ("int", lambda v: v >= -1, ">= -1 (-1 = never)"),
    "faults.stall_seconds": ("float", _non_negative, ">= 0 s"),
    "faults.stall_every_samples": ("int", lambda v: v == -1 or v > 0, "> 0, or -1 = once"),
    "faults.die_at_sample": ("int", lambda v: v >= -1, ">= -1 (-1 = never)"),
    "faults.disconnect_at_sample": ("int", lambda v: v >= -1, ">= -1 (-1 = never)"),
    "faults.stage_fault_at_motion": ("int", lambda v: v >= -1 and v != 0, ">= 1, or -1 = never"),
    "engine.block_size": ("int", lambda v: 16 <= v <= 65536, "between 16 and 65536 samples"),
    "engine.clock": ("str", lambda v: v in CLOCKS, "'realtime' or 'freerun'"),
    "engine.max_lead_blocks": ("int", lambda v: 1 <= v <= 1000, "between 1 and 1000"),
    # the emulated NI card (--nidaqmx-grpc, docs/nidaqmx.md): its name and the SPM signals'
    # terminals, the keys of a measurement configuration's [nidaqmx] table
    "nidaqmx.device": ("str", lambda v: v.isidentifier(), "a device name like Dev1"),
    "nidaqmx.ao": ("str", lambda v: v in ("ao0", "ao1"), "'ao0' or 'ao1'"),
    "nidaqmx.deflection": ("str", lambda v: v in [f"ai{i}" for i in range(16)],
                           "one of ai0..ai15"),
    "nidaqmx.zsensor": ("str", lambda v: v in [f"ai{i}" for i in range(16)],
                        "one of ai0..ai15"),
    # the instrument as built (firmware_sim/variation.py): seed, relative standard deviations
    "variation.seed": ("int", lambda v: -1 <= v < 2**63, "-1 (off) or a seed >= 0"),
    **{f"variation.{name}": ("float", lambda v: 0 <= v <= 0.25,
                             "a relative standard deviation between 0 and 0.25")
       for name in ("tip_radius", "tip_half_angle_deg", "spring_constant", "invols",
                    "z_sensor_scale", "free_resonance_hz", "quality_factor", "ai_filter_hz",
                    "material_scale")},
}


# Leaves of any [samples.<name>] table (every such table is a stage site). The pdms and
# sapphire tables keep their SCHEMA rules above; other tables are checked leaf by leaf here and
# take SAMPLE_DEFAULTS for what they leave out (docs/emulator.md, "Sites").
SAMPLE_LEAVES: dict[str, _Rule] = {
    "J0": ("float", _positive, "> 0 1/Pa"),
    "Ji": ("floats", lambda v: True, "a list (1/Pa)"),
    "tau_i": ("floats", lambda v: all(x > 0 for x in v), "a list of retardation times > 0 s"),
    "youngs_modulus": ("float", _positive, "> 0 Pa"),
    "poisson": ("float", _poisson, "between -1 and 0.5"),
    "surface_height": ("float", _any, "a height in m"),
    "matrix": ("str", lambda v: bool(v), "the name of another [samples.<name>] table"),
    "inclusion": ("str", lambda v: bool(v), "the name of another [samples.<name>] table"),
    "inclusions": ("points", lambda v: all(p[2] > 0 for p in v),
                   "a list of [x, y, r] in m with r > 0"),
    "inclusion_height": ("float", _any, "a topography step in m"),
    "model": ("str", lambda v: v in MATERIAL_MODELS, "'prony' or 'kww'"),
    "Jg": ("float", _positive, "> 0 1/Pa"),
    "Je": ("float", _positive, "> 0 1/Pa"),
    "tau": ("float", _positive, "> 0 s"),
    "beta": ("float", lambda v: 0.1 <= v <= 1, "between 0.1 and 1"),
    "adhesion_force": ("float", _non_negative, ">= 0 N"),
    "work_of_adhesion": ("float", _non_negative, ">= 0 J/m^2"),
    # certified standards (docs/emulator.md, "Calibration sites"): a step-height standard's
    # terrace step at x = 0 (upper terrace for x >= 0) and its certificate, a reference
    # elastomer's certified modulus; the as-built unit draws the true values from them
    "step_height": ("float", _non_negative, ">= 0 m"),
    "step_height_std": ("float", _non_negative, ">= 0 m (the certificate's standard uncertainty)"),
    "youngs_modulus_std_rel": ("float", lambda v: 0 <= v < 0.5,
                               "a relative standard uncertainty between 0 and 0.5"),
}
SAMPLE_DEFAULTS: dict[str, Any] = {
    # a table that names no material gets the seed's PDMS Prony table
    "J0": 9.11e-6, "Ji": [-2.08e-6, -1.53e-6, -1.51e-6, -2.37e-6],
    "tau_i": [25.28e-3, 2.90e-3, 0.47e-3, 0.05e-3],
    "poisson": 0.5, "surface_height": 2.0e-6,
}
PATTERN_LEAVES = ("matrix", "inclusion", "inclusions", "inclusion_height")


def _rule(key: str) -> _Rule | None:
    """The check of a flat key: SCHEMA, or a leaf of any [samples.<name>] table."""
    if key in SCHEMA:
        return SCHEMA[key]
    parts = key.split(".")
    if len(parts) == 3 and parts[0] == "samples" and parts[1]:
        return SAMPLE_LEAVES.get(parts[2])
    return None


def sample_names(config: Mapping[str, Any]) -> list[str]:
    """Every [samples.<name>] table, in configuration order: the stage's sites (site code =
    index; pdms = 0 and sapphire = 1 in the default configuration)."""
    names: list[str] = []
    for key in config:
        parts = key.split(".")
        if len(parts) == 3 and parts[0] == "samples" and parts[1] not in names:
            names.append(parts[1])
    return names


class Config(Mapping[str, Any]):
    """Validated emulator configuration, read with dotted keys: ``cfg["piezo.resonance_hz"]``."""

    def __init__(self, values: Mapping[str, Any]):
        self._values = dict(values)

    def __getitem__(self, key: str) -> Any:
        return self._values[key]

    def __iter__(self):
        return iter(self._values)

    def __len__(self) -> int:
        return len(self._values)

    def replace(self, **dotted: Any) -> Config:
        """A copy with some keys changed, e.g. ``cfg.replace(**{"noise.seed": 3})``; checked."""
        merged = dict(self._values)
        for key, value in dotted.items():
            if _rule(key) is None:
                raise ConfigError(f"unknown config key '{key}'")
            merged[key] = _checked(key, value)
        _check_cross(merged)
        return Config(merged)

    def to_toml(self) -> str:
        """The configuration as TOML text, grouped by table."""
        tables: dict[str, list[str]] = {}
        for key in self._values:
            table, _, leaf = key.rpartition(".")
            tables.setdefault(table, []).append(f"{leaf} = {_toml_value(self._values[key])}")
        return "\n\n".join(f"[{t}]\n" + "\n".join(lines) for t, lines in tables.items()) + "\n"

    def __repr__(self) -> str:
        return f"Config({len(self)} keys, seed={self._values['noise.seed']})"


def _toml_value(v: Any) -> str:
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(v)


def _flatten(table: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    flat: dict[str, Any] = {}
    for name, value in table.items():
        key = f"{prefix}{name}"
        if isinstance(value, Mapping):
            flat.update(_flatten(value, key + "."))
        else:
            flat[key] = value
    return flat


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _checked(key: str, value: Any) -> Any:
    rule = _rule(key)
    if rule is None:
        raise ConfigError(f"unknown config key '{key}'")
    kind, check, demand = rule
    bad = ConfigError(f"config key '{key}' = {value!r}: must be {demand}")
    if kind == "float":
        if not _is_number(value):
            raise bad
        value = float(value)
    elif kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad
    elif kind == "str":
        if not isinstance(value, str):
            raise bad
    elif kind == "floats":
        if not isinstance(value, list | tuple) or not all(_is_number(x) for x in value):
            raise bad
        value = [float(x) for x in value]
    elif kind == "points":
        if not isinstance(value, list | tuple) or not all(
                isinstance(p, list | tuple) and len(p) == 3 and all(_is_number(x) for x in p)
                for p in value):
            raise bad
        value = [[float(x) for x in p] for p in value]
    if not check(value):
        raise bad
    return value


def _check_cross(values: Mapping[str, Any]) -> None:
    """Checks between keys: list lengths that must agree."""
    ji, tau = values["samples.pdms.Ji"], values["samples.pdms.tau_i"]
    if len(ji) != len(tau):
        raise ConfigError(
            f"config keys 'samples.pdms.Ji' ({len(ji)} terms) and 'samples.pdms.tau_i' "
            f"({len(tau)} terms) must have equal length"
        )
    if values["samples.pdms.J0"] + sum(ji) <= 0:
        raise ConfigError("config key 'samples.pdms.Ji': J(0) = J0 + sum(Ji) must be > 0")
    _check_samples(values)
    modes = [values[f"piezo.higher_modes_{k}"] for k in ("hz", "damping", "weight")]
    if len({len(m) for m in modes}) != 1:
        raise ConfigError(
            "config keys 'piezo.higher_modes_hz', 'piezo.higher_modes_damping' and "
            "'piezo.higher_modes_weight' must have equal length"
        )
    nyquist = values["daq.sample_rate"] / 2
    for key in ("piezo.resonance_hz", "piezo.higher_modes_hz", "cantilever.free_resonance_hz"):
        freqs = values[key] if isinstance(values[key], list) else [values[key]]
        if any(f >= nyquist for f in freqs):
            raise ConfigError(f"config key '{key}': must lie below Nyquist ({nyquist:g} Hz)")
    _check_kww(values)


def _check_kww(values: Mapping[str, Any]) -> None:
    """Every sample table with model = 'kww': Jg, Je, tau and beta given, and Je > Jg."""
    for name in sample_names(values):
        key = f"samples.{name}"
        if values.get(f"{key}.model", "prony") != "kww":
            continue
        missing = [leaf for leaf in ("Jg", "Je", "tau", "beta") if f"{key}.{leaf}" not in values]
        if missing:
            raise ConfigError(f"config table '{key}': model 'kww' needs {', '.join(missing)}")
        if not values[f"{key}.Je"] > values[f"{key}.Jg"]:
            raise ConfigError(f"config keys '{key}.Je' and '{key}.Jg': a KWW creep needs "
                              "Je (relaxed) > Jg (glassy compliance), 1/Pa")


def _check_samples(values: Mapping[str, Any]) -> None:
    """Every sample table: Prony lists of equal length, J(0) > 0, patterns naming two other
    uniform tables."""
    names = sample_names(values)
    for name in names:
        key = f"samples.{name}"
        ji, tau = values.get(f"{key}.Ji"), values.get(f"{key}.tau_i")
        if ji is not None and tau is not None and len(ji) != len(tau):
            raise ConfigError(f"config keys '{key}.Ji' and '{key}.tau_i' must have equal length")
        if f"{key}.J0" in values and values[f"{key}.J0"] + sum(ji or []) <= 0:
            raise ConfigError(f"config key '{key}.Ji': J(0) = J0 + sum(Ji) must be > 0")
        given = [leaf for leaf in PATTERN_LEAVES if f"{key}.{leaf}" in values]
        if not given:
            continue
        for leaf in ("matrix", "inclusion"):
            other = values.get(f"{key}.{leaf}")
            if other is None:
                raise ConfigError(f"config table '{key}': a two-phase site needs both "
                                  "'matrix' and 'inclusion'")
            if other == name or other not in names:
                raise ConfigError(f"config key '{key}.{leaf}' = {other!r}: must name another "
                                  f"[samples.<name>] table (have {names})")
            if f"samples.{other}.matrix" in values:
                raise ConfigError(f"config key '{key}.{leaf}' = {other!r}: names a two-phase "
                                  "site; the phases must be uniform tables")


def _fill_sample_defaults(merged: dict[str, Any]) -> None:
    """Tables other than those of SCHEMA: documented defaults for the keys left out."""
    for name in sample_names(merged):
        key = f"samples.{name}"
        if f"{key}.J0" in SCHEMA:
            continue
        names_material = any(f"{key}.{leaf}" in merged
                             for leaf in ("J0", "Ji", "tau_i", "youngs_modulus"))
        if f"{key}.youngs_modulus" not in merged:
            if not names_material:
                for leaf in ("J0", "Ji", "tau_i"):
                    merged[f"{key}.{leaf}"] = copy.deepcopy(SAMPLE_DEFAULTS[leaf])
            merged.setdefault(f"{key}.J0", SAMPLE_DEFAULTS["J0"])
            merged.setdefault(f"{key}.Ji", [])
            merged.setdefault(f"{key}.tau_i", [])
        for leaf in ("poisson", "surface_height"):
            merged.setdefault(f"{key}.{leaf}", SAMPLE_DEFAULTS[leaf])


def parse_config(overrides: Mapping[str, Any] | None = None) -> Config:
    """Defaults merged with a (nested, TOML-shaped) table of overrides, all checked."""
    values = _flatten(tomllib.loads(DEFAULT_CONFIG_TEXT))
    merged = copy.deepcopy(values)
    for key, value in _flatten(overrides or {}).items():
        if _rule(key) is None:
            raise ConfigError(f"unknown config key '{key}'")
        merged[key] = value
    samples = (overrides or {}).get("samples", {})
    for name in samples if isinstance(samples, Mapping) else ():
        if not any(k.startswith(f"samples.{name}.") for k in merged):  # an empty table
            merged[f"samples.{name}.poisson"] = SAMPLE_DEFAULTS["poisson"]
    _fill_sample_defaults(merged)
    checked = {key: _checked(key, merged[key]) for key in SCHEMA}
    checked.update({key: _checked(key, value) for key, value in merged.items()
                    if key not in SCHEMA})
    _check_cross(checked)
    return Config(checked)


def load_config(path: str | Path | None = None) -> Config:
    """The default configuration, or the defaults overridden by the TOML file at `path`."""
    if path is None:
        return parse_config()
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise ConfigError(f"cannot read config file {path}: {exc.strerror}") from exc
    try:
        overrides = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {path} is not valid TOML: {exc}") from exc
    return parse_config(overrides)

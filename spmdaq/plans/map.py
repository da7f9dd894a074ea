"""A broadband viscoelastic map as a plan (no I/O: it yields `Msg`s).

A map is many single points, so this plan calls the steps of `spmdaq.plans.broadband`
(calibrate, approach, force_curve, learn, play, park) and adds only what a map needs:

setup (once): calibrate -> stage to the reference site (sapphire) -> approach, force curve
-> learn the drive with MIIC *on the reference* (the hardest site: on any softer pixel the
same drive deflects the cantilever less, so no pixel loses contact because of the drive)
-> play it on the reference -> lift, stage to the map site, coarse approach there, lift by
map.retract_distance -> allocate the pixel rows.

per pixel k (raster order): lateral move to the pixel centre -> approach to the normal load
-> short force curve (contact point, adhesion) -> play the drive (one period of
`map.period` s, `excitation.copies` copies) -> park -> retract -> commit the pixel. A pixel
that lost contact (steady deflection <= 0) or whose approach failed is committed with that
status, not as a good pixel. Experiment time per pixel is read from the target's sample
counter (moves and approaches included).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from spmdaq import calibration as cal
from spmdaq.maps.force_curve import pixel_force_curve_waveform
from spmdaq.maps.grid import Grid
from spmdaq.maps.store import ST_APPROACH_FAILED, ST_CONTACT_LOST, ST_OK
from spmdaq.plans import broadband as bb
from spmdaq.plans.msg import Plan, msg

PIXEL_SITE = "pixel"  # the label the single-point steps see for a pixel (record groups)


@dataclass
class MapSetup:
    """What the setup phase produced (or what a resumed map reads back)."""

    calibration: bb.Calibration
    drive: np.ndarray  # V, one copy
    layout: dict[str, int]
    reference: dict[str, np.ndarray] = field(default_factory=dict)  # ao, deflection, zsensor


def map_measurement_config(cfg: dict) -> dict:
    """The measurement configuration the single-point steps see inside a map: one copy is
    `map.period` s; the map's preroll, force curve and per-pixel model; band from
    1/period (unless the config's analysis band starts higher)."""
    c = copy.deepcopy(cfg)
    m = c["map"]
    c["excitation"]["duration"] = m["period"]
    c["excitation"]["preroll"] = m["preroll"]
    c["calibration"]["force_curve_duration"] = m["force_curve_duration"]
    c["calibration"]["force_curve_retract_volts"] = m["force_curve_retract_volts"]
    c["calibration"]["force_curve_overshoot_volts"] = m["force_curve_overshoot_volts"]
    # no retracted dwell before a pixel's extension (the single point's 0.2 s surface
    # recovery): it would put a pixel over its 1 s of experiment time
    c["calibration"]["force_curve_dwell"] = 0.0
    c["analysis"]["model"] = m["model"]
    c["analysis"]["prony_terms"] = m["prony_terms"]
    lo, hi = c["analysis"]["band_hz"]
    c["analysis"]["band_hz"] = [max(lo, 1.0 / m["period"]), hi]
    return c


def pixel_waveform(cfg: dict) -> np.ndarray | None:
    """AO volts (V) of a pixel's force curve: fast retract (`map.force_curve_retract_time`
    s), `map.force_curve_dwell` s retracted for the surface to recover from its indent, then
    the extension at the speed of the symmetric `map.force_curve_duration` curve
    (`spmdaq.maps.force_curve`). None for a record taken before these keys existed (its
    pixels used the symmetric curve of the calibration table)."""
    m = cfg["map"]
    if "force_curve_dwell" not in m:
        return None
    return pixel_force_curve_waveform(
        cfg["measure"]["sample_rate"], retract_volts=m["force_curve_retract_volts"],
        duration=m["force_curve_duration"], overshoot_volts=m["force_curve_overshoot_volts"],
        retract_time=m["force_curve_retract_time"], dwell=m["force_curve_dwell"])


def pixel_curve_layout(cfg: dict, latency: int) -> tuple[int, int, int] | None:
    """(samples, extension start, extension stop) of a pixel's force curve capture, or None
    when the pixels use the reference's symmetric curve (`pixel_waveform` None)."""
    ao = pixel_waveform(cfg)
    if ao is None:
        return None
    return len(ao), cal.extension_start(ao, latency_samples=latency), int(np.argmax(ao)) + latency


def pixel_force_curve(cfg: dict, latency: int) -> Plan:
    """A pixel's force curve (`pixel_waveform`; the symmetric one for an older record)."""
    ao = pixel_waveform(cfg)
    if ao is None:
        return (yield from bb.force_curve(PIXEL_SITE, cfg, latency))
    capture = yield msg("run", ao, bb.BOTH)
    z = capture.volts["zsensor"] * cfg["calibration"]["z_sensor_nm_per_volt"] * 1e-9
    return bb.ForceCurve(PIXEL_SITE, ao, z, capture.volts["deflection"],
                         cal.extension_start(ao, latency_samples=latency),
                         int(np.argmax(ao)) + latency)


def site_swap_lift(cfg: dict) -> float:
    """Coarse lift (m) before a site swap: half the approach travel, so a site whose surface
    stands higher than the last one is not hit on arrival."""
    return cfg["approach"]["max_travel"] / 2


def arrive(cfg: dict, site: str) -> Plan:
    """Stage to the map site and a coarse approach there, then lift by map.retract_distance:
    the long coarse travel to a new site is setup, so every pixel starts from the lift."""
    yield msg("move_to", site)
    reached = yield msg("approach", cfg["measure"]["normal_load"], cfg["approach"]["max_travel"])
    if not reached:
        raise bb.MeasurementError(f"approach on {site} did not reach the setpoint within "
                                  f"{cfg['approach']['max_travel'] * 1e6:g} um of travel")
    yield msg("retract", cfg["map"]["retract_distance"])


def setup(cfg: dict, site: str, latency: int) -> Plan:
    """Calibrate, learn the drive on the reference, play it there; ends retracted on `site`."""
    ref = cfg["map"]["reference"]
    calib = yield from bb.calibrate(cfg, latency)
    result = bb.MeasurementResult(calib, None)
    yield msg("progress", "step", f"map setup: approach on the reference ({ref})")
    yield msg("move_to", ref)
    result.force_curves[ref] = yield from bb.approach(ref, cfg, latency,
                                                      group="reference/approach")
    yield msg("progress", "step", f"map setup: MIIC on the reference ({ref})")
    hold = yield from bb.learn(cfg, calib, result, latency)
    yield from bb.park(hold, cfg)
    yield msg("progress", "step", "map setup: the drive on the reference")
    yield from bb.play(ref, cfg, result)
    yield msg("retract", site_swap_lift(cfg))
    yield from arrive(cfg, site)
    return MapSetup(calib, result.drive, result.layout, result.captures[ref])


def pixel(k: int, grid: Grid, cfg: dict, setup_: MapSetup, latency: int) -> Plan:
    """One pixel: move, approach, force curve, play, park, retract; commits it."""
    x, y = grid.centre(k)
    start = yield msg("status")
    yield msg("move_xy", x, y)
    reached = yield msg("approach", cfg["measure"]["normal_load"], cfg["approach"]["max_travel"])
    info: dict[str, Any] = {"x": x, "y": y, "approach_reached": float(bool(reached))}
    arrays: dict[str, np.ndarray] = {}
    if not reached:
        info["status"] = ST_APPROACH_FAILED
    else:
        curve = yield from pixel_force_curve(cfg, latency)
        result = bb.MeasurementResult(setup_.calibration, None, drive=setup_.drive,
                                      layout=setup_.layout)
        yield from bb.play(PIXEL_SITE, cfg, result)
        cap = result.captures[PIXEL_SITE]
        lay = setup_.layout
        steady = bb.copies_of(cap["deflection"], preroll=lay["preroll"],
                              copy_length=lay["copy_length"], copies=lay["copies"],
                              latency=lay["latency"])[lay["copy_length"]:]
        d_min = float(steady.min()) * setup_.calibration.invols
        info["min_deflection"] = d_min
        info["status"] = ST_CONTACT_LOST if d_min <= 0 else ST_OK
        arrays = {"deflection": cap["deflection"], "zsensor": cap["zsensor"],
                  "fc_z": curve.z, "fc_deflection": curve.deflection_volts}
    yield msg("retract", cfg["map"]["retract_distance"])
    end = yield msg("status")
    info["first_counter"] = float(start.sample_counter)
    info["experiment_s"] = (end.sample_counter - start.sample_counter) / cfg["measure"][
        "sample_rate"]
    yield msg("commit_pixel", k, arrays, info)
    yield msg("progress", "pixel", {"k": k, **info})
    return info


def broadband_map(cfg: dict, site: str, grid: Grid, *, setup_: MapSetup | None = None,
                  done: np.ndarray | None = None) -> Plan:
    """The whole map. `cfg` is the map's measurement configuration
    (`map_measurement_config`). With `setup_` and `done` (a resumed map) the setup is not
    repeated and only the pixels not yet done are taken. Returns per-pixel infos."""
    if setup_ is None:
        yield msg("reset", cfg["measure"]["seed"])
    info = yield msg("identify")
    latency = info.latency_samples
    if setup_ is None:
        setup_ = yield from setup(cfg, site, latency)
        yield msg("begin_pixels", setup_)
    else:
        yield msg("progress", "step", "map: resumed; setup taken from the record")
        yield msg("sensitivity", setup_.calibration.invols_nm_per_volt)
        st = yield msg("stage_status")
        if st.in_contact:
            yield msg("retract", site_swap_lift(cfg))
        yield from arrive(cfg, site)
    done = np.zeros(grid.n, dtype=bool) if done is None else done
    infos = []
    for k in range(grid.n):
        if done[k]:
            continue
        infos.append((yield from pixel(k, grid, cfg, setup_, latency)))
    return infos

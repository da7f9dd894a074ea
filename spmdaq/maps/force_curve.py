"""The per-pixel force curve of a map (pure numpy: AO volts, no I/O).

A pixel's force curve starts at the normal load, pulls the tip off the surface and extends
back through the contact to the setpoint. On an adhesive viscoelastic phase the tip sticks
while the surface follows it up, and the pull-off comes late in a slow retract; the
surface then recovers from its indent with its retardation times. An extension that meets
it before it has recovered reads the contact point on a surface still depressed, and the
static indentation (and with it J(t) ~ f'(h)) short: on the realistic bench's PDMS
(slowest retardation time 25 ms, DMT 0.2 nN) the single point's symmetric 0.19 s curve
re-touched 42 ms after the pull-off with the surface 2.8 nm low, i.e. -5 % in the static
indentation and -2.6 % in J(t) (emulator truth, docs/maps.md).

So the map's curve retracts fast (`retract_time`), dwells retracted (`dwell`) and then
extends at the speed of the symmetric curve of `duration` (the contact-point fits are
tuned to that speed); the curve is no longer than that symmetric one when
retract_time + dwell equals the retract time it replaces.
"""

from __future__ import annotations

import numpy as np

from spmdaq import calibration as cal


def pixel_force_curve_waveform(sample_rate: float, *, retract_volts: float, duration: float,
                               overshoot_volts: float, retract_time: float,
                               dwell: float) -> np.ndarray:
    """AO volts of a pixel's force curve: 0 V -> -retract_volts in `retract_time` s (a
    smooth ramp), held `dwell` s, then the extension to +overshoot_volts and the return to
    0 V of `spmdaq.calibration.force_curve_waveform(duration=duration)` (same speed, same
    samples). sample_rate in S/s; times in s (retract_time > 0, dwell >= 0); volts in V.
    Total length: retract_time + dwell + the extension and return of the symmetric curve.
    """
    fs = float(sample_rate)
    if not np.isfinite(retract_time) or retract_time <= 0:
        raise ValueError(f"retract_time must be > 0 s, got {retract_time!r}")
    if not np.isfinite(dwell) or dwell < 0:
        raise ValueError(f"dwell must be >= 0 s, got {dwell!r}")
    sym = cal.force_curve_waveform(fs, retract_volts=retract_volts, duration=duration,
                                   overshoot_volts=overshoot_volts)
    turn = int(np.flatnonzero(sym == sym.min())[-1])
    fast = cal.force_curve_waveform(fs, retract_volts=retract_volts,
                                    duration=2.0 * retract_time)
    down = fast[:int(np.flatnonzero(fast == fast.min())[-1]) + 1]
    hold = np.full(int(round(float(dwell) * fs)), -float(retract_volts))
    return np.concatenate([down, hold, sym[turn + 1:]]) + 0.0


def saved_retract_time(sample_rate: float, *, retract_volts: float, duration: float,
                       overshoot_volts: float) -> float:
    """Retract time (s) of the symmetric curve of `duration`: what a fast retract plus a
    dwell may take without making the pixel's curve longer."""
    sym = cal.force_curve_waveform(float(sample_rate), retract_volts=retract_volts,
                                   duration=duration, overshoot_volts=overshoot_volts)
    return float(np.flatnonzero(sym == sym.min())[-1]) / float(sample_rate)


__all__ = ["pixel_force_curve_waveform", "saved_retract_time"]

"""DMT adhesion (Derjaguin-Muller-Toporov): a constant attraction F_ad while in contact.

The sample carries the applied load plus the adhesive pull, P_contact = P_applied + F_ad, and
the tip leaves the surface on retract when the applied load reaches -F_ad (the pull-off
force). Pure functions, SI units (N, m).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["contact_force", "pull_off_force"]

SMOOTH = 9  # samples of the moving average before the minimum is taken
NOISE_SIGMAS = 5.0  # the smoothed free noise is taken to reach this many sigmas ...
DIP_OVER_NOISE = 1.5  # ... and a pull-off dip must be this much deeper than that reach


def contact_force(applied_force: ArrayLike, adhesion_force: float) -> np.ndarray:
    """Force the sample carries (N): applied tip-sample force + the DMT adhesion (N, >= 0)."""
    return np.asarray(applied_force, dtype=float) + float(adhesion_force)


def pull_off_force(deflection_m: ArrayLike, spring_constant: float, *,
                   baseline_fraction: float = 0.25) -> float:
    """Pull-off force (N, >= 0) of a retract curve: k times the depth of the deflection minimum
    below the free baseline (the median of the last `baseline_fraction` of the retract, where
    the tip is free). deflection_m in m, in time order from contact to free."""
    d = np.asarray(deflection_m, dtype=float)
    if d.ndim != 1 or d.size < 20:
        raise ValueError("a retract curve needs at least 20 points")
    n = max(int(baseline_fraction * d.size), 5)
    base = float(np.median(d[-n:]))
    # a light moving average keeps the minimum of the noise from deepening the dip
    smooth = np.convolve(d, np.ones(SMOOTH) / SMOOTH, mode="valid")
    depth = base - float(np.min(smooth))
    # a dip no deeper than the smoothed free noise reaches is no adhesion: the threshold is
    # taken on the smoothed free part itself (a resonant lever's thermal noise is narrow-band,
    # so the moving average suppresses it far more than white noise)
    free = smooth[-max(n - SMOOTH, 5):] - base
    noise = 1.4826 * float(np.median(np.abs(free - np.median(free))))
    reach = max(float(np.max(np.abs(free))), NOISE_SIGMAS * noise)
    return float(spring_constant * depth) if depth > DIP_OVER_NOISE * reach else 0.0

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
    noise = 1.4826 * float(np.median(np.abs(d[-n:] - base)))
    # a light moving average keeps the minimum of the noise from deepening the dip
    smooth = np.convolve(d, np.ones(SMOOTH) / SMOOTH, mode="valid")
    depth = base - float(np.min(smooth))
    # a dip no deeper than the noise is no adhesion
    return float(spring_constant * depth) if depth > 4 * noise / np.sqrt(SMOOTH) + 2 * noise \
        else 0.0

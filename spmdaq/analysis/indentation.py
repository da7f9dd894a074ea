"""Indentation and force from the two captures of the seed's method (pure, SI units).

The same drive is played on PDMS and on sapphire. On sapphire the tip barely indents, so the
sapphire deflection is the surface motion; the difference of the two deflections is the
PDMS indentation up to a constant. That constant, the static indentation under the normal
load, comes from the two force curves: each gives the z-sensor position where the surface
meets the free tip (the contact point), so during a play the surface stands
mean(z) - z_contact above the free tip on each site, and

    h(t) = d_sapphire(t) - d_pdms(t) + [(z_pdms - zc_pdms) - (z_sapphire - zc_sapphire)]

Force = spring constant x PDMS deflection.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from spmdaq.signals import next_fast_len


class AlignmentError(ValueError):
    """The two captures are not the same drive on the same load, aligned sample for sample."""


@dataclass(frozen=True)
class Indentation:
    """Indentation (m) and force (N) over the analysed copies, plus how they were derived."""

    indentation: np.ndarray  # m
    force: np.ndarray  # N
    static_indentation: float  # m, at the mean normal load
    contact_pdms: float  # m, z-sensor contact point on PDMS
    contact_sapphire: float  # m
    lag_samples: int  # cross-correlation lag between the captures' dynamic parts (0 = aligned)
    normal_load: float  # N, mean force


def check_alignment(ao_pdms: np.ndarray, ao_sapphire: np.ndarray, z_pdms: np.ndarray,
                    z_sapphire: np.ndarray, d_pdms: np.ndarray, d_sapphire: np.ndarray, *,
                    max_z_offset: float = 2e-9) -> int:
    """Raise AlignmentError unless both captures played the same drive and the piezo moved
    the same way (z sensor, at zero lag); returns the lag (0)."""
    if ao_pdms.shape != ao_sapphire.shape or not np.array_equal(ao_pdms, ao_sapphire):
        raise AlignmentError("the PDMS and sapphire captures were not made with the same drive")
    if d_pdms.shape != d_sapphire.shape:
        raise AlignmentError(f"capture lengths differ: {d_pdms.shape} vs {d_sapphire.shape}")
    dz = float(np.mean(z_pdms) - np.mean(z_sapphire))
    if abs(dz) > max_z_offset:
        raise AlignmentError(f"the piezo stood {dz * 1e9:.2f} nm apart in the two captures "
                             "(not the same drive history / load)")
    # The piezo motion, not the deflections: PDMS shifts the deflection's phase by itself.
    a = z_pdms - z_pdms.mean()
    b = z_sapphire - z_sapphire.mean()
    n = len(a)
    # zero-padded to an FFT-friendly length >= 2 n (a circular correlation of that length
    # holds every linear lag |lag| < n once)
    m = next_fast_len(2 * n)
    ab = np.fft.rfft(np.stack([a, b]), m, axis=1)
    xc = np.fft.irfft(ab[0] * np.conj(ab[1]), m)
    lag = int(np.argmax(np.abs(xc)))
    lag = lag - m if lag > m // 2 else lag
    if lag != 0:
        raise AlignmentError(f"the two captures' piezo motions line up at a lag of {lag} "
                             "samples, not 0")
    return lag


def indentation_from_captures(*, d_pdms: np.ndarray, d_sapphire: np.ndarray,
                              z_pdms: np.ndarray, z_sapphire: np.ndarray,
                              contact_pdms: float, contact_sapphire: float,
                              spring_constant: float, ao_pdms: np.ndarray | None = None,
                              ao_sapphire: np.ndarray | None = None) -> Indentation:
    """Indentation and force from deflections d (m) and z-sensor positions z (m) of the two
    captures over the same samples, and the two force curves' contact points (m)."""
    lag = 0
    if ao_pdms is not None and ao_sapphire is not None:
        lag = check_alignment(ao_pdms, ao_sapphire, z_pdms, z_sapphire, d_pdms, d_sapphire)
    static = (np.mean(z_pdms) - contact_pdms) - (np.mean(z_sapphire) - contact_sapphire)
    h = d_sapphire - d_pdms + static
    force = spring_constant * d_pdms
    if np.mean(h) <= 0:
        raise AlignmentError(f"the mean indentation is {np.mean(h) * 1e9:.2f} nm: the PDMS "
                             "capture is not under load, or the captures were swapped")
    return Indentation(h, force, float(static + np.mean(d_sapphire - d_pdms)),
                       float(contact_pdms), float(contact_sapphire), lag,
                       float(np.mean(force)))

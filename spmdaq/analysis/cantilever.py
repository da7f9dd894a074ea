"""Tip-sample force from the measured deflection, with or without the cantilever's dynamics.

The tip is a damped oscillator (point mass m = k / w0^2 on a spring k, air damping
c = m w0 / Q on the tip's absolute velocity; w0 = 2 pi f0 and Q from the thermal
calibration of the free cantilever). With x(t) the tip's absolute position towards the
sample (m) and d(t) the deflection (m, positive when the sample pushes the tip back), the
tip's equation of motion m x'' = k d - c x' - P gives the tip-sample force

    P(t) = k d(t) - m x''(t) - c x'(t)          ("oscillator")
    P(t) = k d(t)                                ("quasi_static", the seed's assumption)

If the piezo moves the sample (base fixed) x = -d + const. If it moves the tip (the
cantilever base, a tip-scanning head) x = z_base - d, and the base motion comes from the
z sensor or, on the same drive, from the sapphire capture where the tip cannot move:
x = d_sapphire - d_sample + const, i.e. the indentation. Derivatives are spectral over a
whole number of periods of the steady periodic record (exact for a periodic steady state).
Pure functions, SI units (m, N, N/m, Hz, S/s).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["CANTILEVER_MODELS", "PIEZO_SIDES", "dynamic_stiffness", "tip_sample_force"]

CANTILEVER_MODELS = ("oscillator", "quasi_static")
PIEZO_SIDES = ("tip", "sample")


def dynamic_stiffness(freq_hz: ArrayLike, *, spring_constant: float, resonance_hz: float,
                      quality_factor: float) -> NDArray:
    """k (1 - (f/f0)^2 + j f / (f0 Q)) in N/m: the force per unit deflection of a
    sample-actuated cantilever at frequency f (numpy's exp(-j w t) convention: x' -> j w X)."""
    u = np.asarray(freq_hz, dtype=float) / float(resonance_hz)
    return float(spring_constant) * (1.0 - u * u + 1j * u / float(quality_factor))


def tip_sample_force(deflection: ArrayLike, tip_position: ArrayLike | None, *,
                     spring_constant: float, sample_rate: float,
                     resonance_hz: float = np.inf, quality_factor: float = np.inf,
                     model: str = "oscillator") -> NDArray:
    """P(t) in N from deflection d (m) and the tip's absolute position x (m, towards the
    sample; None for quasi_static), both over a whole number of periods of a periodic
    steady state sampled at sample_rate (S/s). See the module docstring."""
    d = np.asarray(deflection, dtype=float)
    k = float(spring_constant)
    if model not in CANTILEVER_MODELS:
        raise ValueError(f"cantilever model must be one of {CANTILEVER_MODELS}, got {model!r}")
    if model == "quasi_static":
        return k * d
    f0, q = float(resonance_hz), float(quality_factor)
    if not (np.isfinite(f0) and f0 > 0 and np.isfinite(q) and q > 0):
        raise ValueError(f"the oscillator model needs the resonance (> 0 Hz) and Q (> 0), "
                         f"got {resonance_hz!r} Hz and {quality_factor!r}")
    x = np.asarray(tip_position, dtype=float)
    if x.shape != d.shape:
        raise ValueError("deflection and tip position differ in length")
    w0 = 2 * np.pi * f0
    m = k / w0**2
    c = m * w0 / q
    omega = 2 * np.pi * np.fft.rfftfreq(x.size, 1.0 / float(sample_rate))
    xs = np.fft.rfft(x - x.mean())
    if x.size % 2 == 0:
        xs[-1] = 0.0  # the Nyquist bin has no well-defined derivative
    inertial = np.fft.irfft((-m * omega**2 + 1j * c * omega) * xs, x.size)
    return k * d - inertial

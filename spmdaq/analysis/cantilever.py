"""Tip-sample force from the measured deflection, with or without the cantilever's dynamics.

The tip is a damped oscillator (point mass m = k / w0^2 on a spring k, air damping
c = m w0 / Q on the tip's absolute velocity; w0 = 2 pi f0 and Q from the thermal
calibration of the free cantilever). With x(t) the tip's absolute position towards the
sample (m) and d(t) the deflection (m, positive when the sample pushes the tip back), the
tip's equation of motion m x'' = k d - c x' - P gives the tip-sample force

    P(t) = k d(t) - m x''(t) - c x'(t)          ("oscillator")
    P(t) = k d(t)                                ("quasi_static", the seed's assumption)

"beam": the lever is a uniform Euler-Bernoulli beam (clamped at the base, the tip force at
the free end) read by an optical lever, i.e. d is the end slope scaled to the static
end-load sensitivity (d = (2/3) L du/dx(L) for the deflection u; statically d = u(L) = P / k,
what invols from a hard-surface force curve calibrates). Per frequency the beam equation
EI u'''' = (w^2 - j w w1 / Q) rho A (u - z_b), with mass-proportional air damping on the
absolute velocity (every mode's damping coefficient alike; mode 1's Q from the thermal fit)
and the base at z_b, is solved exactly: u = z_b + C1 cosh(beta xi) + C2 sinh(beta xi) +
C3 cos(beta xi) + C4 sin(beta xi), beta^4 = lambda1^4 (w^2 - j w w1 / Q) / w1^2
(lambda1 = 1.8751, f1 the free resonance), with u(0) = u'(0) = 0, u''(1) = 0 and the end
shear EI u'''(1) / L^3 = -P. The detected signal is then linear, D = A(w) P + B(w) Z_b, and
P = (D - B Z_b) / A. The base: z_b = x + d (tip scanner), 0 (sample scanner).

If the piezo moves the sample (base fixed) x = -d + const. If it moves the tip (the
cantilever base, a tip-scanning head) x = z_base - d, and the base motion comes from the
z sensor or, on the same drive, from the sapphire capture where the tip cannot move:
x = d_sapphire - d_sample + const, i.e. the indentation. Derivatives are spectral over a
whole number of periods of the steady periodic record (exact for a periodic steady state).
Pure functions, SI units (m, N, N/m, Hz, S/s).
"""

from __future__ import annotations

import functools

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["BEAM_LAMBDA1", "CANTILEVER_MODELS", "PIEZO_SIDES", "ForceModel", "beam_transfer",
           "beam_transfer_on_rfft_grid", "dynamic_stiffness", "tip_sample_force"]

CANTILEVER_MODELS = ("beam", "oscillator", "quasi_static")
#: First root of cos(x) cosh(x) = -1 (clamped-free Euler-Bernoulli beam).
BEAM_LAMBDA1 = 1.8751040687119611
PIEZO_SIDES = ("tip", "sample")


def dynamic_stiffness(freq_hz: ArrayLike, *, spring_constant: float, resonance_hz: float,
                      quality_factor: float) -> NDArray:
    """k (1 - (f/f0)^2 + j f / (f0 Q)) in N/m: the force per unit deflection of a
    sample-actuated cantilever at frequency f (numpy's exp(-j w t) convention: x' -> j w X)."""
    u = np.asarray(freq_hz, dtype=float) / float(resonance_hz)
    return float(spring_constant) * (1.0 - u * u + 1j * u / float(quality_factor))


def beam_transfer(freq_hz: ArrayLike, *, spring_constant: float, resonance_hz: float,
                  quality_factor: float) -> tuple[NDArray, NDArray]:
    """(A, B) of the optically read beam lever (module docstring) at the frequencies f (Hz,
    numpy's exp(-j w t) convention): detected deflection D = A P + B Z_b, A in m/N and B
    dimensionless, for the end force P (N) and the base position Z_b (m, towards the
    sample). A(0) = 1/k, B(0) = 0; the detected signal is the static-sensitivity-scaled end
    slope. The 4 x 4 boundary-value system per frequency, solved in closed form."""
    f = np.atleast_1d(np.asarray(freq_hz, dtype=float))
    k, f1, q = float(spring_constant), float(resonance_hz), float(quality_factor)
    w, w1 = 2 * np.pi * f, 2 * np.pi * f1
    # the principal fourth root (the argument lies in (-pi, 0]): two square roots
    beta = np.sqrt(np.sqrt(BEAM_LAMBDA1**4 * (w * w - 1j * w * w1 / q) / w1**2 + 0j))
    beta = np.where(np.abs(beta) < 1e-3, 1e-3, beta)  # the static limit, regularised
    # the 4 x 4 system (u = z_b + C1 ch + C2 sh + C3 c + C4 s, xi = x / L; u(0) = u'(0) = 0,
    # no end moment, end shear -3 P / k) eliminated by hand: its determinant is
    # 2 b^5 (1 + cosh b cos b) (the clamped-free characteristic equation), and the detected
    # (2/3) du/dxi(1) of a unit end force and of a unit base motion are
    #   A = 2 sinh(b) sin(b) / (k b^2 (1 + cosh b cos b)),
    #   B = (2/3) b (sin b - sinh b) / (1 + cosh b cos b)
    # (the optical lever rides on the base: it sees u, not z_b)
    # sinh, cosh, sin, cos from two complex exponentials (|beta| <~ 3 in any band the
    # record resolves: no overflow, and ~1e-16 / |beta| rounding on sinh and sin)
    e, ei = np.exp(beta), np.exp(1j * beta)
    re, rei = 1.0 / e, 1.0 / ei
    sh, s = 0.5 * (e - re), -0.5j * (ei - rei)
    den = 1.0 + 0.25 * (e + re) * (ei + rei)
    a = 2.0 * sh * s / (k * beta**2 * den)
    b = 2.0 / 3.0 * beta * (s - sh) / den
    return a, b


#: Bins per resonance half-width f0 / (2 Q) per node of `beam_transfer_on_rfft_grid`'s
#: interpolation: cubic (4-point Lagrange) error ~0.6 (1/100)^4 ~ 6e-9 of |A|, |B|.
INTERPOLATION_NODES_PER_HALF_WIDTH = 100


def beam_transfer_on_rfft_grid(n: int, sample_rate: float, *, spring_constant: float,
                               resonance_hz: float,
                               quality_factor: float) -> tuple[NDArray, NDArray]:
    """`beam_transfer` on the rfft bins of n samples at sample_rate (S/s), within 1e-8 of it
    relative to |A| and |B| (tested): exact on every s-th bin, cubic (4-point Lagrange)
    interpolation between them, s the bins per 1/100 of the narrowest feature, the
    resonances' half-width f0 / (2 Q) (the beam's air damping is mass-proportional: every
    mode has that width in Hz), so s ~ 18 on a default record (450k bins: ~4x less work).
    Exact everywhere when s < 4; the first and last two intervals are exact."""
    freq = np.fft.rfftfreq(int(n), 1.0 / float(sample_rate))
    kw = dict(spring_constant=spring_constant, resonance_hz=resonance_hz,
              quality_factor=quality_factor)
    nb = freq.size
    df = freq[1] - freq[0] if nb > 1 else 1.0
    half_width_bins = float(resonance_hz) / (2.0 * float(quality_factor)) / df
    step = int(half_width_bins / INTERPOLATION_NODES_PER_HALF_WIDTH)
    intervals = (nb - 1) // step if step >= 4 else 0
    if intervals < 5:
        return beam_transfer(freq, **kw)
    nodes_a, nodes_b = beam_transfer(freq[: (intervals + 1) * step: step], **kw)
    a = np.empty(nb, dtype=complex)
    b = np.empty(nb, dtype=complex)
    t = np.arange(step) / step
    w = (-t * (t - 1) * (t - 2) / 6, (t + 1) * (t - 1) * (t - 2) / 2,
         -(t + 1) * t * (t - 2) / 2, (t + 1) * t * (t - 1) / 6)
    mid = slice(step, (intervals - 1) * step)  # intervals 1 .. intervals - 2
    for nodes, out in ((nodes_a, a), (nodes_b, b)):
        block = out[mid].reshape(intervals - 2, step)
        np.multiply(nodes[0:intervals - 2, None], w[0], out=block)
        for k in (1, 2, 3):
            block += nodes[k:intervals - 2 + k, None] * w[k]
    ends = np.r_[0:step, (intervals - 1) * step:nb]
    a[ends], b[ends] = beam_transfer(freq[ends], **kw)
    return a, b


@functools.lru_cache(maxsize=3)
def _beam_transfer_on_grid(n: int, sample_rate: float, k: float, f0: float,
                           q: float) -> tuple[NDArray, NDArray]:
    """`beam_transfer_on_rfft_grid`, read-only: a map's pixels share their record length
    and calibration, and the uncertainty budget's resonance and Q moves come back for every
    pixel (three entries: ~10 MB each on a default record)."""
    a, b = beam_transfer_on_rfft_grid(n, sample_rate, spring_constant=k, resonance_hz=f0,
                                      quality_factor=q)
    a.setflags(write=False)
    b.setflags(write=False)
    return a, b


def tip_sample_force(deflection: ArrayLike, tip_position: ArrayLike | None, *,
                     spring_constant: float, sample_rate: float,
                     resonance_hz: float = np.inf, quality_factor: float = np.inf,
                     model: str = "oscillator") -> NDArray:
    """P(t) in N from deflection d (m) and the tip's absolute position x (m, towards the
    sample; None for quasi_static), both over a whole number of periods of a periodic
    steady state sampled at sample_rate (S/s); model "quasi_static", "oscillator" or "beam".
    See the module docstring."""
    return ForceModel(deflection, tip_position, sample_rate=sample_rate, model=model)(
        spring_constant=spring_constant, resonance_hz=resonance_hz,
        quality_factor=quality_factor)


class ForceModel:
    """`tip_sample_force` of one record (deflection d in m, tip position x in m, sample_rate
    in S/s, the cantilever model) for any spring constant, resonance and Q: the records'
    spectra are taken once, so each further (k, f0, Q) costs one inverse FFT (the
    uncertainty budget moves the resonance and Q)."""

    def __init__(self, deflection: ArrayLike, tip_position: ArrayLike | None, *,
                 sample_rate: float, model: str = "oscillator") -> None:
        if model not in CANTILEVER_MODELS:
            raise ValueError(f"cantilever model must be one of {CANTILEVER_MODELS}, "
                             f"got {model!r}")
        self.d = np.asarray(deflection, dtype=float)
        self.model, self.fs = model, float(sample_rate)
        self._x = tip_position
        self._spectra: tuple | None = None

    def _spectrum(self) -> tuple:
        if self._spectra is None:
            d, n = self.d, self.d.size
            if self.model == "beam":
                x = -d if self._x is None else np.asarray(self._x, dtype=float)
                if x.shape != d.shape:
                    raise ValueError("deflection and tip position differ in length")
                zb = x + d  # x = z_b - d
                pair = np.fft.rfft(np.stack([d - d.mean(), zb - zb.mean()]), axis=1)
                self._spectra = (np.fft.rfftfreq(n, 1.0 / self.fs), pair[0], pair[1])
            else:
                x = np.asarray(self._x, dtype=float)
                if x.shape != d.shape:
                    raise ValueError("deflection and tip position differ in length")
                xs = np.fft.rfft(x - x.mean())
                if n % 2 == 0:
                    xs[-1] = 0.0  # the Nyquist bin has no well-defined derivative
                self._spectra = (np.fft.rfftfreq(n, 1.0 / self.fs), xs)
        return self._spectra

    def __call__(self, *, spring_constant: float, resonance_hz: float = np.inf,
                 quality_factor: float = np.inf) -> NDArray:
        """P(t) (N) for k (N/m), f0 (Hz) and Q."""
        d, k = self.d, float(spring_constant)
        if self.model == "quasi_static":
            return k * d
        f0, q = float(resonance_hz), float(quality_factor)
        if not (np.isfinite(f0) and f0 > 0 and np.isfinite(q) and q > 0):
            name = "beam" if self.model == "beam" else "oscillator"
            raise ValueError(f"the {name} model needs the resonance (> 0 Hz) and Q (> 0), "
                             f"got {resonance_hz!r} Hz and {quality_factor!r}")
        if self.model == "beam":
            _, ds, zs = self._spectrum()
            a, b = _beam_transfer_on_grid(d.size, self.fs, k, f0, q)
            ps = (ds - b * zs) / a
            ps[0] = 0.0
            if d.size % 2 == 0:
                ps[-1] = k * ds[-1]  # the Nyquist bin: no well-defined phase
            return k * d.mean() + np.fft.irfft(ps, d.size)
        freq, xs = self._spectrum()
        w0 = 2 * np.pi * f0
        m = k / w0**2
        c = m * w0 / q
        omega = 2 * np.pi * freq
        inertial = np.fft.irfft((-m * omega**2 + 1j * c * omega) * xs, d.size)
        return k * d - inertial

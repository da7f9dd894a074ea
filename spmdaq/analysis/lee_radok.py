"""Complex compliance from force and indentation records via Lee-Radok / Hertz contact.

For a spherical tip of radius R on a linear viscoelastic half-space (Poisson ratio nu)::

    h(t)^(3/2) = C1 * integral_0^t J(t - s) dP(s)/ds ds,   C1 = 3 (1 - nu^2) / (4 sqrt(R))

so with ``q = h^(3/2)`` and the numpy Fourier convention ``exp(-j w t)``, for ``w > 0``::

    Q(w) = C1 * J*(w) * P(w).

The static normal load (and the static indentation it causes) only affects ``w = 0`` and is
removed by subtracting the mean of every analysed segment. Units: force in N, indentation in m,
sample rate in Hz, tip radius in m, compliance in 1/Pa.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from spmdaq.signals import welch_spectra

__all__ = [
    "ComplianceSpectrum",
    "contact_constant",
    "default_segment_length",
    "estimate_complex_compliance",
    "estimate_complex_compliance_periodic",
    "PeriodicCompliance",
]

#: Default Welch segments put the lowest band frequency at this many frequency bins, well clear
#: of the Hann main lobe (+/- 2 bins) around DC. For band[0] = 1 Hz that is a 6 s segment, i.e.
#: the seed's 6 s copy length, giving 5 half-overlapping averages on its 18 s record.
LOW_EDGE_BINS = 6

#: Refuse to analyse records in which more than this fraction of indentation samples is < 0.
MAX_NEGATIVE_FRACTION = 0.5


@dataclass(frozen=True, eq=False)
class ComplianceSpectrum:
    """Estimated complex compliance.

    freq_hz: bin frequencies in Hz (all inside ``band`` and > 0);
    J: complex compliance in 1/Pa (spmdaq convention, ``Im J < 0`` for a lagging indentation);
    coherence: magnitude-squared coherence between force and ``h^(3/2)`` per bin, in [0, 1];
    n_averages: number of segments (Welch) or periods (periodic estimator) averaged;
    band: the requested ``(f_lo, f_hi)`` in Hz.
    """

    freq_hz: np.ndarray
    J: np.ndarray
    coherence: np.ndarray
    n_averages: int
    band: tuple[float, float]


def contact_constant(tip_radius: float, poisson: float) -> float:
    """Hertz/Lee-Radok constant ``C1 = 3 (1 - nu^2) / (4 sqrt(R))`` in m^(-1/2).

    tip_radius: R in m (> 0); poisson: nu in (-1, 0.5].
    """
    radius = float(tip_radius)
    nu = float(poisson)
    if not np.isfinite(radius) or radius <= 0:
        raise ValueError(f"tip_radius must be finite and > 0 m, got {tip_radius!r}")
    if not np.isfinite(nu) or not -1.0 < nu <= 0.5:
        raise ValueError(f"poisson must be in (-1, 0.5], got {poisson!r}")
    return 3.0 * (1.0 - nu * nu) / (4.0 * np.sqrt(radius))


def default_segment_length(n_samples: int, sample_rate: float, f_lo: float) -> int:
    """Default Welch segment length in samples: ``LOW_EDGE_BINS / f_lo`` seconds, capped at the
    record length (e.g. 300 000 samples = 6 s at 50 kS/s for f_lo = 1 Hz)."""
    if f_lo <= 0:
        return int(n_samples)
    return int(min(n_samples, round(LOW_EDGE_BINS * sample_rate / f_lo)))


def _validated_records(
    force: ArrayLike, indentation: ArrayLike, sample_rate: float, geometry=None
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Return (force, q) after checking shapes and values: q = clip(h, 0)^(3/2), or
    geometry(h) (the tip's f(h) in m^2) when given."""
    p = np.asarray(force, dtype=float)
    h = np.asarray(indentation, dtype=float)
    if p.ndim != 1 or h.ndim != 1:
        raise ValueError("force and indentation must be one-dimensional")
    if p.size != h.size:
        raise ValueError(f"force and indentation lengths differ ({p.size} vs {h.size} samples)")
    if p.size < 4:
        raise ValueError("records are too short")
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(h))):
        raise ValueError("force and indentation must be finite")
    if not np.isfinite(sample_rate) or sample_rate <= 0:
        raise ValueError(f"sample_rate must be > 0 Hz, got {sample_rate!r}")
    negative_fraction = float(np.mean(h < 0))
    if negative_fraction > MAX_NEGATIVE_FRACTION:
        raise ValueError(
            f"{100 * negative_fraction:.0f} % of indentation samples are negative: the tip is "
            "mostly out of contact or the sign/reference of the indentation is wrong "
            "(indentation = deflection on reference - deflection on sample, positive into it)"
        )
    q = np.clip(h, 0.0, None) ** 1.5 if geometry is None else np.asarray(geometry(h), float)
    return p, q


def _band_mask(freq: NDArray, band: tuple[float, float]) -> NDArray[np.bool_]:
    f_lo, f_hi = (float(band[0]), float(band[1]))
    if not (np.isfinite(f_lo) and np.isfinite(f_hi)) or f_lo < 0 or f_hi <= f_lo:
        raise ValueError(f"band must satisfy 0 <= f_lo < f_hi, got {band!r}")
    tolerance = 1e-9 * f_hi  # bin frequencies like k * fs / n carry rounding error
    mask = (freq > 0) & (freq >= f_lo - tolerance) & (freq <= f_hi + tolerance)
    if not np.any(mask):
        raise ValueError(f"no frequency bins inside band {band!r}; use longer segments")
    return mask


def _coherence(s_pp: NDArray, s_qq: NDArray, s_pq: NDArray) -> NDArray:
    denominator = s_pp * s_qq
    with np.errstate(divide="ignore", invalid="ignore"):
        gamma2 = np.where(denominator > 0, np.abs(s_pq) ** 2 / denominator, 0.0)
    return np.clip(gamma2, 0.0, 1.0)


def estimate_complex_compliance(
    force: ArrayLike,
    indentation: ArrayLike,
    sample_rate: float,
    tip_radius: float,
    poisson: float,
    *,
    segment_length: int | None = None,
    band: tuple[float, float] = (1.0, 4500.0),
) -> ComplianceSpectrum:
    """Averaged H1 estimate of ``J*(w)`` from broadband force / indentation records.

    force: P(t) in N; indentation: h(t) in m (positive into the sample; negative samples are
    clipped to 0, more than half negative is a ValueError); sample_rate in Hz; tip_radius in m.
    ``J* = S_Pq / (S_PP * C1)`` with ``q = h^(3/2)``, cross/auto spectra from Hann-windowed,
    half-overlapping, mean-removed segments of ``segment_length`` samples (default
    :func:`default_segment_length`). Only bins with ``f > 0`` inside ``band`` (Hz) are returned.
    """
    p, q = _validated_records(force, indentation, sample_rate)
    c1 = contact_constant(tip_radius, poisson)
    if segment_length is None:
        nperseg = default_segment_length(p.size, sample_rate, float(band[0]))
    else:
        nperseg = int(segment_length)
        if not 4 <= nperseg <= p.size:
            raise ValueError(f"segment_length must be in [4, {p.size}], got {segment_length!r}")
    noverlap = nperseg // 2
    common = dict(sample_rate=sample_rate, segment_length=nperseg, overlap=noverlap)
    freq, s_pp, s_qq, s_pq = welch_spectra(p, q, **common)  # s_pq: conj(P) * Q averaged
    mask = _band_mask(freq, band)
    with np.errstate(divide="ignore", invalid="ignore"):
        transfer = s_pq[mask] / s_pp[mask]
    n_averages = 1 + (p.size - nperseg) // (nperseg - noverlap)
    return ComplianceSpectrum(
        freq_hz=freq[mask],
        J=transfer / c1,
        coherence=_coherence(s_pp[mask], s_qq[mask], s_pq[mask]),
        n_averages=int(n_averages),
        band=(float(band[0]), float(band[1])),
    )


def estimate_complex_compliance_periodic(
    force: ArrayLike,
    indentation: ArrayLike,
    sample_rate: float,
    period_samples: int,
    tip_radius: float,
    poisson: float,
    *,
    band: tuple[float, float] = (1.0, 4500.0),
    skip_periods: int = 0,
    geometry=None,
) -> ComplianceSpectrum:
    """``J*(w)`` for a periodic excitation (e.g. the seed's 6 s noise cascaded three times).

    The record is cut into whole periods of ``period_samples`` samples (trailing samples are
    ignored; the first ``skip_periods`` periods are dropped to let start-up transients decay).
    Each period is mean-removed and transformed with a rectangular-window FFT, whose bins
    ``k * sample_rate / period_samples`` are exact for a periodic steady state (no leakage).
    ``J* = sum_k conj(P_k) Q_k / (C1 sum_k |P_k|^2)`` and the coherence is estimated across
    periods, so it is only informative for ``n_averages >= 2``. Units as in
    :func:`estimate_complex_compliance`.

    geometry: optional f(h) of the tip (m -> m^2, `spmdaq.contact.geometry_function`); then
    q = f(h) and ``J* = S_Pq / ((1 - nu^2) S_PP)`` (tip_radius is not used). The default is
    the paraboloid, i.e. q = h^(3/2) with C1.
    """
    return PeriodicCompliance(indentation, sample_rate, period_samples, tip_radius, poisson,
                              band=band, skip_periods=skip_periods, geometry=geometry)(force)


class PeriodicCompliance:
    """`estimate_complex_compliance_periodic` for one indentation record and any number of
    force records of the same length (the arguments as there): the indentation's periods
    are transformed once, each force costs its own periods' FFTs (the uncertainty budget and
    the receding-contact correction estimate several forces on one h(t))."""

    def __init__(self, indentation: ArrayLike, sample_rate: float, period_samples: int,
                 tip_radius: float, poisson: float, *,
                 band: tuple[float, float] = (1.0, 4500.0), skip_periods: int = 0,
                 geometry=None) -> None:
        h = np.asarray(indentation, dtype=float)
        _, q = _validated_records(h, h, sample_rate, geometry)
        if geometry is None:
            self.c1 = contact_constant(tip_radius, poisson)
        else:
            contact_constant(1.0, poisson)  # validates nu
            self.c1 = 1.0 - float(poisson) ** 2
        period = int(period_samples)
        skip = int(skip_periods)
        if period < 4:
            raise ValueError(f"period_samples must be >= 4, got {period_samples!r}")
        if skip < 0:
            raise ValueError("skip_periods must be >= 0")
        n_periods = q.size // period - skip
        if n_periods < 1:
            raise ValueError(
                f"record of {q.size} samples holds fewer than {skip + 1} periods of {period}"
            )
        self.n, self.rate, self.period, self.n_periods = h.size, float(sample_rate), period, \
            n_periods
        self.window = slice(skip * period, (skip + n_periods) * period)
        freq = np.fft.rfftfreq(period, d=1.0 / sample_rate)
        self.mask = _band_mask(freq, band)
        self.freq = freq[self.mask]
        self.band = (float(band[0]), float(band[1]))
        self.q_spec = self._periods(q)
        self.s_qq = np.sum(np.abs(self.q_spec) ** 2, axis=0)

    def _periods(self, x: NDArray) -> NDArray:
        """In-band FFTs (n_periods, bins) of the mean-removed periods of x."""
        xp = x[self.window].reshape(self.n_periods, self.period)
        # whole periods: the FFT length is the period itself (a padded length would leak)
        spec = np.fft.rfft(xp - xp.mean(axis=1, keepdims=True), axis=1)
        return spec[:, self.mask]

    def __call__(self, force: ArrayLike) -> ComplianceSpectrum:
        """J*(w) for the force record P(t) (N)."""
        p = np.asarray(force, dtype=float)
        if p.ndim != 1:
            raise ValueError("force and indentation must be one-dimensional")
        if p.size != self.n:
            raise ValueError(f"force and indentation lengths differ ({p.size} vs {self.n} "
                             "samples)")
        if not np.all(np.isfinite(p)):
            raise ValueError("force and indentation must be finite")
        p_spec = self._periods(p)
        s_pp = np.sum(p_spec.real**2 + p_spec.imag**2, axis=0)
        s_pq = np.sum(np.conj(p_spec) * self.q_spec, axis=0)
        with np.errstate(divide="ignore", invalid="ignore"):
            transfer = s_pq / s_pp
        return ComplianceSpectrum(
            freq_hz=self.freq,
            J=transfer / self.c1,
            coherence=_coherence(s_pp, self.s_qq, s_pq),
            n_averages=int(self.n_periods),
            band=self.band,
        )

"""Excitation design: periodic band-limited white noise and the desired deflection trajectory;
and Welch's averaged spectra (`welch_psd`, `welch_csd`, `welch_spectra`) of non-periodic
records.

Pure numerics, SI units (seconds, hertz, metres). The noise is built in the frequency domain
(flat magnitude, random phase on the rfft bins 0 < f <= cutoff), so one record is exactly
periodic over its length: every bin of an FFT over one copy holds exactly one line of the
excitation, which is what MIIC (spmdaq.miic) works on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "Excitation",
    "band_limited_white_noise",
    "design_excitation",
    "in_band_bins",
    "next_fast_len",
    "rfft_frequencies",
    "welch_csd",
    "welch_psd",
    "welch_spectra",
]

# Relative slack so that a cutoff landing exactly on a bin (4500 Hz with 0.5 s or 6 s records)
# is counted in band despite float rounding of k * fs / n.
_BAND_EDGE_RTOL = 1e-12
_CLIP_FRACTION = 0.9


def next_fast_len(n: int) -> int:
    """The smallest length >= n with no prime factor above 5 (a real FFT's fast lengths:
    what ``scipy.fft.next_fast_len(n, real=True)`` returns, without scipy.fft's import)."""
    n = int(n)
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    best = 1 << (n - 1).bit_length()  # the next power of 2
    p5 = 1
    while p5 < best:
        p35 = p5
        while p35 < best:
            # the smallest power of 2 taking p35 to >= n
            q = -(-n // p35)
            m = p35 << (q - 1).bit_length()
            best = min(best, m)
            p35 *= 3
        p5 *= 5
    return best


def rfft_frequencies(n_samples: int, sample_rate: float) -> np.ndarray:
    """Frequencies (Hz) of the rfft bins of an ``n_samples`` record sampled at ``sample_rate``."""
    return np.arange(n_samples // 2 + 1) * float(sample_rate) / int(n_samples)


def in_band_bins(n_samples: int, sample_rate: float, cutoff_hz: float) -> np.ndarray:
    """Boolean mask over the rfft bins with 0 < f <= cutoff_hz (the DC bin is excluded)."""
    f = rfft_frequencies(n_samples, sample_rate)
    return (f > 0.0) & (f <= cutoff_hz * (1.0 + _BAND_EDGE_RTOL))


def _flat_spectrum_signal(
    phases: np.ndarray, band: np.ndarray, n_samples: int, nyquist_in_band: bool
) -> np.ndarray:
    spectrum = np.zeros(band.size, dtype=complex)
    spectrum[band] = np.exp(1j * phases)
    if nyquist_in_band:
        # The Nyquist line of a real even-length record must be real: keep its sign only.
        spectrum[-1] = 1.0 if np.cos(phases[-1]) >= 0.0 else -1.0
    return np.fft.irfft(spectrum, n=n_samples)


def band_limited_white_noise(
    n_samples: int,
    sample_rate: float,
    cutoff_hz: float,
    rms: float,
    seed: int,
    *,
    crest_factor: float | None = None,
    crest_iterations: int = 100,
) -> np.ndarray:
    """Periodic band-limited white noise (a random-phase multisine).

    Parameters
    ----------
    n_samples : number of samples of one period.
    sample_rate : Hz.
    cutoff_hz : highest frequency (Hz) carried; every rfft bin with 0 < f <= cutoff_hz gets
        the same magnitude, all others (DC included) are exactly zero. Must not exceed the
        Nyquist frequency and must include at least one bin (cutoff_hz >= sample_rate/n).
    rms : root-mean-square value of the result (same unit as the result, e.g. metres); met
        exactly (to rounding).
    seed : seed of ``numpy.random.default_rng``; the result is a deterministic function of
        all arguments.
    crest_factor : optional target for max|x| / rms. ``None`` keeps the plain random phases
        (near-Gaussian amplitude distribution, peaks of ~4.5-5 rms for long records). A number
        runs the clip-and-restore-magnitude iteration (Van der Ouderaa et al., 1988): clip at
        ``0.9 * crest_factor * rms`` (clipping slightly below the target converges in a few
        passes instead of creeping towards it), keep the phases of the clipped record's
        spectrum and put back the flat magnitude. The spectrum stays exactly flat and
        band-limited; the target is approached, not guaranteed (the lowest-crest record found
        is returned).
    crest_iterations : maximum clip/restore passes when ``crest_factor`` is given.

    Returns
    -------
    np.ndarray of shape (n_samples,), zero mean, exactly periodic over n_samples.
    """
    n = int(n_samples)
    if n != n_samples or n < 2:
        raise ValueError(f"n_samples must be an integer >= 2, got {n_samples!r}")
    if not sample_rate > 0.0:
        raise ValueError(f"sample_rate must be positive, got {sample_rate!r} Hz")
    nyquist = sample_rate / 2.0
    if not 0.0 < cutoff_hz <= nyquist * (1.0 + _BAND_EDGE_RTOL):
        raise ValueError(
            f"cutoff_hz must be in (0, Nyquist = {nyquist:g} Hz], got {cutoff_hz!r} Hz"
        )
    if not rms > 0.0:
        raise ValueError(f"rms must be positive, got {rms!r}")
    if crest_factor is not None and not crest_factor > 1.0:
        raise ValueError(f"crest_factor must be > 1 (a sine has sqrt(2)), got {crest_factor!r}")

    band = in_band_bins(n, sample_rate, cutoff_hz)
    n_band = int(np.count_nonzero(band))
    if n_band == 0:
        raise ValueError(
            f"no frequency bin in (0, {cutoff_hz:g}] Hz: the bin spacing is "
            f"{sample_rate / n:g} Hz; use a longer record or a higher cutoff"
        )
    nyquist_in_band = n % 2 == 0 and bool(band[-1])

    rng = np.random.default_rng(seed)
    phases = rng.uniform(0.0, 2.0 * np.pi, size=n_band)
    x = _flat_spectrum_signal(phases, band, n, nyquist_in_band)

    if crest_factor is not None:
        best = x
        best_cf = np.max(np.abs(x)) / np.sqrt(np.mean(x**2))
        for _ in range(int(crest_iterations)):
            if best_cf <= crest_factor:
                break
            level = _CLIP_FRACTION * crest_factor * np.sqrt(np.mean(x**2))
            clipped_spectrum = np.fft.rfft(np.clip(x, -level, level))
            phases = np.angle(clipped_spectrum[band])
            x = _flat_spectrum_signal(phases, band, n, nyquist_in_band)
            cf = np.max(np.abs(x)) / np.sqrt(np.mean(x**2))
            if cf < best_cf:
                best, best_cf = x, cf
        x = best

    return x * (rms / np.sqrt(np.mean(x**2)))


@dataclass(frozen=True, eq=False)
class Excitation:
    """Desired cantilever-deflection trajectory for MIIC, ``copies`` identical periods.

    Attributes
    ----------
    z_d : desired deflection (m), shape (copies * copy_length,): normal_load + noise, the noise
        period tiled ``copies`` times. No ramp-in: the host adds its own pre-roll.
    sample_rate : Hz.
    copy_length : samples per period (copy).
    cutoff_hz : noise band edge (Hz).
    rms : noise rms (m), excluding the normal load.
    normal_load : static deflection (m) holding the tip on the surface; the normal force is
        spring_constant * normal_load.
    copies : number of tiled periods.
    seed : noise seed.
    """

    z_d: np.ndarray
    sample_rate: float
    copy_length: int
    cutoff_hz: float
    rms: float
    normal_load: float
    copies: int
    seed: int

    @property
    def copy(self) -> np.ndarray:
        """One period of z_d (m), shape (copy_length,)."""
        return self.z_d[: self.copy_length]

    @property
    def copy_duration(self) -> float:
        """Duration of one period (s)."""
        return self.copy_length / self.sample_rate

    @property
    def n_samples(self) -> int:
        """Total samples of z_d (all copies)."""
        return self.copies * self.copy_length


def design_excitation(
    *,
    sample_rate: float = 50e3,
    duration: float = 6.0,
    cutoff_hz: float = 4500.0,
    rms: float = 2e-9,
    normal_load: float = 10e-9,
    copies: int = 3,
    seed: int = 0,
    min_deflection: float = 0.5e-9,
    crest_factor: float | None = 3.0,
) -> Excitation:
    """Design the desired deflection z_d = normal_load + band-limited white noise, tiled.

    Parameters
    ----------
    sample_rate : Hz (seed: 50 kS/s).
    duration : length of ONE copy (s) (seed: 6 s, cascaded to three copies).
    cutoff_hz : white-noise band edge (Hz) (seed: 4.5 kHz).
    rms : noise rms deflection (m).
    normal_load : static deflection (m) keeping the tip in contact.
    copies : number of identical copies tiled (MIIC uses copies 2..n as steady state).
    seed : noise seed (deterministic result).
    min_deflection : z_d must exceed this everywhere (m); the default 0.5 nm is a margin above
        zero deflection, where the tip would leave the surface.
    crest_factor : target peak/rms of the noise (see band_limited_white_noise); the default 3
        keeps the flat spectrum but avoids the ~5 rms peaks of plain random phases, which at
        the seed's 2 nm / 10 nm would come within a fraction of a nanometre of pull-off.
        ``None`` gives plain random phases.

    Raises
    ------
    ValueError if z_d would not stay above ``min_deflection``; the message gives the normal
    load increase or the rms reduction that would make it fit.
    """
    if not sample_rate > 0.0:
        raise ValueError(f"sample_rate must be positive, got {sample_rate!r} Hz")
    copy_length = int(round(duration * sample_rate))
    if copy_length < 2:
        raise ValueError(f"duration {duration!r} s gives fewer than 2 samples per copy")
    if int(copies) != copies or copies < 1:
        raise ValueError(f"copies must be a positive integer, got {copies!r}")
    copies = int(copies)

    noise = band_limited_white_noise(
        copy_length, sample_rate, cutoff_hz, rms, seed, crest_factor=crest_factor
    )
    depth = -float(np.min(noise))  # deepest excursion below the normal load (m), > 0
    lowest = normal_load - depth
    if not lowest > min_deflection:
        nm = 1e9
        needed_load = min_deflection + depth
        message = (
            f"the desired deflection would leave the surface: min z_d = {lowest * nm:.3f} nm "
            f"is not above min_deflection = {min_deflection * nm:.3f} nm (noise dips "
            f"{depth * nm:.3f} nm below the normal load). Raise normal_load by more than "
            f"{(needed_load - normal_load) * nm:.3f} nm (to > {needed_load * nm:.3f} nm)"
        )
        if normal_load > min_deflection:
            factor = (normal_load - min_deflection) / depth
            message += (
                f", or lower rms by a factor below {factor:.4f} "
                f"(to < {rms * factor * nm:.4f} nm)"
            )
        else:
            message += "; no rms reduction helps while normal_load <= min_deflection"
        raise ValueError(message + ".")

    return Excitation(
        z_d=np.tile(normal_load + noise, copies),
        sample_rate=float(sample_rate),
        copy_length=copy_length,
        cutoff_hz=float(cutoff_hz),
        rms=float(rms),
        normal_load=float(normal_load),
        copies=copies,
        seed=int(seed),
    )


def _welch_spectra(x: np.ndarray, *, sample_rate: float, segment_length: int,
                   overlap: int | None) -> tuple[np.ndarray, np.ndarray, float]:
    x = np.asarray(x, dtype=float)
    if x.ndim != 1:
        raise ValueError(f"expected a 1-D record, got shape {x.shape}")
    nper = int(segment_length)
    nover = nper // 2 if overlap is None else int(overlap)
    if not 2 <= nper <= x.size:
        raise ValueError(f"segment_length must be in 2..{x.size}, got {segment_length!r}")
    if not 0 <= nover < nper:
        raise ValueError(f"overlap must be in 0..{nper - 1}, got {overlap!r}")
    fs = float(sample_rate)
    if not (np.isfinite(fs) and fs > 0):
        raise ValueError(f"sample_rate must be > 0, got {sample_rate!r}")
    step = nper - nover
    nseg = (x.size - nover) // step
    segs = np.lib.stride_tricks.sliding_window_view(x, nper)[::step][:nseg]
    window = 0.5 - 0.5 * np.cos(2.0 * np.pi * np.arange(nper) / nper)  # periodic Hann
    spec = np.fft.rfft((segs - segs.mean(axis=1, keepdims=True)) * window, axis=1)
    return spec, np.fft.rfftfreq(nper, 1.0 / fs), 1.0 / (fs * float(np.sum(window**2)))


def welch_spectra(x: np.ndarray, y: np.ndarray, *, sample_rate: float, segment_length: int,
                  overlap: int | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(f in Hz, S_xx, S_yy, S_xy): `welch_psd` of x and of y and `welch_csd` of x and y,
    each record's segments transformed once."""
    xs, freq, scale = _welch_spectra(x, sample_rate=sample_rate,
                                     segment_length=segment_length, overlap=overlap)
    if np.shape(y) != np.shape(x):
        raise ValueError(f"x and y differ in shape: {np.shape(x)} vs {np.shape(y)}")
    ys, _, _ = _welch_spectra(y, sample_rate=sample_rate, segment_length=segment_length,
                              overlap=overlap)
    nper = int(segment_length)
    return (freq, _power(xs, scale, nper), _power(ys, scale, nper),
            _one_sided(np.mean(np.conj(xs) * ys, axis=0) * scale, nper))


def welch_csd(x: np.ndarray, y: np.ndarray, *, sample_rate: float, segment_length: int,
              overlap: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(f in Hz, S_xy) the one-sided cross spectral density of records x and y (units of
    x times y per Hz) by Welch's method: segments of `segment_length` samples, `overlap`
    samples shared (default half), each mean-removed and periodic-Hann-windowed; S_xy is the
    segments' mean of conj(X) Y, doubled at every bin but DC and Nyquist. The definition of
    scipy.signal.csd's defaults (tests/test_signals.py checks it against it), without its
    import (~0.5 s, scipy.stats with it) on the thermal calibration's path."""
    freq, _, _, s_xy = welch_spectra(x, y, sample_rate=sample_rate,
                                     segment_length=segment_length, overlap=overlap)
    return freq, s_xy


def welch_psd(x: np.ndarray, *, sample_rate: float, segment_length: int,
              overlap: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(f in Hz, S_xx) the one-sided power spectral density of record x (units of x squared
    per Hz) by Welch's method, as `welch_csd` of x with itself (real)."""
    xs, freq, scale = _welch_spectra(x, sample_rate=sample_rate,
                                     segment_length=segment_length, overlap=overlap)
    return freq, _power(xs, scale, int(segment_length))


def _power(spec: np.ndarray, scale: float, nper: int) -> np.ndarray:
    return _one_sided(np.mean(spec.real**2 + spec.imag**2, axis=0) * scale, nper)


def _one_sided(p: np.ndarray, nper: int) -> np.ndarray:
    p[1:-1 if nper % 2 == 0 else None] *= 2.0
    return p

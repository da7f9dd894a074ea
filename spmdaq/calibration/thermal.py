"""Spring constant, resonance and Q from the free cantilever's thermal noise.

Pure functions over numpy arrays, no I/O, SI units (m, s, Hz, K, N/m). Hutter & Bechhoefer
(1993): Welch PSD of the free cantilever's deflection, fit of a damped simple harmonic
oscillator plus a white floor, analytic area of the oscillator part,
``k = correction * k_B T / <d^2>``; `thermal_fit_std` gives the fit's standard uncertainties.
See docs/calibration.md for the method, the correction factors and their sources.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from spmdaq.signals import welch_psd

#: Boltzmann constant, J/K (exact, SI 2019).
BOLTZMANN = 1.380649e-23

#: Butt & Jaschke (1995) factor for a rectangular cantilever read by an optical lever whose
#: sensitivity comes from a static force curve, first mode only: k = 0.817 k_B T / <d*^2>.
#: (0.971 for the first mode's true end deflection, divided by chi^2 = 1.09^2 for the slope
#: of a free-vibration mode against the slope of a statically end-loaded beam.)
BUTT_JASCHKE_OPTICAL_LEVER = 0.817

#: Welch segments are the power of two nearest to sample_rate / THERMAL_BIN_HZ samples, i.e.
#: bins of about this width (Hz): fine against any cantilever linewidth f0/Q of interest here.
THERMAL_BIN_HZ = 12.0

#: Order of the Butterworth anti-alias filter `thermal_spring_constant(ai_filter_hz=...)`
#: divides out (the emulator's `daq.ai_filter_hz` filter; a real card's from its datasheet).
AI_FILTER_ORDER = 4

#: Whittle (maximum-likelihood) refinement: reweighted least-squares passes at most.
WHITTLE_ITERATIONS = 8


# --------------------------------------------------------------------------------------------
# Thermal noise


@dataclass(frozen=True, eq=False)
class ThermalFit:
    """Result of `thermal_spring_constant`.

    spring_constant: N/m; resonance_hz: f0 of the fitted oscillator, Hz; quality_factor: Q;
    white_noise_psd: fitted white floor B, m^2/Hz (one-sided); mean_square: <d^2> of the
    oscillator part, m^2 (analytic area A pi Q / (2 f0^3)); correction: the factor applied;
    temperature: K; freq_hz, psd: the fitted band of the one-sided Welch PSD (Hz, m^2/Hz);
    model_psd: the fitted model on freq_hz, m^2/Hz; band: (f_lo, f_hi) in Hz;
    n_averages: Welch segments averaged; segment_length: samples per segment;
    filter_gain: |H(f)|^2 of the AI anti-alias filter on freq_hz that multiplies the
    oscillator term of the model (None: no filter). psd and model_psd are as read (filtered).
    """

    spring_constant: float
    resonance_hz: float
    quality_factor: float
    white_noise_psd: float
    mean_square: float
    correction: float
    temperature: float
    freq_hz: np.ndarray
    psd: np.ndarray
    model_psd: np.ndarray
    band: tuple[float, float]
    n_averages: int
    segment_length: int
    filter_gain: np.ndarray | None = None

    @property
    def amplitude(self) -> float:
        """A of the oscillator term A / ((f0^2 - f^2)^2 + (f f0 / Q)^2), m^2 Hz^3."""
        return 2.0 * self.mean_square * self.resonance_hz**3 / (np.pi * self.quality_factor)


def sho_psd(freq_hz: ArrayLike, amplitude: float, resonance_hz: float, quality_factor: float,
            white_noise_psd: float = 0.0) -> np.ndarray:
    """One-sided PSD (m^2/Hz) of a damped harmonic oscillator plus a white floor:
    ``A / ((f0^2 - f^2)^2 + (f f0 / Q)^2) + B``. amplitude A in m^2 Hz^3, f in Hz."""
    f = np.asarray(freq_hz, dtype=np.float64)
    f0 = float(resonance_hz)
    return amplitude / ((f0 * f0 - f * f) ** 2 + (f * f0 / quality_factor) ** 2) + white_noise_psd


def sho_mean_square(amplitude: float, resonance_hz: float, quality_factor: float) -> float:
    """Area of the oscillator term over 0 < f < inf: ``A pi Q / (2 f0^3)`` (m^2)."""
    return float(amplitude * np.pi * quality_factor / (2.0 * resonance_hz**3))


def default_thermal_band(peak_hz: float, sample_rate: float) -> tuple[float, float]:
    """Auto fit band around a PSD peak: ``(0.3 f_peak, min(2.5 f_peak, 0.9 f_Nyquist))`` Hz."""
    return 0.3 * peak_hz, min(2.5 * peak_hz, 0.45 * sample_rate)


def _default_segment_length(n: int, sample_rate: float) -> int:
    target = sample_rate / THERMAL_BIN_HZ
    length = int(2 ** round(np.log2(max(target, 16.0))))
    while length > n // 4 and length > 64:
        length //= 2
    return length


def _smooth(x: np.ndarray, width: int) -> np.ndarray:
    if width <= 1:
        return x
    return np.convolve(x, np.ones(width) / width, mode="same")


def _peak_start(freq: np.ndarray, psd: np.ndarray) -> tuple[float, float, float]:
    """Start values (f_peak, Q, floor) from a PSD. The peak of f^2 S(f), which for an
    oscillator lies exactly at f0 and flattens 1/f^2 drift, found on a lightly smoothed PSD."""
    n = len(freq)
    smooth = _smooth(psd, max(1, min(7, n // 200 * 2 + 1)))
    lo = max(3, n // 500)  # skip DC and the Hann main lobe around it
    i = lo + int(np.argmax(freq[lo:] ** 2 * smooth[lo:]))
    peak = smooth[i]
    floor = float(np.median(smooth[-max(3, n // 20):]))
    floor = min(floor, 0.5 * peak)
    half = floor + 0.5 * (peak - floor)
    left = i
    while left > lo and smooth[left] > half:
        left -= 1
    right = i
    while right < n - 1 and smooth[right] > half:
        right += 1
    width = freq[right] - freq[left]
    q = freq[i] / width if width > 0 else 10.0
    return float(freq[i]), float(np.clip(q, 0.5, 1e5)), max(floor, 0.0)


def _fit_sho(freq: np.ndarray, psd: np.ndarray, f0: float, q: float, floor: float,
             *, whittle: bool = True,
             gain: np.ndarray | None = None) -> tuple[float, float, float, float]:
    """Fit (A, f0, Q, B) of `sho_psd` to psd on freq; with `gain` (|H(f)|^2 of an AI
    filter) the model is gain x oscillator + B: the filter shapes the lever's motion, not
    the white floor the converter and sensor add after it.

    Stage 1: least squares on log(model) - log(psd) (equal weight to peak and wings; robust
    from rough starts). Stage 2 (whittle=True): the Whittle maximum-likelihood estimate for
    averaged periodogram bins, reached by iteratively reweighted least squares with residuals
    (psd - model) / model_previous; its fixed point solves sum (psd - M) / M^2 dM/dtheta = 0,
    the Whittle stationarity condition. The log fit alone is biased low by about 1/(2 K) for
    K averages (E[log] of a chi^2 mean); the Whittle estimate is not.
    """
    scale = float(np.max(psd))
    p = psd / scale
    # parameters: log(P0/scale) with P0 = A / f0^4 the DC level (~ peak / Q^2), log f0,
    # log Q, B/scale
    x0 = np.array([np.log(1.0 / q**2), np.log(f0), np.log(q), floor / scale])
    g = np.ones_like(freq) if gain is None else np.asarray(gain, dtype=np.float64)

    def model(x: np.ndarray) -> np.ndarray:
        p0, fr, qq, b = np.exp(x[0]), np.exp(x[1]), np.exp(x[2]), x[3]
        u = freq / fr
        return g * p0 / ((1.0 - u * u) ** 2 + (u / qq) ** 2) + b

    lower = [-np.inf, np.log(freq[0]) - 1.0, np.log(0.3), 0.0]
    upper = [np.inf, np.log(freq[-1]) + 1.0, np.log(1e6), np.inf]
    x0 = np.clip(x0, np.array(lower) + 1e-9, np.array(upper) - 1e-9)
    import scipy.optimize  # lazily: ~0.2 s that `spmdaq analyze` does not need
    fit = scipy.optimize.least_squares(lambda x: np.log(model(x)) - np.log(p), x0,
                                       bounds=(lower, upper), x_scale="jac", method="trf")
    x = fit.x
    if whittle:
        for _ in range(WHITTLE_ITERATIONS):
            w = model(x)
            fit = scipy.optimize.least_squares(lambda x, w=w: (p - model(x)) / w, x,
                                               bounds=(lower, upper), x_scale="jac",
                                               method="trf")
            change = np.max(np.abs(fit.x[:3] - x[:3]))
            x = fit.x
            if change < 1e-9:
                break
    p0, fr, qq, b = np.exp(x[0]) * scale, np.exp(x[1]), np.exp(x[2]), x[3] * scale
    return float(p0 * fr**4), float(fr), float(qq), float(b)


def thermal_spring_constant(deflection_m: ArrayLike, sample_rate: float, temperature: float,
                            *, correction: float = 1.0,
                            band: tuple[float, float] | None = None,
                            segment_length: int | None = None,
                            ai_filter_hz: float = 0.0,
                            ai_filter_order: int = AI_FILTER_ORDER) -> ThermalFit:
    """Spring constant (N/m) from the thermal motion of the free cantilever.

    deflection_m: deflection record in m (sensor volts x invols), tip out of contact;
    sample_rate: S/s; temperature: K; correction: factor in ``k = correction k_B T / <d^2>``
    (1 for a point-mass oscillator whose deflection is read directly with its static
    sensitivity, as the emulator's; `BUTT_JASCHKE_OPTICAL_LEVER` = 0.817 for a rectangular
    beam read by an optical lever calibrated by a force curve);
    band: (f_lo, f_hi) Hz of the fit, default `default_thermal_band` around the PSD peak;
    segment_length: Welch segment in samples (Hann, half overlap), default bins of ~12 Hz;
    ai_filter_hz, ai_filter_order: corner (Hz) and order of the AI chain's anti-alias filter,
    a Butterworth (corner 0: none; the device advertises both); the oscillator term of the
    fitted model is multiplied by its |H(f)|^2 = 1 / (1 + (f/fc)^(2 order)) (the white floor
    of the sensor and converter, added after the filter, is not), so a resonance near the
    corner is not under-read (k over-read). (Dividing the PSD by |H|^2 instead amplifies that
    floor by 1 + (f/fc)^8 over the fit band: k read 1-1.5 % and Q 7-10 % high for 10-15 kHz
    levers behind a 20 kHz filter on the twin.)
    """
    x = np.asarray(deflection_m, dtype=np.float64)
    if x.ndim != 1 or x.size < 256:
        raise ValueError("deflection_m must be a one-dimensional record of >= 256 samples")
    if not np.all(np.isfinite(x)):
        raise ValueError("deflection_m contains non-finite values")
    fs = float(sample_rate)
    if not np.isfinite(fs) or fs <= 0:
        raise ValueError(f"sample_rate must be > 0, got {sample_rate!r}")
    if not np.isfinite(temperature) or temperature <= 0:
        raise ValueError(f"temperature must be > 0 K, got {temperature!r}")
    if not np.isfinite(correction) or correction <= 0:
        raise ValueError(f"correction must be > 0, got {correction!r}")
    nper = _default_segment_length(x.size, fs) if segment_length is None else int(segment_length)
    if not 64 <= nper <= x.size:
        raise ValueError(f"segment_length must be in 64..{x.size}, got {segment_length!r}")
    if np.ptp(x) == 0:
        raise ValueError("deflection_m is constant: no thermal motion to fit")
    noverlap = nper // 2
    freq, psd = welch_psd(x, sample_rate=fs, segment_length=nper, overlap=noverlap)
    gain = None
    if ai_filter_hz and ai_filter_hz > 0:
        if int(ai_filter_order) < 1:
            raise ValueError(f"ai_filter_order must be >= 1, got {ai_filter_order!r}")
        gain = 1.0 / (1.0 + (freq / float(ai_filter_hz)) ** (2 * int(ai_filter_order)))
    n_avg = 1 + (x.size - nper) // (nper - noverlap)
    f_peak, q0, floor0 = _peak_start(freq, psd if gain is None else psd / gain)
    if band is None:
        band = default_thermal_band(f_peak, fs)
    f_lo, f_hi = float(band[0]), float(band[1])
    if not 0 < f_lo < f_hi <= fs / 2:
        raise ValueError(f"band must satisfy 0 < f_lo < f_hi <= {fs / 2:g} Hz, got {band!r}")
    sel = (freq >= f_lo) & (freq <= f_hi)
    if np.count_nonzero(sel) < 8:
        raise ValueError(f"band {band!r} holds fewer than 8 PSD bins; lengthen segment_length")
    if not f_lo < f_peak < f_hi:
        f_peak = float(freq[sel][np.argmax(psd[sel])])
    fb, pb = freq[sel], psd[sel]
    gb = None if gain is None else gain[sel]
    if np.any(pb <= 0):
        raise ValueError("the PSD has empty bins in the band (quantised to silence?)")
    amp, f0, q, white = _fit_sho(fb, pb, f_peak, q0, floor0, gain=gb)
    mean_square = sho_mean_square(amp, f0, q)
    k = float(correction) * BOLTZMANN * float(temperature) / mean_square
    return ThermalFit(
        spring_constant=k, resonance_hz=f0, quality_factor=q, white_noise_psd=white,
        mean_square=mean_square, correction=float(correction), temperature=float(temperature),
        freq_hz=fb, psd=pb,
        model_psd=sho_psd(fb, amp, f0, q) * (1.0 if gb is None else gb) + white,
        band=(f_lo, f_hi), n_averages=int(n_avg), segment_length=nper, filter_gain=gb,
    )


HANN_ENBW_BINS = 1.5
HANN_OVERLAP_VARIANCE = 1.056


def thermal_fit_std(fit: ThermalFit) -> dict[str, float]:
    """Relative standard uncertainties of the thermal fit's spring constant, resonance and Q
    from the Whittle likelihood's Fisher information: each averaged periodogram bin has
    relative variance 1/K (K Welch averages), so cov(x) = c (J^T J)^-1 / K (c = 1.5 x 1.056
    for the Hann window's correlated bins and segments) with
    J = d ln(model) / dx over the fitted bins, x = (ln P0, ln f0, ln Q, B) and
    k ~ 1 / (P0 f0 Q). Returns {"spring_constant", "resonance_hz", "quality_factor"}."""
    f = fit.freq_hz
    amp = fit.amplitude
    f0, q, b = fit.resonance_hz, fit.quality_factor, fit.white_noise_psd
    p0 = amp / f0**4

    g = np.ones_like(f) if fit.filter_gain is None else fit.filter_gain

    def model(x):
        u = f / np.exp(x[1])
        return g * np.exp(x[0]) / ((1.0 - u * u) ** 2 + (u / np.exp(x[2])) ** 2) + x[3] * p0

    x = np.array([np.log(p0), np.log(f0), np.log(q), b / p0])
    m0 = model(x)
    cols = []
    for i in range(4):
        e = np.zeros(4)
        e[i] = 1e-6
        cols.append((model(x + e) - model(x - e)) / 2e-6 / m0)
    jac = np.column_stack(cols)
    # adjacent Hann bins are not independent (equivalent noise bandwidth 1.5 bins) and
    # half-overlapping Hann segments are correlated (variance x 1.056)
    cov = np.linalg.pinv(jac.T @ jac) * (HANN_ENBW_BINS * HANN_OVERLAP_VARIANCE
                                         / max(fit.n_averages, 1))
    gk = np.array([-1.0, -1.0, -1.0, 0.0])
    return {"spring_constant": float(np.sqrt(max(gk @ cov @ gk, 0.0))),
            "resonance_hz": float(np.sqrt(max(cov[1, 1], 0.0))),
            "quality_factor": float(np.sqrt(max(cov[2, 2], 0.0)))}

"""Cantilever calibration numerics: thermal-noise spring constant, contact point, invols.

Pure functions over numpy arrays, no I/O, SI units (m, s, Hz, K, N/m) except where a name says
volts. See docs/calibration.md for the method, the correction factors and their sources.

- `thermal_spring_constant`: Hutter & Bechhoefer (1993). Welch PSD of the free cantilever's
  deflection, fit of a damped simple harmonic oscillator plus a white floor, analytic area of
  the oscillator part, ``k = correction * k_B T / <d^2>``.
- `contact_point`: baseline + onset fit on an extension curve (Hertz
  ``d = a (z - z_c - d)^(3/2)``, power law with a fitted exponent, linear ``d = s (z - z_c)``,
  or "auto": the better of linear and Hertz), contact z by profiling the misfit over ``z_c``.
- `invols_from_force_curve`: deflection sensitivity (nm/V) from the in-contact slope on a hard
  reference.
- `force_curve_waveform`, `extension_start`: the force-curve AO waveform and where its
  extension (re-approach) half starts in a capture.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.optimize
from numpy.typing import ArrayLike

__all__ = [
    "BOLTZMANN",
    "BUTT_JASCHKE_OPTICAL_LEVER",
    "CONTACT_MODELS",
    "ContactFit",
    "InvolsFit",
    "ThermalFit",
    "contact_point",
    "contact_point_std",
    "default_thermal_band",
    "extension_start",
    "force_curve_waveform",
    "invols_from_force_curve",
    "sho_mean_square",
    "sho_psd",
    "snap_in_contact",
    "thermal_fit_std",
    "thermal_spring_constant",
]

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
    import scipy.signal  # imported here: ~1 s, and only the thermal fit needs it

    freq, psd = scipy.signal.welch(x, fs=fs, window="hann", nperseg=nper, noverlap=noverlap,
                                   detrend="constant", scaling="density")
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


# --------------------------------------------------------------------------------------------
# Force-curve waveform


def _smooth_ramp(n: int, corner_fraction: float) -> np.ndarray:
    """0 -> 1 over n samples: constant velocity with raised-cosine velocity corners of
    corner_fraction of the ramp at each end (position and velocity continuous)."""
    tau = np.arange(n) / max(n - 1, 1)
    c = corner_fraction
    if c <= 0:
        return tau
    v = 1.0 / (1.0 - c)
    u = np.empty(n)
    head = tau < c
    tail = tau > 1.0 - c
    mid = ~(head | tail)
    th = tau[head]
    u[head] = v * (th / 2 - c / (2 * np.pi) * np.sin(np.pi * th / c))
    u[mid] = v * (c / 2 + tau[mid] - c)
    tt = 1.0 - tau[tail]
    u[tail] = 1.0 - v * (tt / 2 - c / (2 * np.pi) * np.sin(np.pi * tt / c))
    return u


def force_curve_waveform(sample_rate: float, *, retract_volts: float, duration: float,
                         corner_fraction: float = 0.1, overshoot_volts: float = 0.0,
                         dwell: float = 0.0) -> np.ndarray:
    """AO volts of one force curve: 0 V -> -retract_volts (retract: the sample moves away and
    the tip loses contact) -> 0 V (extension: re-approach, the half to analyse).

    With `overshoot_volts` > 0 the extension goes on to +overshoot_volts and a third ramp
    returns to 0 V: piezo hysteresis makes the re-approach fall short of where the retract
    began, so a curve meant to cross the contact point again must extend past 0 V. The ramps
    then share `duration` in proportion to their travel (one constant speed).

    Two linear ramps of duration/2 each, their velocity rounded by raised-cosine corners over
    corner_fraction (0 .. 0.5) of each ramp at both ends, so the AO starts and ends at rest and
    turns round smoothly. sample_rate in S/s, duration in s, retract_volts > 0 in V.
    The extension half starts at `extension_start`.

    `dwell` (s, default 0) holds the AO at -retract_volts between the retract and the
    extension (added to `duration`): a viscoelastic surface recovers from its indent with
    its retardation times after the pull-off, so an extension that starts at once meets a
    surface still depressed and reads the contact point late (by ~9 nm for a cone 180 nm deep
    in the seed's PDMS). A dwell of a few of the slowest retardation times lets it recover.
    """
    fs = float(sample_rate)
    if not np.isfinite(fs) or fs <= 0:
        raise ValueError(f"sample_rate must be > 0, got {sample_rate!r}")
    if not np.isfinite(retract_volts) or retract_volts <= 0:
        raise ValueError(f"retract_volts must be > 0 V, got {retract_volts!r}")
    if not 0 <= corner_fraction <= 0.5:
        raise ValueError(f"corner_fraction must be in [0, 0.5], got {corner_fraction!r}")
    n = int(round(float(duration) * fs))
    if n < 8:
        raise ValueError(f"duration {duration!r} s gives fewer than 8 samples")
    if not np.isfinite(dwell) or dwell < 0:
        raise ValueError(f"dwell must be >= 0 s, got {dwell!r}")
    hold = np.full(int(round(float(dwell) * fs)), -float(retract_volts))
    if overshoot_volts > 0:
        r, o = float(retract_volts), float(overshoot_volts)
        travel = 2 * (r + o)
        n1 = max(int(round(n * r / travel)), 4)
        n2 = max(int(round(n * (r + o) / travel)), 4)
        n3 = max(n - n1 - n2, 4)
        down = -r * _smooth_ramp(n1 + 1, corner_fraction)
        up = -r + (r + o) * _smooth_ramp(n2 + 1, corner_fraction)
        back = o * (1.0 - _smooth_ramp(n3 + 1, corner_fraction))
        return np.concatenate([down, hold, up[1:], back[1:]]) + 0.0
    n_down = n // 2 + 1  # the two ramps share the turnaround sample
    down = -float(retract_volts) * _smooth_ramp(n_down, corner_fraction)
    up = -float(retract_volts) * (1.0 - _smooth_ramp(n - n_down + 1, corner_fraction))
    return np.concatenate([down, hold, up[1:]]) + 0.0  # + 0.0: no negative zeros


def extension_start(ao: ArrayLike, *, latency_samples: int = 0) -> int:
    """Index of the first captured sample of the extension half of a force curve played as
    `ao` (volts): the last sample at the AO minimum (the turnaround) plus latency_samples
    (AI sample n + latency answers AO sample n). Works for an offset or padded waveform too."""
    a = np.asarray(ao, dtype=np.float64)
    if a.ndim != 1 or a.size == 0:
        raise ValueError("ao must be a non-empty one-dimensional array")
    lowest = np.flatnonzero(a == a.min())
    return int(lowest[-1]) + int(latency_samples)


# --------------------------------------------------------------------------------------------
# Contact point and deflection sensitivity

#: Onset models of `contact_point`: name -> exponent n of d = a x^n (None: fitted).
CONTACT_MODELS: dict[str, float | None] = {"linear": 1.0, "hertz": 1.5, "power": None}

#: Fraction of the z range at its low end taken as the first baseline guess.
BASELINE_GUESS_FRACTION = 0.1

#: Grid points of the contact-z profile before the bounded refinement.
PROFILE_GRID = 400

#: Exponent range of the "power" model.
POWER_EXPONENT_BOUNDS = (0.8, 2.5)


@dataclass(frozen=True, eq=False)
class ContactFit:
    """Result of `contact_point`.

    contact_z: z (m) where the onset model leaves the baseline; model: "linear", "hertz" or
    "power" (the one chosen by "auto"); exponent n and coefficient a of the onset
    d - baseline = a x^n for x > 0, with x = z - contact_z (linear) or the indentation
    z - contact_z - (d - baseline) (hertz, power); a is in (deflection unit) / m^n (for the
    linear model in metres: the dimensionless slope, 1 on a hard sample);
    baseline_offset (deflection unit) and baseline_slope (deflection unit / m): the
    non-contact baseline offset + slope * z; residual_rms: rms misfit over the fit window
    (deflection unit); n_points: points in the window; fit_range: (z_lo, z_hi) of the window
    in m; model_rms: contact-side rms misfit of each model tried (auto), for the record.
    """

    contact_z: float
    model: str
    exponent: float
    coefficient: float
    baseline_offset: float
    baseline_slope: float
    residual_rms: float
    n_points: int
    fit_range: tuple[float, float]
    model_rms: dict[str, float]
    snap_step: float = 0.0  # fitted downward step at the contact (contact_point(snap=True))

    def baseline(self, z_m: ArrayLike) -> np.ndarray:
        """Baseline deflection at z (m), in the deflection unit of the fit."""
        return self.baseline_offset + self.baseline_slope * np.asarray(z_m, dtype=np.float64)


@dataclass(frozen=True, eq=False)
class InvolsFit:
    """Result of `invols_from_force_curve`.

    invols_nm_per_volt: deflection sensitivity, nm of deflection per volt; contact_z: m;
    r2: coefficient of determination of the in-contact line; n_points: points in that fit;
    slope_volts_per_nm: the fitted slope; contact: the `ContactFit` (deflection in volts).
    """

    invols_nm_per_volt: float
    contact_z: float
    r2: float
    n_points: int
    slope_volts_per_nm: float
    contact: ContactFit


def _onset_model(z: np.ndarray, d: np.ndarray, zc: float, n: float, a: float,
                 corrected: bool) -> np.ndarray:
    x = z - zc - d if corrected else z - zc
    return a * np.where(x > 0, np.abs(x) ** n, 0.0)


def _onset_lsq(z: np.ndarray, d: np.ndarray, zc: float, n: float, corrected: bool,
               step: bool = False) -> tuple[float, float, float]:
    """RSS, coefficient a and step c of d = a max(x, 0)^n - c [x > 0] for a given contact z
    (c = 0 unless step; with step, c >= 0 and a > 0 or the plain fit)."""
    x = z - zc - d if corrected else z - zc
    g = np.where(x > 0, np.abs(x) ** n, 0.0)
    if step:
        m = np.column_stack([g, -(x > 0).astype(np.float64)])
        sol = np.linalg.lstsq(m, d, rcond=None)[0]
        if sol[0] > 0 and sol[1] > 0:
            r = d - m @ sol
            return float(r @ r), float(sol[0]), float(sol[1])
    gg = float(g @ g)
    a = float(g @ d) / gg if gg > 0 else 0.0
    r = d - a * g
    return float(r @ r), a, 0.0


def _onset_rss(z: np.ndarray, d: np.ndarray, zc: float, n: float,
               corrected: bool, step: bool = False) -> tuple[float, float]:
    """RSS and least-squares coefficient a of d = a max(x, 0)^n for a given contact z (with
    step: minus a fitted step c >= 0 at the contact, `_onset_lsq`)."""
    r, a, _ = _onset_lsq(z, d, zc, n, corrected, step)
    return r, a


def _fit_onset(z: np.ndarray, d: np.ndarray, exponent: float | None, corrected: bool,
               zc_lo: float, zc_hi: float,
               snap_step: bool = False) -> tuple[float, float, float, float]:
    """(contact z, exponent, coefficient, rss): a grid profile of the RSS over contact z
    (and exponent when None), then a bounded refinement."""
    grid = np.linspace(zc_lo, zc_hi, PROFILE_GRID)
    step = grid[1] - grid[0]
    if exponent is not None:
        rss = np.array([_onset_rss(z, d, g, exponent, corrected, snap_step)[0] for g in grid])
        i = int(np.argmin(rss))
        lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, PROFILE_GRID - 1)]
        opt = scipy.optimize.minimize_scalar(
            lambda q: _onset_rss(z, d, q, exponent, corrected, snap_step)[0], bounds=(lo, hi),
            method="bounded", options={"xatol": 1e-6 * step})
        zc = float(opt.x) if opt.fun <= rss[i] else float(grid[i])
        r, a = _onset_rss(z, d, zc, exponent, corrected, snap_step)
        return zc, float(exponent), a, r
    coarse = grid[::8]
    best = (np.inf, 0.0, 0.0)
    for n in np.arange(POWER_EXPONENT_BOUNDS[0], POWER_EXPONENT_BOUNDS[1] + 1e-9, 0.1):
        for g in coarse:
            r = _onset_rss(z, d, g, n, corrected, snap_step)[0]
            if r < best[0]:
                best = (r, g, n)
    span = zc_hi - zc_lo

    def cost(p: np.ndarray) -> float:
        return _onset_rss(z, d, zc_lo + p[0] * span, p[1], corrected, snap_step)[0]

    opt = scipy.optimize.minimize(
        cost, [(best[1] - zc_lo) / span, best[2]], method="Nelder-Mead",
        bounds=[(0.0, 1.0), POWER_EXPONENT_BOUNDS],
        options={"xatol": 1e-7, "fatol": 1e-9 * best[0], "maxiter": 2000})
    p = opt.x if opt.fun <= best[0] else np.array([(best[1] - zc_lo) / span, best[2]])
    zc, n = zc_lo + float(p[0]) * span, float(p[1])
    r, a = _onset_rss(z, d, zc, n, corrected, snap_step)
    return zc, n, a, r


def _baseline_fit(z: np.ndarray, d: np.ndarray, slope: bool) -> tuple[float, float, float]:
    """(offset, slope, robust noise sigma) of the non-contact baseline."""
    if slope:
        b1, b0 = np.polyfit(z, d, 1)
    else:
        b1, b0 = 0.0, float(np.median(d))
    res = d - (b0 + b1 * z)
    sigma = 1.4826 * float(np.median(np.abs(res - np.median(res))))
    return float(b0), float(b1), sigma


def _contact_core(z: np.ndarray, d: np.ndarray, model: str, baseline_slope: bool,
                  fit_fraction: float, corrected: bool, step: bool = False) -> ContactFit:
    order = np.argsort(z, kind="stable")
    z, d = z[order], d[order]
    z_span = z[-1] - z[0]
    if not z_span > 0:
        raise ValueError("z_m does not vary: not a force curve")
    base_sel = z <= z[0] + BASELINE_GUESS_FRACTION * z_span
    names = ["linear", "hertz"] if model == "auto" else [model]
    for _ in range(2):  # second pass: baseline from everything clearly before the contact
        if np.count_nonzero(base_sel) < 10:
            raise ValueError("fewer than 10 points before the contact to fit a baseline")
        b0, b1, sigma = _baseline_fit(z[base_sel], d[base_sel], baseline_slope)
        dd = d - (b0 + b1 * z)
        rise = float(np.max(dd))
        if not rise > 10 * sigma:
            raise ValueError("no contact found: the deflection never rises clearly above the "
                             "baseline noise")
        top = fit_fraction * rise
        below_rough = np.flatnonzero(dd <= max(top / 3, 3 * sigma))
        if below_rough.size == 0 or below_rough[-1] + 1 >= z.size:
            raise ValueError("cannot locate the contact (no baseline before it)")
        i_rough = int(below_rough[-1]) + 1  # from here on the deflection stays up
        i_top = i_rough + int(np.argmax(dd[i_rough:] >= top))
        i_top = max(i_top, min(i_rough + 8, z.size - 1))
        z_rough, z_top = z[i_rough], z[i_top]
        z_lo = max(z[0], z_rough - 2 * (z_top - z_rough))
        win = (z >= z_lo) & (z <= z_top)
        zw, dw = z[win], dd[win]
        fits = {}
        for name in names:
            corr = corrected and name != "linear"
            fits[name] = _fit_onset(zw, dw, CONTACT_MODELS[name], corr, z_lo, z_rough,
                                    step and name != "linear")
        # compare models on the contact side only, where they differ (same points for all)
        z_cmp = min(f[0] for f in fits.values())
        cmp_sel = zw >= z_cmp
        model_rms = {}
        for name, (c, n, a, _) in fits.items():
            corr = corrected and name != "linear"
            c_step = _onset_lsq(zw, dw, c, n, corr, step and name != "linear")[2]
            resid = dw[cmp_sel] - _onset_model(zw[cmp_sel], dw[cmp_sel], c, n, a, corr) \
                + c_step * (zw[cmp_sel] - c - (dw[cmp_sel] if corr else 0.0) > 0)
            model_rms[name] = float(np.sqrt(np.mean(resid**2)))
        chosen = min(model_rms, key=model_rms.__getitem__)
        zc, n, a, rss = fits[chosen]
        snap_step = _onset_lsq(zw, dw, zc, n, corrected and chosen != "linear",
                               step and chosen != "linear")[2]
        margin = max(0.5 * (z_top - zc), 3 * z_span / z.size)
        # a slow onset (cone: d ~ x^2) puts z_top far past the contact: keep at least the
        # first half of the free approach for the baseline
        margin = min(margin, 0.5 * max(zc - z[0], 0.0))
        base_sel = z <= zc - margin
    return ContactFit(
        contact_z=float(zc), model=chosen, exponent=float(n), coefficient=float(a),
        baseline_offset=b0, baseline_slope=b1, residual_rms=float(np.sqrt(rss / zw.size)),
        n_points=int(zw.size), fit_range=(float(z_lo), float(z_top)), model_rms=model_rms,
        snap_step=float(snap_step),
    )


def _check_curve(z_m: ArrayLike, deflection: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    z = np.asarray(z_m, dtype=np.float64)
    d = np.asarray(deflection, dtype=np.float64)
    if z.ndim != 1 or z.shape != d.shape:
        raise ValueError("z_m and the deflection must be one-dimensional and of equal length")
    if z.size < 50:
        raise ValueError("a force curve needs at least 50 points")
    if not (np.all(np.isfinite(z)) and np.all(np.isfinite(d))):
        raise ValueError("z_m or the deflection contains non-finite values")
    return z, d


def contact_point(z_m: ArrayLike, deflection_m: ArrayLike, *, model: str = "hertz",
                  baseline_slope: bool = False, fit_fraction: float = 0.3,
                  snap: bool = False) -> ContactFit:
    """Contact z of an extension (approach) curve.

    z_m: piezo displacement in m measured by the z sensor, increasing towards the sample;
    deflection_m: cantilever deflection in m (AI volts x invols), same length. Only the
    extension half: the points are taken as a (z, d) scatter, sorted by z; at least the
    lowest tenth of the z range must be out of contact (the first baseline guess).

    Baseline: offset (and, with baseline_slope=True, a linear slope in z) fitted to the
    non-contact part. Onset, with x the indentation z - z_c - (d - baseline) for "hertz"
    (d - baseline = a x^(3/2), exact kinematics of an elastic sphere against a flat
    while the cantilever is linear) and "power" (exponent fitted in 0.8 .. 2.5: better for
    viscoelastic samples, whose onset at finite speed is sub-Hertzian), and
    x = z - z_c for "linear" (hard sample: d - baseline = s (z - z_c), s = 1 on sapphire);
    "auto" fits "linear" and "hertz" and keeps the one with the smaller rms misfit on the
    contact side. The fit window runs from below the contact up to where the deflection has
    risen by fit_fraction of its total rise above the baseline; z_c comes from profiling the
    least-squares misfit over z_c (the other parameters are linear given z_c).

    snap=True adds a downward step -c (c >= 0, fitted, `ContactFit.snap_step`) at the
    contact to the "hertz"/"power" onset: a DMT snap-in too small against the noise to be
    told on its own (`snap_in_contact`, the pull-off) still pulls a step-free onset fit late
    (~4 nm for 0.02 nN on the realistic bench; within 1 nm with the step).
    """
    z, d = _check_curve(z_m, deflection_m)
    if model not in (*CONTACT_MODELS, "auto"):
        raise ValueError(f"model must be one of {[*CONTACT_MODELS, 'auto']}, got {model!r}")
    if not 0 < fit_fraction <= 1:
        raise ValueError(f"fit_fraction must be in (0, 1], got {fit_fraction!r}")
    return _contact_core(z, d, model, baseline_slope, float(fit_fraction), corrected=True,
                         step=bool(snap))


def invols_from_force_curve(z_m: ArrayLike, deflection_volts: ArrayLike, *,
                            fit_fraction: tuple[float, float] = (0.2, 0.9),
                            baseline_slope: bool = False) -> InvolsFit:
    """Deflection sensitivity (nm/V) from the extension curve on a hard reference (sapphire).

    z_m: z-sensor displacement in m, increasing towards the sample; deflection_volts: the
    deflection AI channel in V. On a hard sample the deflection in contact equals the z
    displacement, so invols = 1 / slope of deflection volts against z in nm, fitted on the
    in-contact points whose deflection above the baseline lies between fit_fraction[0] and
    fit_fraction[1] of its total rise. The contact comes from `contact_point` with the
    linear model (unit-free, so run on volts).
    """
    z, v = _check_curve(z_m, deflection_volts)
    lo, hi = (float(f) for f in fit_fraction)
    if not 0 <= lo < hi <= 1:
        raise ValueError(f"fit_fraction must satisfy 0 <= lo < hi <= 1, got {fit_fraction!r}")
    contact = _contact_core(z, v, "linear", baseline_slope, 0.3, corrected=False)
    dv = v - contact.baseline(z)
    after = z > contact.contact_z
    rise = float(np.max(dv[after]))
    sel = after & (dv >= lo * rise) & (dv <= hi * rise)
    if np.count_nonzero(sel) < 10:
        raise ValueError("fewer than 10 in-contact points in the fit_fraction range")
    zn = z[sel] * 1e9
    slope, intercept = np.polyfit(zn, dv[sel], 1)
    resid = dv[sel] - (slope * zn + intercept)
    ss_tot = float(np.sum((dv[sel] - dv[sel].mean()) ** 2))
    r2 = 1.0 - float(resid @ resid) / ss_tot if ss_tot > 0 else 0.0
    if not slope > 0:
        raise ValueError("the in-contact deflection does not rise with z")
    return InvolsFit(invols_nm_per_volt=float(1.0 / slope), contact_z=contact.contact_z,
                     r2=r2, n_points=int(np.count_nonzero(sel)),
                     slope_volts_per_nm=float(slope), contact=contact)


def contact_point_std(z_m: ArrayLike, deflection_m: ArrayLike, fit: ContactFit) -> float:
    """Standard uncertainty (m) of `fit.contact_z` from the misfit profile of the onset fit:
    the half-width of the interval of z_c over which the residual sum of squares rises by
    one noise variance (RSS_min / n_points) above its minimum, the exponent held at the
    fitted value and the coefficient re-fitted (Delta chi^2 = 1). Same window and baseline
    as the fit; z and deflection as given to `contact_point`."""
    z = np.asarray(z_m, dtype=np.float64)
    d = np.asarray(deflection_m, dtype=np.float64)
    lo, hi = fit.fit_range
    win = (z >= lo) & (z <= hi)
    zw, dw = z[win], d[win] - fit.baseline(z[win])
    corrected = fit.model != "linear"
    with_step = fit.snap_step > 0
    rss0, _ = _onset_rss(zw, dw, fit.contact_z, fit.exponent, corrected, with_step)
    target = rss0 + max(rss0 / max(zw.size, 1), 1e-300)
    span = max(hi - lo, 1e-15)
    half = []
    for sign in (-1.0, 1.0):
        step = 1e-4 * span
        x = 0.0
        while step < span:
            r, _ = _onset_rss(zw, dw, fit.contact_z + sign * (x + step), fit.exponent,
                              corrected, with_step)
            if r >= target:
                break
            x += step
            step *= 1.5
        half.append(x + step)
    return float(min(0.5 * sum(half), span))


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


def snap_in_contact(z_m: ArrayLike, deflection_m: ArrayLike, adhesion_deflection: float,
                    *, baseline_fraction: float = 0.05) -> tuple[float, float] | None:
    """Contact z (m) of an extension curve on an adhesive (DMT) sample, and its standard
    uncertainty (m), from the snap-in: with a constant attraction F_ad in contact the
    deflection drops by adhesion_deflection = F_ad / k (m) the moment the tip touches.

    First the lever's swing: a resonant cantilever pulled by F_ad swings at once to about
    -F_ad / k or beyond, and on an adhesive viscoelastic surface it then keeps bouncing
    (contact on part of each cycle, mean deflection only 0.1-0.3 of the drop) for several nm
    of z before it settles in contact. The touch is the first sample whose deflection lies
    SNAP_SWING of the drop (and SNAP_SWING_SIGMAS noise sigmas) below the free baseline and
    after which the deflection keeps swinging below it (a fifth of the next SNAP_SWING_WINDOW
    samples below 3 sigma), walked back to where it left the +/-2 sigma band; its
    uncertainty combines 3 z steps with the free noise sigma (the thermally moving tip
    touches early by about that much). When the drop is too small against the noise for
    the swing to show, the moving-average detector below (`_snap_smoothed`)."""
    z = np.asarray(z_m, dtype=np.float64)
    d = np.asarray(deflection_m, dtype=np.float64)
    delta = float(adhesion_deflection)
    if not delta > 0 or z.shape != d.shape or d.size < 50:
        return None
    n0 = max(int(baseline_fraction * d.size), 10)
    base = float(np.median(d[:n0]))
    sigma = 1.4826 * float(np.median(np.abs(d[:n0] - base)))
    thr = max(SNAP_SWING * delta, SNAP_SWING_SIGMAS * sigma)
    if thr < 1.5 * delta:
        dd = d - base
        for i in (np.flatnonzero(dd[n0:] < -thr) + n0)[:50]:
            seg = dd[i:i + SNAP_SWING_WINDOW]
            if seg.size < SNAP_SWING_WINDOW:
                break
            if np.mean(seg < -3.0 * sigma) > 0.2:
                j = int(i)
                while j > n0 and dd[j - 1] < -2.0 * sigma:
                    j -= 1
                step = float(np.median(np.abs(np.diff(z[max(j - 50, 1):j + 1]))))
                # the z sensor's own noise is in z; the touch's spread is the free tip's
                return float(z[j]), float(np.hypot(3.0 * step, sigma)) + 1e-13
    return _snap_smoothed(z, d, delta, baseline_fraction=baseline_fraction)


def _snap_smoothed(z_m: ArrayLike, deflection_m: ArrayLike, adhesion_deflection: float,
                   *, baseline_fraction: float = 0.05) -> tuple[float, float] | None:
    """The snap-in from a moving average, for drops too small against the noise to show
    the lever's swing (see `snap_in_contact`).
    The deflection is smoothed by a centred moving average of w samples, w chosen so that
    the smoothed noise is a twentieth of the drop (SNAP_MIN_WINDOW .. SNAP_MAX_WINDOW), and
    the contact is the z where it first falls below the free baseline by SNAP_THRESHOLD of
    the drop and stays there (80 % of the next w samples). A quarter, not a half: with the
    oscillator cantilever and a cone (zero contact stiffness at h = 0) the drop is not a
    clean step but rings and creeps in over ~1 ms, hovering near half its depth at first;
    for a clean step the quarter crossing is w/4 samples early (added back). The baseline
    is the first baseline_fraction of the curve (a deep indent re-touches early in it).
    z_m and deflection_m in time order (the extension). None when the drop cannot be
    told from the noise: use `contact_point` then."""
    z = np.asarray(z_m, dtype=np.float64)
    d = np.asarray(deflection_m, dtype=np.float64)
    n0 = max(int(baseline_fraction * d.size), 10)
    base = float(np.median(d[:n0]))
    sigma = 1.4826 * float(np.median(np.abs(d[:n0] - base)))
    delta = float(adhesion_deflection)
    if not delta > 0:
        return None
    w = max(int(np.ceil((20.0 * sigma / delta) ** 2)), SNAP_MIN_WINDOW) | 1
    if w > SNAP_MAX_WINDOW or 4 * w > d.size:
        return None
    smooth = np.convolve(d - base, np.ones(w) / w, mode="same")
    below = smooth < -SNAP_THRESHOLD * delta
    persist = np.convolve(below.astype(float), np.ones(w) / w, mode="full")[w - 1:]
    ok = np.flatnonzero(below & (persist > 0.8))
    ok = ok[(ok >= n0 // 2 + w) & (ok < d.size - w)]
    if ok.size == 0:
        return None
    # a centred average of a step crosses SNAP_THRESHOLD of it (1/2 - SNAP_THRESHOLD) w early
    i = min(int(ok[0]) + int(round((0.5 - SNAP_THRESHOLD) * w)), d.size - 1)
    step = float(np.median(np.abs(np.diff(z[max(i - 50, 1):i + 1]))))
    # the crossing's timing error: smoothed noise over the smoothed step's slope
    return float(z[i]), max(2.0, w / 10.0) * step + 1e-13


#: Longest moving average `snap_in_contact` uses (samples).
SNAP_MAX_WINDOW = 401
#: Shortest one (samples): averages over the ringing of a ~10-15 kHz lever at 50 kS/s.
SNAP_MIN_WINDOW = 15
#: Fraction of the drop at which `snap_in_contact` places the touch.
SNAP_THRESHOLD = 0.25
#: The lever's first swing at the touch reaches at least this fraction of F_ad / k ...
SNAP_SWING = 0.6
#: ... and this many free-noise sigmas (thermal noise alone stays above it).
SNAP_SWING_SIGMAS = 6.0
#: Samples after a candidate touch over which the deflection must keep swinging below.
SNAP_SWING_WINDOW = 100

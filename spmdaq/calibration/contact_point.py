"""Contact point of a force curve: baseline + onset fit, its uncertainty, and the snap-in
detector for adhesive samples.

Pure functions over numpy arrays, no I/O, SI units. `contact_point` fits the baseline and
an onset model (Hertz ``d = a (z - z_c - d)^(3/2)``, power law with a fitted exponent,
linear ``d = s (z - z_c)``, or "auto": the better of linear and Hertz) and profiles the
misfit over ``z_c``; `contact_point_std` is its standard uncertainty; `snap_in_contact`
finds the contact of a DMT snap-in.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from spmdaq.optimize import minimize_scalar_bounded, nelder_mead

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


GRID_CHUNK = 64  # contact positions per batch of `_onset_rss_grid` (memory: chunk x points)


def _onset_rss_at(base: np.ndarray, d: np.ndarray, zc: float, n: float,
                  step: bool = False) -> float:
    """`_onset_rss_grid`'s RSS at one contact z (m), base = z - d (corrected) or z: the same
    normal equations and the same choice between the stepped and the plain fit, ~3x cheaper
    than `_onset_rss`'s lstsq (the refinements' objective: ~900 evaluations per analysis)."""
    x = base - zc
    inside = x > 0
    g = np.where(inside, np.abs(x) ** n, 0.0)
    gg, gd = float(g @ g), float(g @ d)
    a = gd / gg if gg > 0 else 0.0
    r = d - a * g
    rss = float(r @ r)
    if step:
        ss, gs, sd = float(np.count_nonzero(inside)), float(g.sum()), float(d[inside].sum())
        det = gg * ss - gs * gs
        half = 0.5 * (gg + ss)
        lam1 = half + np.sqrt(max(half * half - det, 0.0))
        lam2 = det / lam1 if lam1 > 0 else 0.0
        if lam2 > (np.finfo(float).eps * max(x.size, 2)) ** 2 * lam1:
            a2, c2 = (gd * ss - gs * sd) / det, (gs * gd - gg * sd) / det
            if a2 > 0 and c2 > 0:
                r2 = d - a2 * g + c2 * inside
                rss = float(r2 @ r2)
    return rss


def _onset_rss_grid(z: np.ndarray, d: np.ndarray, zcs: np.ndarray, n: float,
                    corrected: bool, step: bool = False) -> np.ndarray:
    """`_onset_rss`'s RSS at every contact z of zcs (m) at once: the same model and the same
    choice between the stepped and the plain fit, the 2-column least squares by its normal
    equations; equal to the per-point RSS to rounding (used for the grid profiles, whose
    minimum the per-point function then refines)."""
    zcs = np.asarray(zcs, dtype=np.float64)
    out = np.empty(zcs.size)
    base = z - d if corrected else z
    for i0 in range(0, zcs.size, GRID_CHUNK):
        x = base[None, :] - zcs[i0:i0 + GRID_CHUNK, None]
        inside = x > 0
        g = np.where(inside, np.abs(x) ** n, 0.0)
        gg = np.einsum("ij,ij->i", g, g)
        gd = g @ d
        with np.errstate(divide="ignore", invalid="ignore"):
            a = np.where(gg > 0, gd / gg, 0.0)
        r = d[None, :] - a[:, None] * g
        rss = np.einsum("ij,ij->i", r, r)
        if step:
            s = inside.astype(np.float64)
            ss, gs, sd = s.sum(axis=1), np.einsum("ij,ij->i", g, s), s @ d
            # lstsq of the columns (g, -s) as numpy's (rcond=None): singular values below
            # eps max(M, 2) of the largest are dropped. The Gram matrix [gg, -gs; -gs, ss]
            # gives them; where one is dropped, lstsq's minimum-norm solution is along the
            # leading eigenvector (-gs, lam1 - gg), whose components have opposite signs
            # (gs >= 0, lam1 >= gg): never a > 0 and c > 0, so the plain fit, as here.
            det = gg * ss - gs * gs
            half = 0.5 * (gg + ss)
            lam1 = half + np.sqrt(np.maximum(half * half - det, 0.0))
            with np.errstate(divide="ignore", invalid="ignore"):
                lam2 = np.where(lam1 > 0, det / lam1, 0.0)
                full = lam2 > (np.finfo(float).eps * max(x.shape[1], 2)) ** 2 * lam1
                a2 = (gd * ss - gs * sd) / det
                c2 = (gs * gd - gg * sd) / det
            ok = full & (a2 > 0) & (c2 > 0)
            if np.any(ok):
                r2 = d[None, :] - a2[:, None] * g + c2[:, None] * s
                rss = np.where(ok, np.einsum("ij,ij->i", r2, r2), rss)
        out[i0:i0 + GRID_CHUNK] = rss
    return out


def _fit_onset(z: np.ndarray, d: np.ndarray, exponent: float | None, corrected: bool,
               zc_lo: float, zc_hi: float,
               snap_step: bool = False) -> tuple[float, float, float, float]:
    """(contact z, exponent, coefficient, rss): a grid profile of the RSS over contact z
    (and exponent when None), then a bounded refinement."""
    grid = np.linspace(zc_lo, zc_hi, PROFILE_GRID)
    step = grid[1] - grid[0]
    if exponent is not None:
        rss = _onset_rss_grid(z, d, grid, exponent, corrected, snap_step)
        i = int(np.argmin(rss))
        lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, PROFILE_GRID - 1)]
        base = z - d if corrected else z
        opt = minimize_scalar_bounded(
            lambda q: _onset_rss_at(base, d, q, exponent, snap_step), (lo, hi),
            xatol=1e-6 * step)
        zc = float(opt.x) if opt.fun <= rss[i] else float(grid[i])
        r, a = _onset_rss(z, d, zc, exponent, corrected, snap_step)
        return zc, float(exponent), a, r
    coarse = grid[::8]
    best = (np.inf, 0.0, 0.0)
    for n in np.arange(POWER_EXPONENT_BOUNDS[0], POWER_EXPONENT_BOUNDS[1] + 1e-9, 0.1):
        rss = _onset_rss_grid(z, d, coarse, n, corrected, snap_step)
        i = int(np.argmin(rss))
        if rss[i] < best[0]:
            best = (float(rss[i]), float(coarse[i]), n)
    span = zc_hi - zc_lo

    base = z - d if corrected else z

    def cost(p: np.ndarray) -> float:
        return _onset_rss_at(base, d, zc_lo + p[0] * span, p[1], snap_step)

    opt = nelder_mead(cost, [(best[1] - zc_lo) / span, best[2]],
                      bounds=[(0.0, 1.0), POWER_EXPONENT_BOUNDS], xatol=1e-7,
                      fatol=1e-9 * best[0], maxiter=2000)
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


# --------------------------------------------------------------------------------------------
# Tip-sample drift between a force curve and the data it serves

#: Share of the interpolated shift taken as the standard uncertainty of the drift's
#: non-linearity between the two curves (a drift that changes rate, docs/analysis.md).
DRIFT_NONLINEARITY_SHARE = 0.1


def drift_interpolated_contact(before: tuple[float, float, float],
                               after: tuple[float, float, float],
                               at: float) -> tuple[float, float]:
    """Contact z (m) at sample counter `at`, linear in time between two force curves.

    The tip-sample distance drifts (thermal expansion of the head and the sample: ~0.05
    nm/s in a closed hood), so a contact point from a force curve minutes before the data
    is off by the drift since. before, after: (sample counter, contact z in m, its standard
    uncertainty in m) of the curve taken before and after the data; at: sample counter of
    the data's middle. Returns (contact z, standard uncertainty): the two fits' stds
    weighted as the interpolation weights them, plus `DRIFT_NONLINEARITY_SHARE` of the
    shift from the nearer curve (the drift's departure from a constant rate, type B). With
    an unknown time (a counter < 0) or both curves at the same time: the curve after,
    its std grown by that share of the whole difference.
    """
    (t_b, z_b, s_b), (t_a, z_a, s_a) = before, after
    for name, v in (("contact z", z_b), ("contact z", z_a), ("std", s_b), ("std", s_a)):
        if not np.isfinite(v):
            raise ValueError(f"the {name} of a force curve is not finite: {v!r}")
    if min(t_b, t_a, at) < 0 or t_a <= t_b:
        return float(z_a), float(np.hypot(s_a, DRIFT_NONLINEARITY_SHARE * (z_a - z_b)))
    w = min(max((float(at) - t_b) / (t_a - t_b), 0.0), 1.0)  # the after-curve's weight
    z = (1.0 - w) * z_b + w * z_a
    shift = min(w, 1.0 - w) * abs(z_a - z_b)
    return float(z), float(np.sqrt(((1.0 - w) * s_b) ** 2 + (w * s_a) ** 2
                                   + (DRIFT_NONLINEARITY_SHARE * shift) ** 2))

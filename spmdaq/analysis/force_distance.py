"""Force-distance curves: tip position, baseline (offset, tilt), contact point, and the fit
of the approach with a tip's elastic law, E with its standard uncertainty, adhesion.

Pure numerics over numpy arrays, SI units (N, m, Pa); no I/O. The laws are the registered
tip shapes of `spmdaq.contact` (P = E / (1 - nu^2) * f(delta), delta = contact_point - z
the indentation in vertical tip position z). The defaults reproduce JPK Data Processing's
"Hertz/Sneddon" fit with "Vertical Tip Position" and "Switchable Baseline Operation"
(docs/formats.md):

1. vertical tip position z = height + F / k (the cantilever base height minus its bending
   toward the sample; F > 0 repulsive, z decreasing into the sample);
2. baseline: the approach's force before the first contact estimate (the first point that
   exceeds the mean of the first 10 % of the approach by twice their largest deviation) is
   averaged and subtracted ("offset"), or fitted as a line in z and subtracted
   ("offset_tilt");
3. fit window ("auto"): the last 3 (n - i_c) approach points, i_c the contact estimate;
   or an indentation depth from the fitted contact point (two passes), or a force window;
4. least squares of F = E / (1 - nu^2) f(cp - z) (+ b if the baseline is fitted) in E and
   the contact point cp: E (and b) are linear for a given cp, so cp is found by a grid
   search and a bounded Brent refinement of the profiled misfit; the covariance is
   s^2 (J^T J)^-1 at the optimum.

The standard uncertainty of E adds in quadrature the fit's and those of the calibration
chain and the tip (each propagated by refitting the curve with the input at 1 + u):
spring constant (F scales, F / k does not), deflection sensitivity (F and z change),
tip radius or half-angle, and Poisson's ratio (E ~ 1 - nu^2).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from spmdaq.contact.geometry import geometry_function, tip_shape

__all__ = ["BASELINES", "RANGE_KINDS", "CurveFit", "FitSettings", "adhesion_force",
           "baseline_contact_index", "correct_baseline", "fit_curve", "fit_elastic",
           "tip_position"]

BASELINES = ("offset", "offset_tilt", "fit")
RANGE_KINDS = ("auto", "indentation", "force")


def tip_position(height: ArrayLike, force: ArrayLike, spring_constant: float) -> NDArray:
    """Vertical tip position z = height + F / k (m): height in m, F in N, k in N/m."""
    k = float(spring_constant)
    if not np.isfinite(k) or k <= 0:
        raise ValueError(f"spring constant must be > 0 N/m, got {spring_constant!r}")
    return np.asarray(height, dtype=float) + np.asarray(force, dtype=float) / k


def baseline_contact_index(force: ArrayLike) -> int | None:
    """First index of the approach force (N) that exceeds the mean of its first 10 % by twice
    their largest absolute deviation; only the points up to the force maximum are searched.
    None if no point does (no contact) or the curve is too short."""
    f = np.asarray(force, dtype=float)
    if f.size < 20:
        return None
    f = f[: int(np.argmax(f))]
    base = f[: int(f.size * 0.1)]
    if base.size < 2:
        return None
    mean = float(np.mean(base))
    threshold = 2.0 * float(np.max(np.abs(base - mean)))
    above = (f - mean) > threshold
    i = int(np.argmax(above)) if above.size else 0
    return i if above.size and above[i] else None


def correct_baseline(z: NDArray, force: NDArray, contact_index: int, mode: str = "offset"
                     ) -> tuple[NDArray, float, float]:
    """Force (N) with the baseline of the approach points before `contact_index` removed:
    "offset" subtracts their mean; "offset_tilt" a straight line in z fitted to them (the
    tilt from hydrodynamic drag or optical interference), applied to the whole curve.
    Returns (corrected force, offset N, tilt N/m)."""
    n = max(int(contact_index), 1)
    if mode == "offset_tilt" and n >= 3 and np.ptp(z[:n]) > 0:
        tilt, offset = np.polyfit(z[:n], force[:n], 1)
        return force - (offset + tilt * z), float(offset + tilt * z[0]), float(tilt)
    offset = float(np.mean(force[:n]))
    return force - offset, offset, 0.0


def adhesion_force(force_retract: ArrayLike, baseline_fraction: float = 0.1) -> float:
    """Pull-off force (N, >= 0): the retract's far-end baseline (median of its last
    `baseline_fraction`, the tip free) minus the retract's minimum. NaN if empty."""
    f = np.asarray(force_retract, dtype=float)
    f = f[np.isfinite(f)]
    if f.size < 5:
        return float("nan")
    tail = f[-max(int(f.size * baseline_fraction), 2):]
    return float(max(np.median(tail) - np.min(f), 0.0))


@dataclass(frozen=True)
class FitSettings:
    """How a curve is fitted. Geometry: tip_shape (a key of spmdaq.contact.TIP_SHAPES),
    tip_radius (m), tip_half_angle_deg (deg, a pyramid's to its face), poisson. baseline: one
    of BASELINES ("fit" adds a free force offset to the fit). range_kind "auto" | "indentation"
    (range_max: depth in m from the contact point) | "force" (range_max: upper force in N).
    Relative standard uncertainties (0 = unknown/not counted): spring_constant_uncertainty,
    invols_uncertainty, tip_radius_uncertainty, tip_half_angle_uncertainty; poisson_std is
    absolute."""

    tip_shape: str = "paraboloid"
    tip_radius: float = 40e-9
    tip_half_angle_deg: float = 20.0
    poisson: float = 0.5
    baseline: str = "offset"
    range_kind: str = "auto"
    range_max: float = float("nan")
    spring_constant_uncertainty: float = 0.0
    invols_uncertainty: float = 0.0
    tip_radius_uncertainty: float = 0.0
    tip_half_angle_uncertainty: float = 0.0
    poisson_std: float = 0.0

    def validate(self) -> None:
        """ValueError naming the first bad setting."""
        spec = tip_shape(self.tip_shape)
        geometry_function(self.tip_shape, tip_radius=self.tip_radius,
                          tip_half_angle_deg=self.tip_half_angle_deg)
        if "tip_half_angle_deg" in spec.params and not 0 < self.tip_half_angle_deg < 90:
            raise ValueError(f"tip half angle must be in (0, 90) deg, got "
                             f"{self.tip_half_angle_deg!r}")
        if not -1.0 < self.poisson <= 0.5:
            raise ValueError(f"poisson must be in (-1, 0.5], got {self.poisson!r}")
        if self.baseline not in BASELINES:
            raise ValueError(f"baseline must be one of {BASELINES}, got {self.baseline!r}")
        if self.range_kind not in RANGE_KINDS:
            raise ValueError(f"fit range must be one of {RANGE_KINDS}, got {self.range_kind!r}")
        if self.range_kind != "auto" and not (np.isfinite(self.range_max)
                                              and self.range_max > 0):
            raise ValueError(f"fit range {self.range_kind!r} needs a value > 0, got "
                             f"{self.range_max!r}")
        for name in ("spring_constant_uncertainty", "invols_uncertainty",
                     "tip_radius_uncertainty", "tip_half_angle_uncertainty", "poisson_std"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be >= 0, got {v!r}")


@dataclass
class CurveFit:
    """Result of `fit_curve`. status "ok" or why not (then the numbers are NaN).

    youngs_modulus, youngs_modulus_std (Pa); contact_point (m, vertical tip position);
    fit_residual: rms misfit / force span of the window; r_squared; adhesion_force (N);
    baseline_offset (N), baseline_tilt (N/m); fit_baseline (N, "fit" only); window: the
    approach indices fitted [start, stop); budget: relative std of E per source; z, force:
    the corrected approach (m, N) and fit: the model over the window (N)."""

    status: str
    tip_shape: str
    youngs_modulus: float = float("nan")
    youngs_modulus_std: float = float("nan")
    contact_point: float = float("nan")
    contact_point_std: float = float("nan")
    fit_residual: float = float("nan")
    r_squared: float = float("nan")
    adhesion_force: float = float("nan")
    baseline_offset: float = float("nan")
    baseline_tilt: float = float("nan")
    fit_baseline: float = 0.0
    max_indentation: float = float("nan")
    window: tuple[int, int] = (0, 0)
    budget: dict = field(default_factory=dict)
    z: NDArray | None = None
    force: NDArray | None = None
    fit: NDArray | None = None

    def summary(self) -> dict:
        """The JSON entry (`curves[i]` of `spmdaq analyze --json`), SI units."""
        def num(v):
            return None if v is None or not np.isfinite(v) else float(v)

        return {"status": self.status, "tip_shape": self.tip_shape,
                "youngs_modulus": num(self.youngs_modulus),
                "youngs_modulus_std": num(self.youngs_modulus_std),
                "contact_point": num(self.contact_point),
                "contact_point_std": num(self.contact_point_std),
                "fit_residual": num(self.fit_residual), "r_squared": num(self.r_squared),
                "adhesion_force": num(self.adhesion_force),
                "baseline_offset": num(self.baseline_offset),
                "baseline_tilt": num(self.baseline_tilt),
                "max_indentation": num(self.max_indentation),
                "fit_window": [int(self.window[0]), int(self.window[1])],
                "uncertainty_budget": {k: num(v) for k, v in self.budget.items()}}


def _design(z: NDArray, cp: float, geom, with_baseline: bool) -> NDArray:
    g = geom(cp - z)
    return np.column_stack([g, np.ones_like(g)]) if with_baseline else g[:, None]


def _profile_many(z: NDArray, f: NDArray, cps: NDArray, geom, with_baseline: bool) -> NDArray:
    """Misfit sum of squares (N^2) at each contact point in `cps`, with C (and b) at their
    least-squares values for that cp (closed form); inf where no point is in contact."""
    out = np.empty(cps.size)
    yy = f - f.mean() if with_baseline else f
    syy = float(yy @ yy)
    step = max(1, 2_000_000 // max(z.size, 1))
    for i in range(0, cps.size, step):
        g = geom(cps[i:i + step, None] - z[None, :])
        if with_baseline:
            g = g - g.mean(axis=1, keepdims=True)
        sgg = np.einsum("ij,ij->i", g, g)
        sgy = np.einsum("ij,j->i", g, yy)  # not BLAS: its threads stall on a busy machine
        with np.errstate(divide="ignore", invalid="ignore"):
            out[i:i + step] = np.where(sgg > 0, syy - sgy * sgy / sgg, np.inf)
    return out


def _profile(z, f, cp, geom, with_baseline):
    a = _design(z, cp, geom, with_baseline)
    if not np.any(a[:, 0] > 0):
        return np.inf, None
    scale = np.max(np.abs(a), axis=0)
    scale[scale == 0] = 1.0
    coef, *_ = np.linalg.lstsq(a / scale, f, rcond=None)  # columns of ~1e-14 m^2 and 1
    coef = coef / scale
    r = f - a @ coef
    return float(r @ r), coef


def fit_elastic(z: ArrayLike, force: ArrayLike, geom, *, cp_guess: float | None = None,
                with_baseline: bool = False) -> tuple[float, float, float, float, float]:
    """Least squares of F = C f(cp - z) (+ b) over the points (z m, F N): geom is f (m ->
    m^2). Returns (C N/m^2, C_std, cp m, cp_std, b N); C = E / (1 - nu^2). The contact
    point is searched over the window and up to half its span above it (cp_guess is added
    to the candidates). ValueError if the window has no contact."""
    z = np.asarray(z, dtype=float)
    f = np.asarray(force, dtype=float)
    lo, hi = float(np.min(z)), float(np.max(z))
    span = hi - lo
    if not span > 0 or z.size < 4:
        raise ValueError("fit window too short")
    # candidate contact points follow the data's density (at least 3 points in contact),
    # and extend above the window (a window wholly in contact)
    zs = np.sort(z)
    inside = np.quantile(zs[2:], np.linspace(0.0, 1.0, 121))
    extra = [] if cp_guess is None or not np.isfinite(cp_guess) else [float(cp_guess)]
    grid = np.unique(np.concatenate([inside, hi + np.linspace(0.0, 0.5, 41)[1:] * span,
                                     extra]))
    # the coarse search on at most ~1500 of the points (every k-th); the refinement on all
    stride = max(1, z.size // 1500)
    ssr = _profile_many(z[::stride], f[::stride], grid, geom, with_baseline)
    if not np.any(np.isfinite(ssr)):
        raise ValueError("no contact in the fit window")
    i = int(np.argmin(ssr))
    a_, b_ = grid[max(i - 1, 0)], grid[min(i + 1, grid.size - 1)]
    cp = float(grid[i])
    if b_ > a_:
        from scipy.optimize import minimize_scalar  # lazily (~0.2 s)
        res = minimize_scalar(
            lambda c: float(_profile_many(z, f, np.array([c]), geom, with_baseline)[0]),
            bounds=(a_, b_), method="bounded", options={"xatol": 1e-9 * span + 1e-15})
        s_grid = float(_profile_many(z, f, np.array([cp]), geom, with_baseline)[0])
        if res.fun <= s_grid:
            cp = float(res.x)
    s, coef = _profile(z, f, cp, geom, with_baseline)
    if coef is None or not coef[0] > 0:
        raise ValueError("the fit found no repulsive contact")
    c = float(coef[0])
    b = float(coef[1]) if with_baseline else 0.0
    # covariance of (C, cp[, b]) from the Jacobian of the model at the optimum
    dcp = 1e-6 * span
    dgd = (geom(cp + dcp - z) - geom(cp - dcp - z)) / (2 * dcp)
    cols = [geom(cp - z), c * dgd] + ([np.ones_like(z)] if with_baseline else [])
    jac = np.column_stack(cols)
    dof = max(z.size - jac.shape[1], 1)
    try:
        cov = np.linalg.inv(jac.T @ jac) * (s / dof)
        c_std, cp_std = float(np.sqrt(cov[0, 0])), float(np.sqrt(cov[1, 1]))
    except np.linalg.LinAlgError:
        c_std = cp_std = float("nan")
    return c, c_std, cp, cp_std, b


def _window(z: NDArray, f: NDArray, start: int, settings: FitSettings, cp: float) -> NDArray:
    """Indices of the approach fitted in the range options, given the contact point cp."""
    idx = np.arange(start, z.size)
    if settings.range_kind == "indentation":
        idx = idx[(cp - z[idx]) <= settings.range_max]
    elif settings.range_kind == "force":
        idx = idx[f[idx] <= settings.range_max]
    return idx


def _fit_once(z_all: NDArray, f_all: NDArray, retract_f: NDArray | None,
              settings: FitSettings) -> CurveFit:
    ic = baseline_contact_index(f_all)
    shape = settings.tip_shape
    if ic is None:
        return CurveFit(status="no contact found in the approach", tip_shape=shape)
    fb, offset, tilt = correct_baseline(z_all, f_all, ic, "offset_tilt"
                                        if settings.baseline == "offset_tilt" else "offset")
    # the contact estimate again on the corrected force, as the vendor's fit does
    ic2 = baseline_contact_index(fb)
    if ic2 is None:
        return CurveFit(status="no contact found in the approach", tip_shape=shape)
    n = z_all.size
    start = max(n - 3 * (n - ic2), 0)
    geom = geometry_function(shape, tip_radius=settings.tip_radius,
                             tip_half_angle_deg=settings.tip_half_angle_deg)
    with_b = settings.baseline == "fit"
    cp = float(z_all[ic2])
    idx = np.arange(start, n)
    passes = 1 if settings.range_kind == "auto" else 6
    try:
        for _ in range(passes):
            if idx.size < 8:
                return CurveFit(status="fewer than 8 points in the fit range", tip_shape=shape)
            c, c_std, cp_new, cp_std, b = fit_elastic(z_all[idx], fb[idx], geom, cp_guess=cp,
                                                      with_baseline=with_b)
            new_idx = _window(z_all, fb, start, settings, cp_new)
            done = np.array_equal(new_idx, idx) and abs(cp_new - cp) < 1e-12
            cp = cp_new
            if done or settings.range_kind == "auto":
                break
            idx = new_idx
    except ValueError as exc:
        return CurveFit(status=str(exc), tip_shape=shape)
    k = 1.0 - settings.poisson ** 2
    model = c * geom(cp - z_all[idx]) + b
    resid = fb[idx] - model
    span = float(np.ptp(model)) or float("nan")
    ss_tot = float(np.sum((fb[idx] - np.mean(fb[idx])) ** 2))
    r2 = 1.0 - float(resid @ resid) / ss_tot if ss_tot > 0 else np.nan
    if not r2 > 0:  # the law explains no more than a constant force: no indentation seen
        return CurveFit(status=f"no indentation in the fit range (R^2 = {r2:.2f})",
                        tip_shape=shape)
    return CurveFit(status="ok", tip_shape=shape, youngs_modulus=c * k,
                    youngs_modulus_std=c_std * k, contact_point=cp, contact_point_std=cp_std,
                    fit_residual=float(np.sqrt(np.mean(resid ** 2))) / span,
                    r_squared=r2,
                    adhesion_force=adhesion_force(retract_f - offset)
                    if retract_f is not None else float("nan"),
                    baseline_offset=offset, baseline_tilt=tilt, fit_baseline=b,
                    max_indentation=float(np.max(cp - z_all[idx])),
                    window=(int(idx[0]), int(idx[-1]) + 1),
                    z=z_all, force=fb, fit=model)


def fit_curve(height: ArrayLike, force: ArrayLike, spring_constant: float,
              settings: FitSettings, *, retract_height: ArrayLike | None = None,
              retract_force: ArrayLike | None = None) -> CurveFit:
    """Fit one force-distance curve: the approach (height m, force N, in time order), the
    spring constant (N/m), the settings; the retract (optional) gives the adhesion. Never
    raises on bad data: a CurveFit with status != "ok" says why."""
    settings.validate()
    h = np.asarray(height, dtype=float)
    f = np.asarray(force, dtype=float)
    if h.shape != f.shape or h.ndim != 1:
        return CurveFit(status="height and force differ in shape", tip_shape=settings.tip_shape)
    good = np.isfinite(h) & np.isfinite(f)
    if good.sum() < 20:
        return CurveFit(status="fewer than 20 valid approach points",
                        tip_shape=settings.tip_shape)
    h, f = h[good], f[good]
    rf = None if retract_force is None else np.asarray(retract_force, dtype=float)

    def run(k_scale=1.0, s_scale=1.0, st=settings):
        # k -> k (1+u): F scales, F/k does not; invols -> S (1+u): F and the deflection scale
        ff = f * k_scale * s_scale
        zz = h + f / spring_constant * s_scale
        rr = None if rf is None else rf * k_scale * s_scale
        return _fit_once(zz, ff, rr, st)

    best = run()
    if best.status != "ok":
        return best
    e = best.youngs_modulus
    budget = {"fit": best.youngs_modulus_std / e}
    spec = tip_shape(settings.tip_shape)
    perturb = []
    if settings.spring_constant_uncertainty > 0:
        perturb.append(("spring_constant", dict(k_scale=1 + settings.spring_constant_uncertainty)))
    if settings.invols_uncertainty > 0:
        perturb.append(("invols", dict(s_scale=1 + settings.invols_uncertainty)))
    if settings.tip_radius_uncertainty > 0 and "tip_radius" in spec.params:
        perturb.append(("tip_radius", dict(st=replace(
            settings, tip_radius=settings.tip_radius * (1 + settings.tip_radius_uncertainty)))))
    if settings.tip_half_angle_uncertainty > 0 and "tip_half_angle_deg" in spec.params:
        perturb.append(("tip_half_angle", dict(st=replace(
            settings, tip_half_angle_deg=settings.tip_half_angle_deg
            * (1 + settings.tip_half_angle_uncertainty)))))
    for name, kw in perturb:
        other = run(**kw)
        budget[name] = abs(other.youngs_modulus - e) / e if other.status == "ok" else np.nan
    if settings.poisson_std > 0:
        nu = settings.poisson
        budget["poisson"] = 2 * nu * settings.poisson_std / (1 - nu * nu)
    rel = float(np.sqrt(np.nansum(np.square(list(budget.values())))))
    best.budget = budget
    best.youngs_modulus_std = rel * e
    return best

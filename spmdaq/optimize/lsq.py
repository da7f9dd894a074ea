"""Least squares: `least_squares`, scipy's trust-region reflective algorithm step for step, and
`nnls`, non-negative linear least squares (see the package docstring)."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["LeastSquaresResult", "least_squares", "nnls"]

_EPS = float(np.finfo(float).eps)


def _norm(v: NDArray, ord: float | None = None) -> float:
    """np.linalg.norm of a real 1-D array (2-norm: sqrt(v . v); ord=inf: max |v|), to the
    bit, without its dispatch (~16 calls per iteration)."""
    if ord is None:
        return math.sqrt(float(v.dot(v)))
    return float(np.max(np.abs(v)))


@dataclass
class LeastSquaresResult:
    """x: the solution; cost: 0.5 |r(x)|^2; fun, jac: r and its Jacobian there; nfev, njev:
    evaluations of r (finite-difference ones not counted) and of the Jacobian; status: 0 the
    evaluation budget ran out, 1 gtol, 2 ftol, 3 xtol, 4 ftol and xtol (scipy's codes)."""

    x: NDArray
    cost: float
    fun: NDArray
    jac: NDArray
    nfev: int
    njev: int
    status: int

    @property
    def success(self) -> bool:
        return self.status > 0


# ------------------------------------------------------------------------------------------
# least squares: trust-region reflective

def _strictly_feasible(x: NDArray, lb: NDArray, ub: NDArray, rstep: float) -> NDArray:
    if rstep == 0 and not (np.any(x <= lb) or np.any(x >= ub)):
        return x.copy()  # strictly inside already: what the general path returns
    x_new = x.copy()
    if rstep == 0:
        lower, upper = x <= lb, x >= ub
    else:
        lower_dist, upper_dist = x - lb, ub - x
        with np.errstate(invalid="ignore"):
            lower = np.isfinite(lb) & (lower_dist <= np.minimum(
                upper_dist, rstep * np.maximum(1, np.abs(lb))))
            upper = np.isfinite(ub) & (upper_dist <= np.minimum(
                lower_dist, rstep * np.maximum(1, np.abs(ub))))
    if rstep == 0:
        x_new[lower] = np.nextafter(lb[lower], ub[lower])
        x_new[upper] = np.nextafter(ub[upper], lb[upper])
    else:
        x_new[lower] = lb[lower] + rstep * np.maximum(1, np.abs(lb[lower]))
        x_new[upper] = ub[upper] - rstep * np.maximum(1, np.abs(ub[upper]))
    tight = (x_new < lb) | (x_new > ub)
    x_new[tight] = 0.5 * (lb[tight] + ub[tight])
    return x_new


def _step_to_bound(x: NDArray, s: NDArray, lb: NDArray, ub: NDArray) -> tuple[float, NDArray]:
    nz = np.nonzero(s)
    steps = np.full_like(x, np.inf)
    with np.errstate(over="ignore"):
        steps[nz] = np.maximum((lb - x)[nz] / s[nz], (ub - x)[nz] / s[nz])
    smallest = float(np.min(steps))
    return smallest, np.equal(steps, smallest) * np.sign(s).astype(int)


def _quadratic(jh: NDArray, gh: NDArray, s: NDArray, diag: NDArray) -> float:
    js = jh.dot(s)
    return 0.5 * (np.dot(js, js) + np.dot(s * diag, s)) + np.dot(s, gh)


def _quadratic_1d(jh, gh, s, diag, s0=None):
    v = jh.dot(s)
    a = 0.5 * (np.dot(v, v) + np.dot(s * diag, s))
    b = np.dot(gh, s)
    if s0 is None:
        return a, b, 0.0
    u = jh.dot(s0)
    b += np.dot(u, v)
    c = 0.5 * np.dot(u, u) + np.dot(gh, s0)
    b += np.dot(s0 * diag, s)
    c += 0.5 * np.dot(s0 * diag, s0)
    return a, b, c


def _minimize_1d(a: float, b: float, lo: float, hi: float, c: float = 0.0):
    t = [lo, hi]
    if a != 0:
        extremum = -0.5 * b / a
        if lo < extremum < hi:
            t.append(extremum)
    t = np.asarray(t)
    y = t * (a * t + b) + c
    i = int(np.argmin(y))
    return float(t[i]), float(y[i])


def _intersect_trust_region(x: NDArray, s: NDArray, radius: float) -> tuple[float, float]:
    a = np.dot(s, s)
    b = np.dot(x, s)
    c = np.dot(x, x) - radius**2
    d = np.sqrt(b * b - a * c)
    q = -(b + np.copysign(d, b))
    t1, t2 = q / a, c / q
    return (t1, t2) if t1 < t2 else (t2, t1)


def _trust_region_step(n: int, m: int, uf: NDArray, s: NDArray, v: NDArray, radius: float,
                       alpha: float) -> tuple[NDArray, float]:
    """The step of norm <= radius minimising |J p + f| (J = U S V^T, uf = U^T f), and the
    Levenberg-Marquardt parameter it needed (Moré's iteration, rtol 0.01, 10 steps)."""
    suf = s * uf
    full_rank = m >= n and s[-1] > _EPS * m * s[0]
    if full_rank:
        p = -v.dot(uf / s)
        if _norm(p) <= radius:
            return p, 0.0

    def phi(al):
        denom = s**2 + al
        p_norm = _norm(suf / denom)
        return p_norm - radius, -np.sum(suf**2 / denom**3) / p_norm

    upper = _norm(suf) / radius
    if full_rank:
        f0, d0 = phi(0.0)
        lower = -f0 / d0
    else:
        lower = 0.0
    if not full_rank and alpha == 0:
        alpha = max(0.001 * upper, (lower * upper) ** 0.5)
    for _ in range(10):
        if alpha < lower or alpha > upper:
            alpha = max(0.001 * upper, (lower * upper) ** 0.5)
        f, df = phi(alpha)
        if f < 0:
            upper = alpha
        ratio = f / df
        lower = max(lower, alpha - ratio)
        alpha -= (f + radius) * ratio / radius
        if np.abs(f) < 0.01 * radius:
            break
    p = -v.dot(suf / (s**2 + alpha))
    p *= radius / _norm(p)
    return p, alpha


def _select_step(x, jh, diag_h, gh, p, ph, d, radius, lb, ub, theta):
    """The reflective algorithm's choice among the trust-region step (cut at the bound), its
    reflection off the bound and the scaled anti-gradient: (step, scaled step, predicted
    decrease of the cost)."""
    if np.all((x + p >= lb) & (x + p <= ub)):
        return p, ph, -_quadratic(jh, gh, ph, diag_h)
    p_stride, hits = _step_to_bound(x, p, lb, ub)
    rh = ph.copy()
    rh[hits.astype(bool)] *= -1
    r = d * rh
    p = p * p_stride
    ph = ph * p_stride
    _, to_tr = _intersect_trust_region(ph, rh, radius)
    to_bound, _ = _step_to_bound(x + p, r, lb, ub)
    r_stride = min(to_bound, to_tr)
    if r_stride > 0:
        r_lo = (1 - theta) * p_stride / r_stride
        r_hi = theta * to_bound if r_stride == to_bound else to_tr
    else:
        r_lo, r_hi = 0.0, -1.0
    if r_lo <= r_hi:
        a, b, c = _quadratic_1d(jh, gh, rh, diag_h, s0=ph)
        r_stride, r_value = _minimize_1d(a, b, r_lo, r_hi, c)
        rh = rh * r_stride + ph
        r = rh * d
    else:
        r_value = np.inf
    p = p * theta
    ph = ph * theta
    p_value = _quadratic(jh, gh, ph, diag_h)
    agh = -gh
    ag = d * agh
    to_tr = radius / _norm(agh)
    to_bound, _ = _step_to_bound(x, ag, lb, ub)
    ag_stride = theta * to_bound if to_bound < to_tr else to_tr
    a, b, _ = _quadratic_1d(jh, gh, agh, diag_h)
    ag_stride, ag_value = _minimize_1d(a, b, 0, ag_stride)
    if p_value < r_value and p_value < ag_value:
        return p, ph, -p_value
    if r_value < p_value and r_value < ag_value:
        return r, rh, -r_value
    return ag * ag_stride, agh * ag_stride, -ag_value


def _forward_difference(fun: Callable, x: NDArray, f: NDArray, lb: NDArray, ub: NDArray,
                        rel_step: NDArray | None) -> NDArray:
    """scipy's "2-point" Jacobian: h = rel_step sign(x) |x| (sqrt(eps) sign(x) max(1, |x|)
    without rel_step, or where that step vanishes), flipped or cut to stay in the box."""
    sign = (x >= 0).astype(float) * 2 - 1
    default = np.sqrt(_EPS) * sign * np.maximum(1.0, np.abs(x))
    if rel_step is None:
        h = default
    else:
        h = rel_step * sign * np.abs(x)
        h = np.where((x + h) - x == 0, default, h)
    if not np.all((lb == -np.inf) & (ub == np.inf)):
        lower_dist, upper_dist = x - lb, ub - x
        xh = x + h
        violated = (xh < lb) | (xh > ub)
        fitting = np.abs(h) <= np.maximum(lower_dist, upper_dist)
        h = h.copy()
        h[violated & fitting] *= -1
        forward = (upper_dist >= lower_dist) & ~fitting
        h[forward] = upper_dist[forward]
        backward = (upper_dist < lower_dist) & ~fitting
        h[backward] = -lower_dist[backward]
    jac_t = np.empty((x.size, f.size))
    for i in range(x.size):
        x1 = x.copy()
        x1[i] = x[i] + h[i]
        jac_t[i] = (np.asarray(fun(x1), dtype=float) - f) / ((x[i] + h[i]) - x[i])
    return jac_t.T


def least_squares(fun: Callable[..., ArrayLike], x0: ArrayLike,
                  jac: Callable[..., ArrayLike] | None = None, *,
                  bounds: tuple[ArrayLike, ArrayLike] = (-np.inf, np.inf),
                  xtol: float = 1e-8, ftol: float = 1e-8, gtol: float = 1e-8,
                  max_nfev: int | None = None, diff_step: ArrayLike | None = None,
                  args: Sequence = ()) -> LeastSquaresResult:
    """min 0.5 |fun(x, *args)|^2 over lower <= x <= upper by the trust-region reflective
    algorithm in variables scaled by the Jacobian's column norms (module docstring).

    jac: the Jacobian (m x n) of fun, or None for forward differences with relative steps
    diff_step. Stops (scipy's criteria) when an accepted step lowers the cost by less than
    ftol of it with the model's prediction good, the step is below xtol (xtol + |x|), or the
    scaled gradient's largest component is below gtol; or after max_nfev evaluations (default
    100 n). Raises ValueError for an inconsistent box or a start outside it."""
    x0 = np.atleast_1d(np.asarray(x0, dtype=float)).ravel()
    n = x0.size
    lb, ub = (np.resize(np.asarray(b, dtype=float), n) for b in bounds)
    if np.any(lb >= ub):
        raise ValueError("each lower bound must be below its upper bound")
    if not np.all((x0 >= lb) & (x0 <= ub)):
        raise ValueError("the initial guess is outside the bounds")
    x = _strictly_feasible(x0, lb, ub, 1e-10)
    budget = 100 * n if max_nfev is None else int(max_nfev)
    rel_step = None if diff_step is None else np.resize(np.asarray(diff_step, float), n)

    def evaluate(xv):
        return np.atleast_1d(np.asarray(fun(xv, *args), dtype=float))

    def jacobian(xv, fv):
        if jac is None:
            return _forward_difference(lambda z: fun(z, *args), xv, fv, lb, ub, rel_step)
        return np.asarray(jac(xv, *args), dtype=float)

    f = evaluate(x)
    if not np.all(np.isfinite(f)):
        raise ValueError("the residuals are not finite at the initial point")
    J = jacobian(x, f)
    nfev = njev = 1
    m = f.size
    cost = 0.5 * np.dot(f, f)
    g = J.T.dot(f)
    scale_inv = np.sum(J**2, axis=0) ** 0.5
    scale_inv[scale_inv == 0] = 1
    scale = 1 / scale_inv

    def cl_scaling(xv, gv):
        v, dv = np.ones_like(xv), np.zeros_like(xv)
        mask = (gv < 0) & np.isfinite(ub)
        v[mask], dv[mask] = ub[mask] - xv[mask], -1
        mask = (gv > 0) & np.isfinite(lb)
        v[mask], dv[mask] = xv[mask] - lb[mask], 1
        return v, dv

    v, dv = cl_scaling(x, g)
    v[dv != 0] *= scale_inv[dv != 0]
    radius = _norm(x * scale_inv / v**0.5) or 1.0
    j_aug = np.empty((m + n, n))
    f_aug = np.zeros(m + n)
    alpha = 0.0
    status = None
    while True:
        v, dv = cl_scaling(x, g)
        g_norm = _norm(g * v, ord=np.inf)
        if g_norm < gtol:
            status = 1
        if status is not None or nfev == budget:
            break
        v[dv != 0] *= scale_inv[dv != 0]
        d = v**0.5 * scale
        diag_h = g * dv * scale
        g_h = d * g
        f_aug[:m] = f
        j_aug[:m] = J * d
        j_h = j_aug[:m]
        j_aug[m:] = np.diag(diag_h**0.5)
        u, s, vt = np.linalg.svd(j_aug, full_matrices=False)
        uf = u.T.dot(f_aug)
        theta = max(0.995, 1 - g_norm)
        actual = -1.0
        while actual <= 0 and nfev < budget:
            p_h, alpha = _trust_region_step(n, m, uf, s, vt.T, radius, alpha)
            step, step_h, predicted = _select_step(x, j_h, diag_h, g_h, d * p_h, p_h, d,
                                                   radius, lb, ub, theta)
            x_new = _strictly_feasible(x + step, lb, ub, 0.0)
            f_new = evaluate(x_new)
            nfev += 1
            step_h_norm = _norm(step_h)
            if not np.all(np.isfinite(f_new)):
                radius = 0.25 * step_h_norm
                continue
            cost_new = 0.5 * np.dot(f_new, f_new)
            actual = cost - cost_new
            if predicted > 0:
                ratio = actual / predicted
            elif predicted == actual == 0:
                ratio = 1.0
            else:
                ratio = 0.0
            new_radius = radius
            if ratio < 0.25:
                new_radius = 0.25 * step_h_norm
            elif ratio > 0.75 and step_h_norm > 0.95 * radius:
                new_radius = radius * 2.0
            f_ok = actual < ftol * cost and ratio > 0.25
            x_ok = _norm(step) < xtol * (xtol + _norm(x))
            status = 4 if f_ok and x_ok else 2 if f_ok else 3 if x_ok else None
            if status is not None:
                break
            alpha *= radius / new_radius
            radius = new_radius
        if actual > 0:
            x, f, cost = x_new, f_new, cost_new
            J = jacobian(x, f)
            njev += 1
            g = J.T.dot(f)
            scale_inv = np.maximum(np.sum(J**2, axis=0) ** 0.5, scale_inv)
            scale = 1 / scale_inv
    return LeastSquaresResult(x=x, cost=float(cost), fun=f, jac=J, nfev=nfev, njev=njev,
                              status=0 if status is None else status)


def nnls(a: ArrayLike, b: ArrayLike, *, maxiter: int | None = None) -> tuple[NDArray, float]:
    """(x, |A x - b|) for min |A x - b| subject to x >= 0: Lawson and Hanson's active set,
    its least-squares subproblems solved on the Gram matrix A^T A formed once (Bro and de
    Jong's fast NNLS; a passive set's Gram block is solved directly, by lstsq of A's columns
    only where that block is singular), the residual norm from A x - b itself.
    maxiter: subproblems allowed (default 3 n); RuntimeError past it."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float).ravel()
    if a.ndim != 2 or a.shape[0] != b.size:
        raise ValueError("a must be m x n and b of length m")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise ValueError("a and b must be finite")
    m, n = a.shape
    limit = 3 * n if maxiter is None else int(maxiter)
    gram, atb = a.T @ a, a.T @ b
    x = np.zeros(n)
    passive = np.zeros(n, dtype=bool)
    tol = 10.0 * _EPS * float(np.abs(a).sum(axis=0).max(initial=0.0)) * max(m, n)

    def solve(idx: NDArray) -> NDArray:
        z = np.zeros(n)
        try:
            z[idx] = np.linalg.solve(gram[idx[:, None], idx], atb[idx])
        except np.linalg.LinAlgError:
            z[idx] = np.linalg.lstsq(a[:, idx], b, rcond=None)[0]
        return z

    w = atb.copy()
    it = 0
    while not passive.all():
        cand = np.where(passive, -np.inf, w)
        j = int(cand.argmax())
        if cand[j] <= tol:
            break
        passive[j] = True
        while True:
            it += 1
            if it > limit:
                raise RuntimeError(f"nnls did not converge in {limit} iterations")
            idx = np.flatnonzero(passive)
            z = solve(idx)
            if z[idx].min() > 0:
                x = z
                break
            neg = idx[z[idx] <= 0]
            step = float((x[neg] / (x[neg] - z[neg])).min())
            x = x + step * (z - x)
            passive &= x > tol
            x[~passive] = 0.0
            if not passive.any():
                break
        w = atb - gram @ x
    return x, float(_norm(a @ x - b))

"""Minimisers without derivatives: `minimize_scalar_bounded` (Brent) and `nelder_mead` (the
simplex), scipy's algorithms step for step (see the package docstring)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["MinimizeResult", "minimize_scalar_bounded", "nelder_mead"]


@dataclass
class MinimizeResult:
    """x: the minimiser; fun: the objective there; nfev: evaluations; success: whether the
    tolerance was met within the iteration budget."""

    x: NDArray | float
    fun: float
    nfev: int
    success: bool


def minimize_scalar_bounded(fun: Callable[[float], float], bounds: tuple[float, float], *,
                            xatol: float = 1e-5, maxiter: int = 500) -> MinimizeResult:
    """The minimiser of fun on [lo, hi] (finite) by Brent's method, golden section and
    parabolic steps (Forsythe, Malcolm and Moler's fmin), to within xatol plus sqrt(eps) |x|."""
    lo, hi = float(bounds[0]), float(bounds[1])
    if not (np.isfinite(lo) and np.isfinite(hi)) or lo > hi:
        raise ValueError("bounds must be finite with lo <= hi")
    sqrt_eps = np.sqrt(2.2e-16)
    golden_mean = 0.5 * (3.0 - np.sqrt(5.0))
    a, b = lo, hi
    fulc = a + golden_mean * (b - a)
    nfc, xf = fulc, fulc
    rat = e = 0.0
    x = xf
    fx = fun(x)
    num = 1
    ffulc = fnfc = fx
    xm = 0.5 * (a + b)
    tol1 = sqrt_eps * np.abs(xf) + xatol / 3.0
    tol2 = 2.0 * tol1
    success = True
    while np.abs(xf - xm) > (tol2 - 0.5 * (b - a)):
        golden = True
        if np.abs(e) > tol1:
            golden = False
            r = (xf - nfc) * (fx - ffulc)
            q = (xf - fulc) * (fx - fnfc)
            p = (xf - fulc) * q - (xf - nfc) * r
            q = 2.0 * (q - r)
            if q > 0.0:
                p = -p
            q = np.abs(q)
            r, e = e, rat
            if np.abs(p) < np.abs(0.5 * q * r) and q * (a - xf) < p < q * (b - xf):
                rat = (p + 0.0) / q
                x = xf + rat
                if (x - a) < tol2 or (b - x) < tol2:
                    rat = tol1 * (np.sign(xm - xf) + ((xm - xf) == 0))
            else:
                golden = True
        if golden:
            e = (a - xf) if xf >= xm else (b - xf)
            rat = golden_mean * e
        x = xf + (np.sign(rat) + (rat == 0)) * np.maximum(np.abs(rat), tol1)
        fu = fun(x)
        num += 1
        if fu <= fx:
            if x >= xf:
                a = xf
            else:
                b = xf
            fulc, ffulc = nfc, fnfc
            nfc, fnfc = xf, fx
            xf, fx = x, fu
        else:
            if x < xf:
                a = x
            else:
                b = x
            if fu <= fnfc or nfc == xf:
                fulc, ffulc = nfc, fnfc
                nfc, fnfc = x, fu
            elif fu <= ffulc or fulc == xf or fulc == nfc:
                fulc, ffulc = x, fu
        xm = 0.5 * (a + b)
        tol1 = sqrt_eps * np.abs(xf) + xatol / 3.0
        tol2 = 2.0 * tol1
        if num >= maxiter:
            success = False
            break
    return MinimizeResult(x=xf, fun=fx, nfev=num, success=success and not np.isnan(fx))


def nelder_mead(fun: Callable[[NDArray], float], x0: ArrayLike, *,
                bounds: Sequence[tuple[float, float]] | None = None, xatol: float = 1e-4,
                fatol: float = 1e-4, maxiter: int | None = None) -> MinimizeResult:
    """The Nelder-Mead simplex minimum of fun from x0 (reflection 1, expansion 2, contraction
    and shrink 1/2; the first simplex steps 5 % of each coordinate, 0.00025 where it is 0),
    every point clipped to `bounds` ((lo, hi) per coordinate). Stops when the simplex lies
    within xatol of its best point in every coordinate and its values within fatol of the
    best, or after maxiter iterations (default 200 n)."""
    x0 = np.atleast_1d(np.asarray(x0, dtype=float)).ravel()
    n = x0.size
    if bounds is not None:
        lower, upper = (np.asarray(c, dtype=float) for c in zip(*bounds, strict=True))
        if np.any(lower > upper):
            raise ValueError("a lower bound exceeds its upper bound")
        x0 = np.clip(x0, lower, upper)
    limit = 200 * n if maxiter is None else int(maxiter)
    sim = np.empty((n + 1, n))
    sim[0] = x0
    for k in range(n):
        y = x0.copy()
        y[k] = (1 + 0.05) * y[k] if y[k] != 0 else 0.00025
        sim[k + 1] = y
    if bounds is not None:
        sim = np.where(sim > upper, 2 * upper - sim, sim)
        sim = np.clip(sim, lower, upper)

    def clip(p):
        return np.clip(p, lower, upper) if bounds is not None else p

    fsim = np.array([float(fun(p)) for p in sim])
    nfev = n + 1
    ind = np.argsort(fsim)
    sim, fsim = np.take(sim, ind, 0), np.take(fsim, ind, 0)
    iterations = 1
    while iterations < limit:
        if (np.max(np.ravel(np.abs(sim[1:] - sim[0]))) <= xatol
                and np.max(np.abs(fsim[0] - fsim[1:])) <= fatol):
            break
        xbar = np.add.reduce(sim[:-1], 0) / n
        xr = clip(2 * xbar - sim[-1])
        fxr = float(fun(xr))
        nfev += 1
        shrink = False
        if fxr < fsim[0]:
            xe = clip(3 * xbar - 2 * sim[-1])
            fxe = float(fun(xe))
            nfev += 1
            if fxe < fxr:
                sim[-1], fsim[-1] = xe, fxe
            else:
                sim[-1], fsim[-1] = xr, fxr
        elif fxr < fsim[-2]:
            sim[-1], fsim[-1] = xr, fxr
        elif fxr < fsim[-1]:
            xc = clip(1.5 * xbar - 0.5 * sim[-1])
            fxc = float(fun(xc))
            nfev += 1
            if fxc <= fxr:
                sim[-1], fsim[-1] = xc, fxc
            else:
                shrink = True
        else:
            xcc = clip(0.5 * xbar + 0.5 * sim[-1])
            fxcc = float(fun(xcc))
            nfev += 1
            if fxcc < fsim[-1]:
                sim[-1], fsim[-1] = xcc, fxcc
            else:
                shrink = True
        if shrink:
            for j in range(1, n + 1):
                sim[j] = clip(sim[0] + 0.5 * (sim[j] - sim[0]))
                fsim[j] = float(fun(sim[j]))
                nfev += 1
        iterations += 1
        ind = np.argsort(fsim)
        sim, fsim = np.take(sim, ind, 0), np.take(fsim, ind, 0)
    return MinimizeResult(x=sim[0], fun=float(np.min(fsim)), nfev=nfev,
                          success=iterations < limit)

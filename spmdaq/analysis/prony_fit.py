"""Fit a Prony series to a measured complex compliance spectrum.

Model (spmdaq convention, see :mod:`spmdaq.analysis.prony`)::

    J*(w) = J0 + sum_i Ji (j w tau_i) / (1 + j w tau_i)

Method (nothing about any particular material is assumed):

1. Dense start. On a fixed log-spaced grid of retardation times spanning the band,
   ``tau`` from ``1/(2 pi f_hi)/3`` to ``3/(2 pi f_lo)``, solve a non-negative least-squares problem
   for ``J0 >= 0`` and strengths ``g_k = -J_k >= 0`` (compliance rising with time), with residuals
   relative to ``|J|`` and real and imaginary parts stacked. The same is done for the mirrored
   sign (``J_k >= 0``) so that a series of either sign gets a good start.
2. Reduction to ``n_terms``. Runs of adjacent non-zero grid terms become one term each
   (strength-weighted mean of ``log tau``); then adjacent terms are merged greedily, always
   choosing the merge that raises the NNLS residual least, or the strongest term is split into two
   if there are too few. Amplitudes are re-solved by NNLS for the reduced set of times.
3. Refinement. ``spmdaq.optimize.least_squares`` (scipy's trust-region reflective algorithm
   in Jacobian-scaled variables) over ``(J0, Ji, log tau_i)`` with ``log tau`` bounded to
   ``tau_bounds`` and no sign constraint on ``J0``/``Ji``, using the same relative (optionally
   weighted) residuals. The best of the refined starts is kept.
4. Uncertainties. Covariance ``s^2 (A^T A)^+`` from the residual Jacobian ``A`` at the optimum, with
   ``s^2 = |r|^2 / (2 m - p)``; ``tau_std = tau * std(log tau)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from spmdaq.optimize import least_squares, nnls

from .prony import PronySeries

__all__ = ["PronyFit", "coherence_weights", "default_tau_bounds", "fit_prony"]

GRID_POINTS_PER_DECADE = 10
SPLIT_DECADES = 0.25
#: the refinement's termination (least_squares xtol, ftol, gtol): at 1e-8 the fitted J(t),
#: moduli and tan delta sit within ~1e-4 relative of their 1e-12 values (1e-5 of them at
#: 1e-10; measured on 64 map pixels), a hundred times below their standard uncertainty,
#: with 40 % fewer evaluations (12.6 against 20.8 per refinement)
REFINE_TOL = 1e-8


@dataclass(frozen=True, eq=False)
class PronyFit:
    """Result of :func:`fit_prony`.

    series: fitted series (terms sorted by decreasing tau); J0_std, Ji_std in 1/Pa and tau_std in
    s are 1-sigma standard errors; residual_rms_relative is ``sqrt(mean(|J_fit - J|^2 / |J|^2))``
    over all points (unweighted); n_terms is the number of Prony terms.
    """

    series: PronySeries
    J0_std: float
    Ji_std: np.ndarray
    tau_std: np.ndarray
    residual_rms_relative: float
    n_terms: int
    # False when a refinement (of any start) stopped at its evaluation budget (max_nfev)
    converged: bool = True


def default_tau_bounds(freq_hz: ArrayLike) -> tuple[float, float]:
    """Retardation-time range in s covering the band: ``(1/(2 pi f_hi)/3, 3/(2 pi f_lo))``."""
    f = np.asarray(freq_hz, dtype=float)
    return (1.0 / (2 * np.pi * f.max()) / 3.0, 3.0 / (2 * np.pi * f.min()))


def coherence_weights(coherence: ArrayLike, n_averages: int, *, max_weight: float = 1e6) -> NDArray:
    """Inverse relative variance of an H1 estimate, ``2 n gamma^2 / (1 - gamma^2)``, for use as
    ``weights`` in :func:`fit_prony` (clipped to ``max_weight`` where the coherence is ~1)."""
    gamma2 = np.clip(np.asarray(coherence, dtype=float), 0.0, 1.0)
    with np.errstate(divide="ignore"):
        w = 2.0 * int(n_averages) * gamma2 / (1.0 - gamma2)
    return np.minimum(w, max_weight)


def _basis(omega: NDArray, tau: NDArray) -> NDArray:
    jwt = 1j * omega[:, None] * tau[None, :]
    return jwt / (1.0 + jwt)


def _stack(z: NDArray) -> NDArray:
    return np.concatenate([z.real, z.imag], axis=0)


class _Problem:
    """Relative, weighted residuals of the model against normalised data ``J / scale``."""

    def __init__(self, omega: NDArray, data: NDArray, weights: NDArray) -> None:
        self.omega = omega
        self.scale = float(np.median(np.abs(data)))
        self.data = data / self.scale
        self.row_factor = np.sqrt(weights) / np.abs(self.data)
        self._terms_key: bytes | None = None
        self._terms: tuple = ()

    def _basis_terms(self, log_tau: NDArray) -> tuple[NDArray, NDArray, NDArray]:
        """(jw tau, 1 + jw tau, their ratio) at log_tau: the last point's are kept, since the
        refinement asks for the Jacobian where it has just evaluated the residuals."""
        key = log_tau.tobytes()
        if key != self._terms_key:
            jwt = 1j * self.omega[:, None] * np.exp(log_tau)[None, :]
            onep = 1.0 + jwt
            self._terms_key, self._terms = key, (jwt, onep, jwt / onep)
        return self._terms

    def linear_system(self, tau: NDArray, sign: float) -> tuple[NDArray, NDArray]:
        """Columns for (J0, sign * J_k) so that non-negative unknowns follow the chosen sign."""
        columns = np.column_stack(
            [np.ones_like(self.omega, dtype=complex), sign * _basis(self.omega, tau)]
        )
        a = _stack(columns * self.row_factor[:, None])
        b = _stack(self.data * self.row_factor)
        return a, b

    def nnls(self, tau: NDArray, sign: float) -> tuple[NDArray, float]:
        a, b = self.linear_system(tau, sign)
        return nnls(a, b, maxiter=50 * a.shape[1])

    def model(self, theta: NDArray, n: int) -> NDArray:
        j0, ji, log_tau = theta[0], theta[1 : n + 1], theta[n + 1 :]
        return j0 + self._basis_terms(log_tau)[2] @ ji

    def residuals(self, theta: NDArray, n: int) -> NDArray:
        return _stack((self.model(theta, n) - self.data) * self.row_factor)

    def jacobian(self, theta: NDArray, n: int) -> NDArray:
        ji = theta[1 : n + 1]
        jwt, onep, d_ji = self._basis_terms(theta[n + 1 :])
        d_log_tau = ji[None, :] * jwt / onep**2
        columns = np.column_stack([np.ones_like(self.omega, dtype=complex), d_ji, d_log_tau])
        return _stack(columns * self.row_factor[:, None])


def _clusters(log_tau: NDArray, strengths: NDArray) -> tuple[NDArray, NDArray]:
    """Merge runs of adjacent non-zero grid terms; return (log tau, strength) per run."""
    active = strengths > 1e-12 * max(float(strengths.max(initial=0.0)), 1e-300)
    centres, totals = [], []
    k = 0
    while k < active.size:
        if not active[k]:
            k += 1
            continue
        stop = k
        while stop + 1 < active.size and active[stop + 1]:
            stop += 1
        g = strengths[k : stop + 1]
        centres.append(float(np.sum(g * log_tau[k : stop + 1]) / np.sum(g)))
        totals.append(float(np.sum(g)))
        k = stop + 1
    return np.array(centres), np.array(totals)


def _reduce(
    problem: _Problem,
    log_tau: NDArray,
    strengths: NDArray,
    n: int,
    sign: float,
    log_bounds: tuple[float, float],
) -> NDArray:
    """Reduce an NNLS grid solution to exactly ``n`` retardation times (log, ascending)."""
    centres, totals = _clusters(log_tau, strengths)
    if centres.size == 0:
        return np.linspace(log_bounds[0], log_bounds[1], n + 2)[1:-1]
    while centres.size > n:
        best = None
        for k in range(centres.size - 1):
            g = totals[k] + totals[k + 1]
            merged = (totals[k] * centres[k] + totals[k + 1] * centres[k + 1]) / g
            trial = np.concatenate([centres[:k], [merged], centres[k + 2 :]])
            _, rnorm = problem.nnls(np.exp(trial), sign)
            if best is None or rnorm < best[0]:
                best = (rnorm, trial, np.concatenate([totals[:k], [g], totals[k + 2 :]]))
        _, centres, totals = best
    while centres.size < n:
        k = int(np.argmax(totals))
        pair = np.clip(
            centres[k] + np.log(10.0) * SPLIT_DECADES * np.array([-1.0, 1.0]), *log_bounds
        )
        centres = np.concatenate([centres[:k], pair, centres[k + 1 :]])
        totals = np.concatenate([totals[:k], [totals[k] / 2] * 2, totals[k + 1 :]])
    return np.sort(centres)


def fit_prony(
    freq_hz: ArrayLike,
    J: ArrayLike,
    *,
    n_terms: int = 4,
    weights: ArrayLike | None = None,
    tau_bounds: tuple[float, float] | None = None,
    max_nfev: int = 2000,
    start: PronySeries | None = None,
) -> PronyFit:
    """Fit ``J*(w) = J0 + sum Ji jw tau_i/(1 + jw tau_i)`` to a measured spectrum.

    freq_hz: frequencies in Hz (> 0); J: complex compliance in 1/Pa at those frequencies;
    n_terms: number of Prony terms; weights: optional non-negative per-point weights on the
    squared relative residuals (e.g. :func:`coherence_weights`); tau_bounds: ``(min, max)``
    retardation time in s (default :func:`default_tau_bounds`); max_nfev: evaluation budget of
    each refinement (``PronyFit.converged`` is False when one of them used it up); start: a
    series of ``n_terms`` terms to refine from alone, in place of the two NNLS starts (a warm
    start: the fit of a nearby spectrum, whose basin it continues; its retardation times are
    clipped into ``tau_bounds``). See the module docstring for the method. Raises ValueError
    for inconsistent input.
    """
    f = np.asarray(freq_hz, dtype=float)
    data = np.asarray(J, dtype=complex)
    n = int(n_terms)
    if f.ndim != 1 or data.shape != f.shape:
        raise ValueError("freq_hz and J must be one-dimensional with equal lengths")
    if n < 1:
        raise ValueError("n_terms must be >= 1")
    if 2 * f.size <= 2 * n + 1:
        raise ValueError(f"{f.size} points are too few for {n} terms")
    if not (np.all(np.isfinite(f)) and np.all(f > 0)):
        raise ValueError("freq_hz must be finite and > 0")
    if not np.all(np.isfinite(data)) or np.any(data == 0):
        raise ValueError("J must be finite and non-zero")
    if weights is None:
        w = np.ones_like(f)
    else:
        w = np.asarray(weights, dtype=float)
        if w.shape != f.shape or not np.all(np.isfinite(w)) or np.any(w < 0) or not np.any(w):
            raise ValueError("weights must be finite, >= 0, not all 0, one per frequency")
    lo, hi = default_tau_bounds(f) if tau_bounds is None else map(float, tau_bounds)
    if not 0 < lo < hi or not np.isfinite(hi):
        raise ValueError(f"tau_bounds must satisfy 0 < min < max, got {tau_bounds!r}")
    log_bounds = (float(np.log(lo)), float(np.log(hi)))

    omega = 2.0 * np.pi * f
    problem = _Problem(omega, data, w)
    n_grid = max(int(np.ceil(GRID_POINTS_PER_DECADE * np.log10(hi / lo))) + 1, 2 * n)
    log_grid = np.linspace(*log_bounds, n_grid)

    starts = []
    if start is not None:
        ji = np.asarray(start.Ji, dtype=float)
        if ji.shape != (n,) or np.shape(start.tau_i) != (n,):
            raise ValueError(f"start has {ji.size} terms, the fit {n}")
        starts.append(np.concatenate([[start.J0 / problem.scale], ji / problem.scale,
                                      np.log(start.tau_i)]))
    else:
        for sign in (-1.0, 1.0):
            x, _ = problem.nnls(np.exp(log_grid), sign)
            log_tau = _reduce(problem, log_grid, x[1:], n, sign, log_bounds)
            amplitudes, _ = problem.nnls(np.exp(log_tau), sign)
            starts.append(np.concatenate([[amplitudes[0]], sign * amplitudes[1:], log_tau]))

    lower = np.concatenate([np.full(n + 1, -np.inf), np.full(n, log_bounds[0])])
    upper = np.concatenate([np.full(n + 1, np.inf), np.full(n, log_bounds[1])])
    best, capped = None, False
    for theta0 in starts:
        theta0 = theta0.copy()
        theta0[n + 1 :] = np.clip(theta0[n + 1 :], log_bounds[0] + 1e-9, log_bounds[1] - 1e-9)
        result = least_squares(
            problem.residuals,
            theta0,
            jac=problem.jacobian,
            bounds=(lower, upper),
            args=(n,),
            xtol=REFINE_TOL,
            ftol=REFINE_TOL,
            gtol=REFINE_TOL,
            max_nfev=int(max_nfev),
        )
        capped |= result.status == 0
        if best is None or result.cost < best.cost:
            best = result

    theta = best.x
    a = problem.jacobian(theta, n)
    r = problem.residuals(theta, n)
    dof = max(r.size - theta.size, 1)
    covariance = np.linalg.pinv(a.T @ a) * float(r @ r) / dof
    std = np.sqrt(np.clip(np.diag(covariance), 0.0, None))

    order = np.argsort(-theta[n + 1 :])
    tau = np.exp(theta[n + 1 :])[order]
    scale = problem.scale
    series = PronySeries(J0=theta[0] * scale, Ji=theta[1 : n + 1][order] * scale, tau_i=tau)
    misfit = problem.model(theta, n) / problem.data - 1.0
    return PronyFit(
        series=series,
        J0_std=float(std[0] * scale),
        Ji_std=std[1 : n + 1][order] * scale,
        tau_std=tau * std[n + 1 :][order],
        residual_rms_relative=float(np.sqrt(np.mean(np.abs(misfit) ** 2))),
        n_terms=n,
        converged=not capped,
    )

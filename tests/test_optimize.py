"""spmdaq.optimize against scipy.optimize, the reference its solvers follow step for step.

The analysis' results are defined by scipy's iterates (a Prony term-count search stops at an
evaluation budget), so the ports must take the same steps: the same evaluation counts and
termination, the same solution to rounding. scipy is the independent reference here; the
analysis itself no longer imports it.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.optimize as so

from spmdaq import optimize as opt
from spmdaq.analysis.prony import SEED_PDMS
from spmdaq.analysis.prony_fit import _Problem, default_tau_bounds
from spmdaq.signals import next_fast_len


def _prony_problem(seed: int, noise: float):
    """A measured-looking spectrum of the seed's PDMS (relative noise), as fit_prony sets up."""
    rng = np.random.default_rng(seed)
    f = np.geomspace(2.0, 4500.0, 120)
    J = SEED_PDMS.complex_compliance(2 * np.pi * f)
    J = J * (1 + noise * (rng.standard_normal(f.size) + 1j * rng.standard_normal(f.size)))
    return f, J, _Problem(2 * np.pi * f, J, rng.uniform(0.5, 2.0, f.size))


@pytest.mark.parametrize("n_terms, max_nfev", [(2, 60), (3, 60), (4, 60), (5, 60), (4, 2000),
                                               (6, 2000)])
@pytest.mark.parametrize("seed", [1, 2])
def test_least_squares_takes_scipys_trust_region_reflective_steps(n_terms, max_nfev, seed):
    f, _, problem = _prony_problem(seed, 0.01)
    lo, hi = np.log(default_tau_bounds(f))
    rng = np.random.default_rng(10 + seed)
    log_tau = np.sort(rng.uniform(lo, hi, n_terms))
    x0 = np.concatenate([[1.0], -rng.uniform(0.05, 0.3, n_terms), log_tau])
    lower = np.concatenate([np.full(n_terms + 1, -np.inf), np.full(n_terms, lo)])
    upper = np.concatenate([np.full(n_terms + 1, np.inf), np.full(n_terms, hi)])
    kw = dict(jac=problem.jacobian, bounds=(lower, upper), args=(n_terms,), xtol=1e-8,
              ftol=1e-8, gtol=1e-8, max_nfev=max_nfev)
    ref = so.least_squares(problem.residuals, x0, x_scale="jac", method="trf", **kw)
    got = opt.least_squares(problem.residuals, x0, **kw)
    assert (got.nfev, got.njev, got.status) == (ref.nfev, ref.njev, ref.status)
    # the same iterates to rounding, which near-equal retardation times amplify
    np.testing.assert_allclose(got.x, ref.x, rtol=1e-5, atol=1e-9)
    assert got.cost == pytest.approx(ref.cost, rel=1e-10)
    assert got.success == ref.success


def test_least_squares_reflects_off_active_bounds_like_scipy():
    # Rosenbrock's residuals with the minimum (1, 1) outside the box: the solution lies on it
    def fun(x):
        return np.array([10 * (x[1] - x[0] ** 2), 1 - x[0]])

    def jac(x):
        return np.array([[-20 * x[0], 10.0], [-1.0, 0.0]])

    for x0, bounds in (([-1.2, 0.1], ([-2, -2], [0.5, 0.2])), ([2.0, 3.0], ([1.5, -np.inf],
                                                                          [3.0, np.inf]))):
        ref = so.least_squares(fun, x0, jac=jac, bounds=bounds, x_scale="jac")
        got = opt.least_squares(fun, x0, jac=jac, bounds=bounds)
        assert (got.nfev, got.status) == (ref.nfev, ref.status)
        np.testing.assert_allclose(got.x, ref.x, rtol=1e-12, atol=1e-14)
    assert got.x[0] == pytest.approx(1.5, abs=1e-9)  # held on its lower bound
    assert got.status > 0


def test_least_squares_forward_differences_are_scipys_2_point():
    t = np.linspace(0, 5, 80)
    rng = np.random.default_rng(3)
    y = 2.0 * np.exp(-(t / 1.3) ** 0.7) + 0.01 * rng.standard_normal(t.size)

    def resid(p):
        return p[0] * np.exp(-(t / np.exp(p[1])) ** p[2]) - y

    kw = dict(bounds=([0, -3, 0.05], [10, 3, 1.0]), diff_step=[1e-5, 1e-5, 2e-3], xtol=1e-10,
              ftol=1e-12, max_nfev=200)
    ref = so.least_squares(resid, [1.0, 0.0, 0.99], **kw)  # beta starts 0.99: steps flip
    got = opt.least_squares(resid, [1.0, 0.0, 0.99], **kw)
    assert (got.nfev, got.status) == (ref.nfev, ref.status)
    np.testing.assert_allclose(got.x, ref.x, rtol=1e-9)
    np.testing.assert_allclose(got.jac, ref.jac, rtol=1e-9, atol=1e-12)


def test_least_squares_rejects_bad_input():
    with pytest.raises(ValueError, match="outside the bounds"):
        opt.least_squares(lambda x: x, [2.0], bounds=([0], [1]))
    with pytest.raises(ValueError, match="below its upper"):
        opt.least_squares(lambda x: x, [0.5], bounds=([1], [1]))
    with pytest.raises(ValueError, match="not finite"):
        with np.errstate(divide="ignore", invalid="ignore"):
            opt.least_squares(lambda x: x / 0.0, [0.0], bounds=([-1], [1]))


def test_nnls_solves_the_prony_grid_problems_as_scipy():
    f, J, problem = _prony_problem(4, 0.005)
    lo, hi = default_tau_bounds(f)
    for sign in (-1.0, 1.0):
        a, b = problem.linear_system(np.geomspace(lo, hi, 41), sign)
        x_ref, r_ref = so.nnls(a, b, maxiter=50 * a.shape[1])
        x, r = opt.nnls(a, b, maxiter=50 * a.shape[1])
        assert r == pytest.approx(r_ref, rel=1e-10)
        np.testing.assert_allclose(x, x_ref, rtol=1e-7, atol=1e-9 * np.abs(x_ref).max())
        assert np.all(x >= 0)
    rng = np.random.default_rng(5)
    for m, n in ((30, 10), (10, 30), (50, 50)):
        a, b = rng.standard_normal((m, n)), rng.standard_normal(m)
        x_ref, r_ref = so.nnls(a, b)
        x, r = opt.nnls(a, b)
        assert r == pytest.approx(r_ref, rel=1e-10)
        # KKT: x >= 0, the gradient A^T (b - A x) <= 0 where x = 0 and = 0 where x > 0
        w = a.T @ (b - a @ x)
        assert np.all(x >= 0) and np.all(w[x == 0] <= 1e-9) and np.allclose(w[x > 0], 0,
                                                                            atol=1e-9)
    with pytest.raises(ValueError, match="m x n"):
        opt.nnls(np.ones((3, 2)), np.ones(4))
    with pytest.raises(RuntimeError, match="converge"):
        opt.nnls(rng.standard_normal((40, 30)), rng.standard_normal(40), maxiter=1)


@pytest.mark.parametrize("fun, bounds", [
    (lambda x: (x - 0.3) ** 2 + 0.1 * np.sin(9 * x), (-1.0, 2.0)),
    (lambda x: abs(x - 1e-7) ** 1.5, (-1e-6, 1e-6)),
    (lambda x: -x, (0.0, 1.0)),  # the minimum on the bound
])
def test_bounded_brent_is_scipys(fun, bounds):
    ref = so.minimize_scalar(fun, bounds=bounds, method="bounded", options={"xatol": 1e-9})
    got = opt.minimize_scalar_bounded(fun, bounds, xatol=1e-9)
    assert got.nfev == ref.nfev and got.success == ref.success
    assert got.x == pytest.approx(float(ref.x), rel=1e-14, abs=1e-20)


def test_nelder_mead_with_bounds_is_scipys():
    def rosen(p):
        return 100 * (p[1] - p[0] ** 2) ** 2 + (1 - p[0]) ** 2

    for x0, bounds in (([0.2, 1.1], [(0.0, 1.0), (1.0, 3.0)]), ([-1.0, 2.0], [(-2, 0.5),
                                                                           (0, 2)])):
        ref = so.minimize(rosen, x0, method="Nelder-Mead", bounds=bounds,
                          options={"xatol": 1e-10, "fatol": 1e-12, "maxiter": 2000})
        got = opt.nelder_mead(rosen, x0, bounds=bounds, xatol=1e-10, fatol=1e-12,
                              maxiter=2000)
        assert got.nfev == ref.nfev and got.success == ref.success
        np.testing.assert_allclose(got.x, ref.x, rtol=1e-13)
    assert got.x == pytest.approx([0.5, 0.25], abs=1e-8)  # x on its bound, y = x^2


def test_next_fast_len_is_scipys_real_fft_length():
    import scipy.fft

    sizes = list(range(1, 5000)) + [899_999, 902_516, 1_805_032, 2**21 + 1, 10**7 + 3]
    assert [next_fast_len(n) for n in sizes] == [scipy.fft.next_fast_len(n, real=True)
                                                 for n in sizes]
    with pytest.raises(ValueError):
        next_fast_len(0)

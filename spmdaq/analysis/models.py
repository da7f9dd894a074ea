"""Model fits to a measured complex compliance and the choice between them.

- Prony with a chosen number of terms (`spmdaq.analysis.prony_fit.fit_prony`), or with the
  number picked from the data: N = 1, 2, ... are fitted in turn and the N with the lowest
  Bayesian information criterion on the weighted relative misfit is kept,
  BIC = m ln(RSS_w / m) + p ln m (m real residuals, i.e. 2 per frequency band, p = 2N + 1
  parameters); the search stops two terms after the last improvement (at most MAX_TERMS);
  each candidate's refinement has SEARCH_NFEV evaluations, the winner the full budget.
  A candidate whose amplitudes cancel (sum |Ji| > MAX_CANCELLATION |sum Ji|: two close
  retardation times with large opposite amplitudes, typically at the band's edge) is not
  identifiable from the data and is never chosen, whatever its BIC.
- KWW (stretched exponential, `spmdaq.contact.materials`): variable projection; for given
  (log tau, beta) the compliances (Jg, Je) enter linearly and are solved by weighted linear
  least squares; (log tau, beta) by a bounded Nelder-Mead search.
- "auto": the model with the lower BIC.

Each fit returns its parameter vector, a covariance (s^2 (A^T A)^-1 from the weighted
Jacobian, s^2 the reduced weighted misfit) and a function J(t; theta), so uncertainties can
be propagated linearly (`spmdaq.analysis.uncertainty`). SI units: Hz, 1/Pa, s.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from spmdaq.analysis.prony import PronySeries
from spmdaq.analysis.prony_fit import PronyFit, fit_prony
from spmdaq.contact.materials import kww_realisation
from spmdaq.optimize import least_squares

__all__ = ["MAX_TERMS", "MODEL_KINDS", "ModelFit", "fit_kww", "fit_model", "fit_prony_model",
           "refit_model"]

MAX_TERMS = 8
#: sum |Ji| / |sum Ji| above which a Prony fit's terms cancel (not identifiable). A creep
#: compliance that only rises has all Ji < 0 (ratio 1); the seed's table has ratio 1.
MAX_CANCELLATION = 1.5
#: Evaluation budget of each candidate's refinement in the term-count search. A well-posed
#: fit converges in ~10-30 evaluations; the over-parameterised candidates past the best
#: (terms merging, a flat valley) crawl to the full 2000 of `fit_prony`. The trust-region
#: refinement only ever lowers the misfit, so a capped candidate's BIC bounds its full
#: one from above: a capped candidate that beats the best so far is refitted with the full
#: budget (the result is then the full fit's), one that loses is dropped as it stands.
SEARCH_NFEV = 60
MODEL_KINDS = ("prony", "kww", "auto")


@dataclass(eq=False)
class ModelFit:
    """One fitted model. kind: "prony" | "kww"; params: JSON-ready parameters (1/Pa, s);
    theta: fit parameters; covariance: of theta; creep(t, theta) -> J(t) (1/Pa);
    complex(omega, theta) -> J*(w); limits(theta) -> (J(0), J(inf)); bic; residual_rms
    (unweighted relative rms misfit); n_params; prony: the PronyFit (prony only);
    candidates: BIC per candidate (e.g. {"prony_3": ...})."""

    kind: str
    params: dict
    theta: NDArray
    covariance: NDArray
    creep: Callable[[NDArray, NDArray], NDArray]
    complex: Callable[[NDArray, NDArray], NDArray]
    limits: Callable[[NDArray], tuple[float, float]]
    bic: float
    residual_rms: float
    n_params: int
    prony: PronyFit | None = None
    candidates: dict = field(default_factory=dict)
    steps: NDArray | None = None  # finite-difference steps per parameter

    def jacobian(self, fn: Callable[[NDArray], NDArray]) -> NDArray:
        """d fn(theta) / d theta by central differences (fn returns a real vector)."""
        th = self.theta
        steps = _steps(th) if self.steps is None else self.steps
        cols = []
        for i in range(th.size):
            e = np.zeros_like(th)
            e[i] = steps[i]
            cols.append((fn(th + e) - fn(th - e)) / (2 * steps[i]))
        return np.column_stack(cols)


def _steps(theta: NDArray) -> NDArray:
    return 1e-6 * np.maximum(np.abs(theta), 1e-3 * np.max(np.abs(theta)) + 1e-30)


def _kww_steps(theta: NDArray) -> NDArray:
    # beta: a step the realisation's 1e-6 rounding resolves exactly
    return np.array([1e-6 * abs(theta[0]), 1e-6 * abs(theta[1]), 1e-4, 1e-4])


def _bic(rss: float, m: int, p: int) -> float:
    return float(m * np.log(max(rss, 1e-300) / m) + p * np.log(m))


def _weighted_misfit(model: NDArray, data: NDArray, w: NDArray) -> tuple[float, float]:
    rel = model / data - 1.0
    return float(np.sum(w * np.abs(rel) ** 2)), float(np.sqrt(np.mean(np.abs(rel) ** 2)))


def _prony_theta(s: PronySeries) -> NDArray:
    return np.concatenate([[s.J0], s.Ji, np.log(s.tau_i)])


def _prony_fns(n: int):
    def unpack(th):
        return th[0], th[1:n + 1], np.exp(th[n + 1:])

    def creep(t, th):
        j0, ji, tau = unpack(th)
        return j0 + np.exp(-np.asarray(t)[:, None] / tau) @ ji

    def cplx(omega, th):
        j0, ji, tau = unpack(th)
        jwt = 1j * np.asarray(omega)[:, None] * tau
        return j0 + (jwt / (1 + jwt)) @ ji

    def limits(th):
        j0, ji, _ = unpack(th)
        return float(j0 + ji.sum()), float(j0)

    return creep, cplx, limits


def _covariance(cplx, theta, omega, data, w, n_data, steps=None) -> NDArray:
    """s^2 (A^T A)^-1 of the weighted relative residuals, A by central differences."""
    def resid(th):
        r = (cplx(omega, th) / data - 1.0) * np.sqrt(w)
        return np.concatenate([r.real, r.imag])

    r0 = resid(theta)
    steps = _steps(theta) if steps is None else steps
    cols = []
    for i in range(theta.size):
        e = np.zeros_like(theta)
        e[i] = steps[i]
        cols.append((resid(theta + e) - resid(theta - e)) / (2 * steps[i]))
    a = np.column_stack(cols)
    dof = max(2 * n_data - theta.size, 1)
    return np.linalg.pinv(a.T @ a) * float(r0 @ r0) / dof


def _prony_model(fit: PronyFit, omega, data, w) -> ModelFit:
    n = fit.n_terms
    creep, cplx, limits = _prony_fns(n)
    theta = _prony_theta(fit.series)
    rss, rms = _weighted_misfit(cplx(omega, theta), data, w)
    cov = _covariance(cplx, theta, omega, data, w, omega.size)
    s = fit.series
    params = {"J0": float(s.J0), "Ji": [float(x) for x in s.Ji],
              "tau_i": [float(x) for x in s.tau_i]}
    return ModelFit("prony", params, theta, cov, creep, cplx, limits,
                    _bic(rss, 2 * omega.size, 2 * n + 1), rms, 2 * n + 1, prony=fit)


def identifiable(m: ModelFit) -> bool:
    """False for a Prony fit whose terms cancel (see MAX_CANCELLATION); True otherwise."""
    if m.kind != "prony" or not m.params["Ji"]:
        return True
    ji = np.asarray(m.params["Ji"], float)
    return bool(np.sum(np.abs(ji)) <= MAX_CANCELLATION * abs(np.sum(ji)))


def fit_prony_model(freq_hz: NDArray, J: NDArray, weights: NDArray, *,
                    n_terms: int = 0, start: PronySeries | None = None) -> ModelFit:
    """Prony fit with n_terms terms, or (n_terms = 0) the number picked by BIC; start: a
    series of n_terms terms to refine from alone (`fit_prony`'s warm start; n_terms > 0)."""
    f = np.asarray(freq_hz, float)
    data = np.asarray(J, complex)
    w = np.asarray(weights, float)
    omega = 2 * np.pi * f
    if n_terms > 0:
        return _prony_model(fit_prony(f, data, n_terms=n_terms, weights=w, start=start),
                            omega, data, w)
    if start is not None:
        raise ValueError("a warm start needs a fixed number of terms (n_terms > 0)")
    best, candidates, since = None, {}, 0
    for n in range(1, MAX_TERMS + 1):
        if 2 * f.size <= 2 * n + 1:
            break
        m = _prony_model(fit_prony(f, data, n_terms=n, weights=w, max_nfev=SEARCH_NFEV),
                         omega, data, w)
        if best is None or m.bic < best.bic:
            if not m.prony.converged:  # a winner gets the whole budget
                m = _prony_model(fit_prony(f, data, n_terms=n, weights=w), omega, data, w)
        candidates[f"prony_{n}"] = m.bic
        if best is None or (m.bic < best.bic and identifiable(m)):
            best, since = m, 0
        else:
            since += 1
            if since >= 2:
                break
    best.candidates = candidates
    return best


KWW_BETA_STEP = 0.002  # the fit interpolates the realisation linearly between these betas


def _kww_kernel_exact(omega: NDArray, log_tau: float, beta: float) -> NDArray:
    s, wk = kww_realisation(beta)
    x = omega[:, None] * (np.exp(log_tau) * s)
    den = 1.0 / (1.0 + x * x)
    return ((x * x) * den) @ wk + 1j * (x * den) @ wk  # jx/(1+jx); J* = Je - (Je - Jg) K


def _kww_kernel(omega: NDArray, log_tau: float, beta: float) -> NDArray:
    """K(w) of exp(-(t/tau)^beta), linear in beta between grid points KWW_BETA_STEP apart
    (error on K ~ 1e-5: few realisations to compute during a fit, smooth in beta)."""
    x = float(beta) / KWW_BETA_STEP
    i = int(np.floor(x))
    lam = x - i
    b0 = min(max(i * KWW_BETA_STEP, KWW_BETA_STEP), 1.0)
    b1 = min(b0 + KWW_BETA_STEP, 1.0)
    k0 = _kww_kernel_exact(omega, log_tau, b0)
    if lam < 1e-12 or b1 == b0:
        return k0
    return (1 - lam) * k0 + lam * _kww_kernel_exact(omega, log_tau, b1)


def _kww_fns():
    def creep(t, th):
        jg, je, log_tau, beta = th
        u = np.asarray(t) / np.exp(log_tau)
        return je - (je - jg) * np.exp(-(u ** np.clip(beta, 1e-3, 1.0)))

    def cplx(omega, th):
        jg, je, log_tau, beta = th
        return je - (je - jg) * _kww_kernel(np.asarray(omega), log_tau, min(beta, 1.0))

    def limits(th):
        return float(th[0]), float(th[1])

    return creep, cplx, limits


def fit_kww(freq_hz: NDArray, J: NDArray, weights: NDArray) -> ModelFit:
    """KWW fit (see the module docstring); beta is bounded to [0.05, 1]."""
    f = np.asarray(freq_hz, float)
    data = np.asarray(J, complex)
    w = np.asarray(weights, float)
    omega = 2 * np.pi * f
    sw = np.sqrt(w) / np.abs(data)

    def linear(log_tau, beta):
        k = _kww_kernel(omega, log_tau, beta)
        # J* = Je (1 - K) + Jg K
        a = np.column_stack([k, 1 - k]) * sw[:, None]
        a = np.vstack([a.real, a.imag])
        b = np.concatenate([(data * sw).real, (data * sw).imag])
        x, *_ = np.linalg.lstsq(a, b, rcond=None)
        r = a @ x - b
        return x, float(r @ r)

    lo_tau, hi_tau = np.log(1 / (2 * np.pi * f.max()) / 30), np.log(30 / (2 * np.pi * f.min()))

    def cost(p):
        lt, beta = p
        if not (lo_tau <= lt <= hi_tau and 0.05 <= beta <= 1.0):
            return 1e300
        return linear(lt, beta)[1]

    def resid(p):
        lt, beta = float(p[0]), float(p[1])
        k = _kww_kernel(omega, lt, beta)
        a = np.column_stack([k, 1 - k]) * sw[:, None]
        a = np.vstack([a.real, a.imag])
        b = np.concatenate([(data * sw).real, (data * sw).imag])
        x, *_ = np.linalg.lstsq(a, b, rcond=None)
        return a @ x - b

    best = None
    for lt in np.linspace(lo_tau, hi_tau, 9):
        for beta in (0.2, 0.4, 0.6, 0.85):
            c = cost((lt, beta))
            if best is None or c < best[0]:
                best = (c, lt, beta)
    # variable projection: (Jg, Je) solved inside, (log tau, beta) by trust-region LSQ
    start = np.clip([best[1], best[2]], [lo_tau + 1e-9, 0.05 + 1e-9], [hi_tau - 1e-9, 1.0])
    opt = least_squares(resid, start, bounds=([lo_tau, 0.05], [hi_tau, 1.0]),
                        diff_step=[1e-5, 2e-3], xtol=1e-10, ftol=1e-12, max_nfev=200)
    lt, beta = opt.x if cost(opt.x) <= best[0] else (best[1], best[2])
    (jg, je), _ = linear(lt, beta)
    creep, cplx, limits = _kww_fns()
    theta = np.array([jg, je, lt, beta])
    rss, rms = _weighted_misfit(cplx(omega, theta), data, w)
    if beta > 1.0 - 1e-4:  # keep the central differences inside beta <= 1
        theta[3] = beta = 1.0 - 1e-4
    steps = _kww_steps(theta)
    cov = _covariance(cplx, theta, omega, data, w, omega.size, steps)
    params = {"Jg": float(jg), "Je": float(je), "tau": float(np.exp(lt)), "beta": float(beta)}
    return ModelFit("kww", params, theta, cov, creep, cplx, limits,
                    _bic(rss, 2 * omega.size, 4), rms, 4, steps=steps)


def fit_model(freq_hz: NDArray, J: NDArray, weights: NDArray, *, model: str = "auto",
              prony_terms: int = 0, prony_start: PronySeries | None = None
              ) -> tuple[ModelFit, ModelFit]:
    """(chosen model, best Prony fit). model: "prony" | "kww" | "auto" (lower BIC);
    prony_start: the Prony fit's warm start (`fit_prony_model`, prony_terms > 0)."""
    if model not in MODEL_KINDS:
        raise ValueError(f"analysis.model must be one of {MODEL_KINDS}, got {model!r}")
    prony = fit_prony_model(freq_hz, J, weights, n_terms=prony_terms, start=prony_start)
    if model == "prony":
        return prony, prony
    kww = fit_kww(freq_hz, J, weights)
    cands = {**prony.candidates, "kww": kww.bic}
    if model == "kww" or kww.bic < prony.bic:
        kww.candidates = cands
        return kww, prony
    prony.candidates = cands
    return prony, prony


def refit_model(freq_hz: NDArray, J: NDArray, weights: NDArray, *, model: str,
                prony_terms: int, start: PronySeries) -> tuple[ModelFit, ModelFit]:
    """(chosen model, best Prony fit) of a spectrum close to the one the Prony series
    `start` was fitted to, e.g. after the receding-contact correction: warm-started from it
    with its number of terms. Where that refit's terms cancel (`identifiable`: a
    pair of terms that split apart extrapolates J(0) off) and the term count was the
    search's (prony_terms = 0), the search runs again from cold, as `fit_model` would."""
    chosen, prony = fit_model(freq_hz, J, weights, model=model, prony_terms=start.Ji.size,
                              prony_start=start)
    if prony_terms == 0 and not identifiable(prony):
        chosen, prony = fit_model(freq_hz, J, weights, model=model)
    return chosen, prony

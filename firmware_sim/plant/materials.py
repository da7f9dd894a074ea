"""Creep-compliance laws of the emulated samples, realised as Prony series (pure, no I/O).

The kernel integrates any Prony series J(t) = J0 + sum_i Ji exp(-t/tau_i) (1/Pa, s) exactly
per sample. A Kohlrausch-Williams-Watts (stretched-exponential) creep

    J(t) = Je - (Je - Jg) exp(-(t/tau)^beta),    0 < beta <= 1,

is completely monotone in t (its relaxation spectrum is non-negative), so it is realised as a
dense Prony series: retardation times log-spaced over 16 decades around tau, non-negative
weights fitted by NNLS to the formula on a log-spaced time grid with relative weighting, and
the instantaneous value J(0) = Jg imposed. `kww_prony` returns the series; its maximum
relative error against the formula on [1e-5 s, 100 s] is reported (and tested to be < 0.1 %).
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import nnls

KWW_TERMS_PER_DECADE = 3
KWW_CHECK_SPAN = (1e-5, 100.0)  # s, where the realisation is guaranteed to 0.1 %


def kww_creep(t: np.ndarray, jg: float, je: float, tau: float, beta: float) -> np.ndarray:
    """KWW creep compliance J(t) (1/Pa) at times t (s)."""
    t = np.asarray(t, dtype=float)
    return je - (je - jg) * np.exp(-((t / tau) ** beta))


def prony_creep(t: np.ndarray, j0: float, ji: np.ndarray, tau_i: np.ndarray) -> np.ndarray:
    """Prony creep compliance J(t) = J0 + sum Ji exp(-t/tau_i) (1/Pa) at times t (s)."""
    t = np.asarray(t, dtype=float)
    return j0 + (np.asarray(ji) * np.exp(-t[..., None] / np.asarray(tau_i))).sum(-1)


def kww_prony(jg: float, je: float, tau: float, beta: float,
              span: tuple[float, float] = KWW_CHECK_SPAN) -> tuple[float, np.ndarray, np.ndarray,
                                                                    float]:
    """Dense Prony realisation of a KWW creep: (J0, Ji, tau_i, max relative error on `span`).

    J0 = Je (relaxed compliance, 1/Pa); Ji <= 0 with sum Ji = Jg - Je so J(0) = Jg; tau_i in s.
    Terms whose weight the fit sets to zero are dropped.
    """
    if not 0 < beta <= 1:
        raise ValueError("KWW beta must lie in (0, 1]")
    if not je > jg > 0:
        raise ValueError("KWW needs Je > Jg > 0")
    lo = min(span[0], tau) / 1e4
    hi = max(span[1], tau) * 1e3
    n = int(np.ceil(np.log10(hi / lo) * KWW_TERMS_PER_DECADE)) + 1
    taus = np.logspace(np.log10(lo), np.log10(hi), n)
    t = np.logspace(np.log10(span[0]) - 1, np.log10(span[1]) + 1, 1200)
    phi = np.exp(-((t / tau) ** beta))  # normalised decay, 1 -> 0
    # relative weighting of J(t): residual / J(t) in units of (Je - Jg)
    weight = (je - jg) / kww_creep(t, jg, je, tau, beta)
    a = np.exp(-t[:, None] / taus[None, :]) * weight[:, None]
    rows = np.vstack([a, 1e3 * np.ones((1, n))])  # sum g = 1: J(0) = Jg
    rhs = np.concatenate([phi * weight, [1e3]])
    g, _ = nnls(rows, rhs, maxiter=50 * n)
    keep = g > 1e-12
    g, taus = g[keep], taus[keep]
    g /= g.sum()
    ji = -(je - jg) * g
    tt = np.logspace(np.log10(span[0]), np.log10(span[1]), 2000)
    exact = kww_creep(tt, jg, je, tau, beta)
    err = float(np.max(np.abs(prony_creep(tt, je, ji, taus) / exact - 1)))
    return float(je), ji, taus, err

"""Linear viscoelastic material models as frozen specs: creep compliance J(t), complex
compliance J*(w) and a Prony realisation (what an emulator's state-space kernel can run).

Conventions (SI: 1/Pa, s, rad/s; numpy's exp(-j w t) Fourier convention):

    J*(w) = j w L{J}(j w);  J*(0) = J(inf) (relaxed), J*(inf) = J(0) (instantaneous)

- "prony": J(t) = J0 + sum_i Ji exp(-t/tau_i), any number of terms (Ji < 0: compliance rises
  with time); J*(w) = J0 + sum_i Ji (j w tau_i) / (1 + j w tau_i).
- "kww": stretched-exponential creep J(t) = Je - (Je - Jg) exp(-(t/tau)^beta), 0 < beta <= 1,
  Jg the glassy (t = 0) and Je the equilibrium compliance. exp(-u^beta) is completely
  monotone for beta <= 1, so it is a positive mixture of exponentials; `kww_realisation`
  computes that mixture by non-negative least squares on a log grid of retardation times
  (8 per decade over 1e-9 .. 1e3 tau), and J*(w) is the realisation's exact transform. Its
  max error on exp(-u^beta), u in [1e-8, 10^2.5] (measured on the table's betas): < 2e-8
  for 0.2 <= beta <= 0.5, ~1e-4 for 0.5 < beta <= 1, and 0.5 % at beta = 0.1, 3 % at 0.05
  (the grid's twelve decades cannot hold the slowest tails).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from spmdaq.analysis.prony import PronySeries

__all__ = ["MATERIALS", "MaterialModel", "kww_complex", "kww_creep", "kww_realisation",
           "kww_series", "material", "prony_complex", "prony_creep", "prony_series"]

KWW_TAU_DECADES = (-9.0, 3.0)  # retardation times of the realisation, in units of tau
KWW_PER_DECADE = 8


#: Realisations precomputed on the KWW fit's beta grid (`spmdaq.analysis.models`
#: interpolates between betas KWW_TABLE_STEP apart), made by `python tools/kww_table.py`
#: with `_kww_nnls` below: a fresh process loads them instead of running ~50 NNLS solves of
#: ~5 ms each per KWW fit. Used only if its s and u grids are this module's.
KWW_TABLE = Path(__file__).with_name("kww_realisations.npz")
KWW_TABLE_STEP = 2000  # beta keys (beta * 1e6) of the table: 0.002, 0.004, .., 1.0


def _kww_grids() -> tuple[NDArray, NDArray]:
    """(s, u): the realisation's retardation times (units of tau) and fitted u grid."""
    lo, hi = KWW_TAU_DECADES
    s = 10.0 ** np.arange(lo, hi + 1e-9, 1.0 / KWW_PER_DECADE)
    u = np.geomspace(10.0 ** (lo + 1), 10.0 ** (hi - 0.5), 600)
    return s, u


def _kww_nnls(beta_key: int) -> NDArray:
    """The realisation's weights on every s of `_kww_grids` (0 where unused): NNLS of
    exp(-u^beta) on the exponentials exp(-u / s), their sum held to 1 by a weighted row."""
    beta = beta_key / 1e6
    s, u = _kww_grids()
    a = np.exp(-u[:, None] / s[None, :])
    b = np.exp(-(u**beta))
    a = np.vstack([a, 1e2 * np.ones(s.size)])  # sum of weights = 1: J(0) = Jg exactly
    b = np.append(b, 1e2)
    import scipy.optimize  # lazily: only where the stored table lacks a beta
    w, _ = scipy.optimize.nnls(a, b, maxiter=10000)
    return w


@functools.lru_cache(maxsize=1)
def _kww_table() -> dict[int, NDArray]:
    """{beta key: weights} of KWW_TABLE ({} if it is missing or made on other grids)."""
    try:
        with np.load(KWW_TABLE) as z:
            s, u = _kww_grids()
            if not (np.array_equal(z["s"], s) and np.array_equal(z["u"], u)):
                return {}
            return dict(zip(z["beta_keys"].tolist(), z["weights"], strict=True))
    except (OSError, KeyError, ValueError):
        return {}


@functools.lru_cache(maxsize=4096)
def _kww_weights(beta_key: int) -> tuple[NDArray, NDArray]:
    w = _kww_table().get(beta_key) if beta_key % KWW_TABLE_STEP == 0 else None
    if w is None:
        w = _kww_nnls(beta_key)
    keep = w > 0
    s, w = _kww_grids()[0][keep], np.array(w[keep])
    s.setflags(write=False)
    w.setflags(write=False)
    return s, w


def kww_realisation(beta: float) -> tuple[NDArray, NDArray]:
    """(s_k, w_k): exp(-u^beta) ~= sum_k w_k exp(-u / s_k), s_k in units of tau, sum w_k = 1.
    beta in (0, 1] (rounded to 1e-6 for caching)."""
    b = float(beta)
    if not 0 < b <= 1:
        raise ValueError(f"KWW beta must be in (0, 1], got {beta!r}")
    return _kww_weights(int(round(b * 1e6)))


def kww_creep(t: ArrayLike, *, Jg: float, Je: float, tau: float, beta: float) -> NDArray:
    """J(t) = Je - (Je - Jg) exp(-(t/tau)^beta) in 1/Pa (the formula itself), t in s."""
    tt = np.asarray(t, dtype=float)
    return Je - (Je - Jg) * np.exp(-((tt / tau) ** beta))


def kww_series(*, Jg: float, Je: float, tau: float, beta: float) -> PronySeries:
    """The Prony realisation of a KWW material (J0 = Je, Ji = -(Je - Jg) w_k, tau_i = tau s_k)."""
    s, w = kww_realisation(beta)
    return PronySeries(J0=float(Je), Ji=-(float(Je) - float(Jg)) * w, tau_i=float(tau) * s)


def kww_complex(omega: ArrayLike, *, Jg: float, Je: float, tau: float, beta: float) -> NDArray:
    """J*(w) (1/Pa) of the KWW material, omega in rad/s (exact transform of the realisation)."""
    return kww_series(Jg=Jg, Je=Je, tau=tau, beta=beta).complex_compliance(omega)


def prony_series(*, J0: float, Ji: ArrayLike, tau_i: ArrayLike) -> PronySeries:
    """A PronySeries from its parameters (any number of terms)."""
    return PronySeries(J0=float(J0), Ji=np.asarray(Ji, dtype=float),
                       tau_i=np.asarray(tau_i, dtype=float))


def prony_creep(t: ArrayLike, *, J0: float, Ji: ArrayLike, tau_i: ArrayLike) -> NDArray:
    """J(t) of a Prony series, 1/Pa, t in s."""
    return prony_series(J0=J0, Ji=Ji, tau_i=tau_i).creep_compliance(t)


def prony_complex(omega: ArrayLike, *, J0: float, Ji: ArrayLike, tau_i: ArrayLike) -> NDArray:
    """J*(w) of a Prony series, 1/Pa, omega in rad/s."""
    return prony_series(J0=J0, Ji=Ji, tau_i=tau_i).complex_compliance(omega)


@dataclass(frozen=True)
class MaterialModel:
    """Frozen spec of a material model: key, parameter names with units, J(t), J*(w) and the
    Prony realisation, each a function of the keyword parameters. Registered once."""

    key: str
    params: tuple[str, ...]
    units: dict[str, str] = field(hash=False, compare=False)
    creep: Callable[..., NDArray] = field(hash=False, compare=False)
    complex: Callable[..., NDArray] = field(hash=False, compare=False)
    series: Callable[..., PronySeries] = field(hash=False, compare=False)

    def instantaneous_modulus(self, **params) -> float:
        """1/J(0) in Pa."""
        return float(1.0 / self.creep(np.array([0.0]), **params)[0])

    def relaxed_modulus(self, **params) -> float:
        """1/J(inf) in Pa."""
        return float(1.0 / self.series(**params).J0)


MATERIALS: dict[str, MaterialModel] = {
    m.key: m for m in (
        MaterialModel("prony", ("J0", "Ji", "tau_i"),
                      {"J0": "1/Pa", "Ji": "1/Pa", "tau_i": "s"},
                      prony_creep, prony_complex, prony_series),
        MaterialModel("kww", ("Jg", "Je", "tau", "beta"),
                      {"Jg": "1/Pa", "Je": "1/Pa", "tau": "s", "beta": "1"},
                      kww_creep, kww_complex, kww_series),
    )
}


def material(key: str) -> MaterialModel:
    """The registered MaterialModel called `key`; ValueError naming the choices otherwise."""
    try:
        return MATERIALS[key]
    except KeyError:
        raise ValueError(f"unknown material model {key!r}: one of {sorted(MATERIALS)}") from None

"""Ting-consistent treatment of the receding phases of the broadband drive (pure numerics).

The spectral estimator inverts the creep-form (Lee-Radok) relation
f(h(t)) = (1 - nu^2) integral J(t - s) dP/ds ds, which holds only while the contact radius
grows; on a broadband drive about a static load it recedes on about half of the samples,
where Ting's (1966) solution holds. The host corrects for it with a forward model of the
unilateral contact:

- Method of dimensionality reduction (Popov & Hess 2015; Argatov & Popov, ZAMM 96, 956
  (2016), who show it reproduces Ting's solution): the contact of the tip's profile is a row
  of independent 1D elements at x_j with the equivalent profile g(x_j) (Sneddon:
  g(x) = x integral_0^x f_r'(r) / sqrt(x^2 - r^2) dr for the tip profile f_r; obtained here
  from the tip's elastic law as g(a) = h at the contact radius a = f'(h) / 2). Each element
  carries the line force q_j >= 0 with the material's creep law on its displacement,
  u_j = (1 - nu^2) integral J(t - s) dq_j/ds ds, and P = 2 dx sum_j q_j.
- Per element and step (q linear over a step; J(t) = J0 + sum J_i exp(-t / tau_i) written
  as J_g + sum c_i (1 - exp(-t / tau_i)), c_i = -J_i): u' = J_eff q' + mem with
  J_eff = (1 - nu^2) (J_g + sum c_i (1 - beta_i)), beta_i = tau_i (1 - a_i) / dt,
  a_i = exp(-dt / tau_i), and mem from the element's own history; in contact u' = h' - g_j,
  so q' = max(0, (h' - g_j - mem) / J_eff): an element leaves when its force would turn
  tensile and its surface then recovers freely (q = 0), touching again when the tip reaches
  it. Exact for the creep states; the separation instant is resolved to one step.
- The correction: with the fitted material, the force the unilateral contact gives for the
  measured h(t) (`ting_force`) and the force the creep-form relation gives for it (exact in
  the frequency domain for the periodic steady state) are both passed through the same
  estimator; their ratio b(w) = J*_ting / J*_creep is the estimator's bias on this drive,
  and the measured J*(w) is divided by it (`receding_bias`). First order in the material's
  error: b depends on the material only through its dispersion.

SI units (m, N, s, 1/Pa). The elementwise loop is machine code (`spmdaq.analysis._mdr_jit`,
LLVM through llvmlite, compiled once per process in ~0.05 s); the elements that never
separate share one trajectory (`ting_force`), so only the outer ring runs it (a 600 000-sample
record with 96 elements and four Prony terms: ~0.1 s, against ~0.3-0.8 s for all of them).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from spmdaq.analysis._mdr_jit import mdr
from spmdaq.analysis.prony import PronySeries

__all__ = ["ELEMENTS", "creep_form_force", "equivalent_profile", "receding_bias", "ting_force"]

#: MDR elements across the largest contact radius of the record.
ELEMENTS = 96
#: Retardation times (of the longest) the unilateral contact runs before the copies the
#: bias is estimated on (at most the whole first copy).
SETTLE_TAUS = 40.0


def equivalent_profile(geometry: Callable[[NDArray], NDArray], h_max: float,
                       n: int = ELEMENTS) -> tuple[float, NDArray]:
    """(dx in m, g_j in m): the MDR elements' equivalent profile at x_j = (j + 1/2) dx on
    (0, a_max), a_max the contact radius at the depth h_max (m). From the elastic law f(h)
    (m^2): Sneddon's dP/dh = 2 E* a gives a(h) = f'(h) / 2 and the MDR profile is the inverse,
    g(a(h)) = h (tabulated on 4000 depths, interpolated)."""
    hh = np.geomspace(1e-6 * h_max, 1.2 * h_max, 4000)
    a = 0.5 * np.gradient(geometry(hh), hh)
    a = np.maximum.accumulate(a)  # a(h) is monotone; guard the table's round-off
    a_max = float(np.interp(h_max, hh, a))
    dx = a_max / n
    x = (np.arange(n) + 0.5) * dx
    return dx, np.interp(x, a, hh)


def _mdr(h: NDArray, g: NDArray, dx: float, q0: NDArray, a: NDArray, beta: NDArray,
         c: NDArray, j_eff: float) -> NDArray:
    """P(t) (N) of the elements at g (m) starting from the line forces q0 (N/m), each through
    the unilateral recursion (module docstring)."""
    return mdr(h, g, 2.0 * dx, q0, a, beta, c, j_eff, clamp=True)


def _mdr_common(h: NDArray, a: NDArray, beta: NDArray, c: NDArray, j_eff: float) -> NDArray:
    """The line-force increment r(t) = q_j(t) - q_j(0) (N/m) every element shares while it
    stays in contact: the recursion for q - q0, which does not depend on g_j (module
    docstring), i.e. one element at g = h(0) from q = 0, never cut."""
    h = np.ascontiguousarray(h, dtype=float)
    return mdr(h, h[:1], 1.0, np.zeros(1), a, beta, c, j_eff, clamp=False)


#: An element joins the always-in-contact core when its line force stays above this share
#: of the largest initial one (a margin over the rounding of the two recursions).
CORE_MARGIN = 1e-9


def ting_force(h: NDArray, sample_rate: float, series: PronySeries, poisson: float,
               geometry: Callable[[NDArray], NDArray], *, n: int = ELEMENTS) -> NDArray:
    """P(t) (N) of the unilateral viscoelastic contact under the indentation history h(t)
    (m, sampled at sample_rate S/s), starting from the static preload at h(0) held long
    enough to have relaxed (q_j = (h0 - g_j) / ((1 - nu^2) J(inf))). See the module
    docstring; `series` the material's creep compliance (1/Pa), `geometry` the tip's f(h).

    The elements that never leave the contact (the core, x_j below the smallest contact
    radius) all follow q_j(t) = q_j(0) + r(t) with one shared r (the recursion is linear
    while q_j > 0): r is computed once and only the outer elements run the unilateral
    recursion, so the cost grows with the elements that do separate, not with all n."""
    h = np.ascontiguousarray(h, dtype=float)
    dt = 1.0 / float(sample_rate)
    dx, g = equivalent_profile(geometry, float(np.max(h)), n)
    tau = np.asarray(series.tau_i, float)
    c = -np.asarray(series.Ji, float) * (1 - poisson**2)
    a = np.exp(-dt / tau)
    beta = tau * (1 - a) / dt
    jg = (series.J0 + float(np.sum(series.Ji))) * (1 - poisson**2)
    j_eff = jg + float(np.sum(c * (1 - beta)))
    q0 = np.clip(h[0] - g, 0.0, None) / ((1 - poisson**2) * series.J0)
    r = _mdr_common(h, a, beta, c, j_eff)
    core = (h[0] - g > 0) & (q0 + float(np.min(r)) >= CORE_MARGIN * float(np.max(q0)))
    outer = ~core
    force = 2.0 * dx * (float(np.sum(q0[core])) + int(np.count_nonzero(core)) * r)
    if np.any(outer):
        force += _mdr(h, np.ascontiguousarray(g[outer]), dx, np.ascontiguousarray(q0[outer]),
                      a, beta, c, j_eff)
    return force


def creep_form_force(h: NDArray, sample_rate: float, series: PronySeries, poisson: float,
                     geometry: Callable[[NDArray], NDArray]) -> NDArray:
    """P(t) (N) the creep-form (Lee-Radok) relation gives for a periodic h(t): exact in the
    frequency domain, P(w) = F{f(h)}(w) / ((1 - nu^2) J*(w)), the mean from J(inf)."""
    f = geometry(np.asarray(h, float))
    w = 2 * np.pi * np.fft.rfftfreq(f.size, 1.0 / float(sample_rate))
    js = series.complex_compliance(w)
    spec = np.fft.rfft(f - f.mean()) / ((1 - poisson**2) * js)
    spec[0] = 0.0
    return f.mean() / ((1 - poisson**2) * series.J0) + np.fft.irfft(spec, f.size)


def receding_bias(h: NDArray, sample_rate: float, copy_length: int, series: PronySeries,
                  poisson: float, geometry: Callable[[NDArray], NDArray],
                  estimate: Callable[[NDArray, NDArray], tuple[NDArray, NDArray]]
                  ) -> tuple[NDArray, NDArray]:
    """(freq Hz, b(w)): the creep-form estimator's bias J*_ting / J*_creep on this drive (the
    measured h(t) over whole copies, `copy_length` samples each; the first copy settles the
    unilateral contact's memory and is left out; only its last SETTLE_TAUS longest
    retardation times are run). estimate(force, h) -> (freq, J*) is the estimator the
    measurement used."""
    h = np.asarray(h, float)
    # the settling run needs only as long as the material's memory: the start (relaxed at
    # the preload) is forgotten as exp(-t / tau_max), to exp(-SETTLE_TAUS) ~ 1e-17
    settle = min(copy_length, int(np.ceil(SETTLE_TAUS * float(np.max(series.tau_i))
                                          * float(sample_rate))))
    p_ting = ting_force(h[copy_length - settle:], sample_rate, series, poisson, geometry)
    keep = slice(copy_length, (h.size // copy_length) * copy_length)
    hk = h[keep]
    p_ting = np.concatenate([np.zeros(copy_length - settle), p_ting])
    p_creep = creep_form_force(hk, sample_rate, series, poisson, geometry)
    f_t, j_t = estimate(p_ting[keep], hk)
    f_c, j_c = estimate(p_creep, hk)
    if f_t.shape != f_c.shape:
        raise ValueError("the two estimates have different frequency grids")
    return f_t, j_t / j_c

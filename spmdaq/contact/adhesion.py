"""Adhesion: DMT (Derjaguin-Muller-Toporov, a constant attraction F_ad while in contact), and
the JKR-DMT transition by the Tabor parameter (below).

DMT:

The sample carries the applied load plus the adhesive pull, P_contact = P_applied + F_ad, and
the tip leaves the surface on retract when the applied load reaches -F_ad (the pull-off
force). Pure functions, SI units (N, m).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["DMT_LIMIT", "JKR_LIMIT", "MAUGIS_PER_TABOR", "Z0", "contact_force",
           "adhesive_stiffness_ratio", "jkr_contact_radius", "jkr_indentation",
           "jkr_stiffness_ratio", "maugis_dugdale", "pull_off_coefficient",
           "pull_off_coefficients", "pull_off_force",
           "tabor_parameter", "transition_weight", "work_of_adhesion"]

SMOOTH = 9  # samples of the moving average before the minimum is taken
NOISE_SIGMAS = 5.0  # the smoothed free noise is taken to reach this many sigmas ...
DIP_OVER_NOISE = 1.5  # ... and a pull-off dip must be this much deeper than that reach


def contact_force(applied_force: ArrayLike, adhesion_force: float) -> np.ndarray:
    """Force the sample carries (N): applied tip-sample force + the DMT adhesion (N, >= 0)."""
    return np.asarray(applied_force, dtype=float) + float(adhesion_force)


def pull_off_force(deflection_m: ArrayLike, spring_constant: float, *,
                   baseline_fraction: float = 0.25) -> float:
    """Pull-off force (N, >= 0) of a retract curve: k times the depth of the deflection minimum
    below the free baseline (the median of the last `baseline_fraction` of the retract, where
    the tip is free). deflection_m in m, in time order from contact to free."""
    d = np.asarray(deflection_m, dtype=float)
    if d.ndim != 1 or d.size < 20:
        raise ValueError("a retract curve needs at least 20 points")
    n = max(int(baseline_fraction * d.size), 5)
    base = float(np.median(d[-n:]))
    # a light moving average keeps the minimum of the noise from deepening the dip
    smooth = np.convolve(d, np.ones(SMOOTH) / SMOOTH, mode="valid")
    depth = base - float(np.min(smooth))
    # a dip no deeper than the smoothed free noise reaches is no adhesion: the threshold is
    # taken on the smoothed free part itself (a resonant lever's thermal noise is narrow-band,
    # so the moving average suppresses it far more than white noise)
    free = smooth[-max(n - SMOOTH, 5):] - base
    noise = 1.4826 * float(np.median(np.abs(free - np.median(free))))
    reach = max(float(np.max(np.abs(free))), NOISE_SIGMAS * noise)
    return float(spring_constant * depth) if depth > DIP_OVER_NOISE * reach else 0.0


# ---------------------------------------------------------------------------------------------
# Beyond DMT: the JKR-DMT transition (Tabor / Maugis parameter), pure functions, SI units.
#
# Tabor (1977): mu = (R w^2 / (E*^2 z0^3))^(1/3), with R the tip radius (m), w the work of
# adhesion (J/m^2), E* = E / (1 - nu^2) the sample's contact modulus (Pa; a rigid tip) and z0
# the equilibrium separation (m, ~0.3 nm). Maugis (1992): lambda = 1.1570 mu. DMT applies for
# lambda < 0.1, JKR above ~5 (Johnson & Greenwood, J. Colloid Interface Sci. 192, 326 (1997)).
# Pull-off: F_c = chi pi w R with chi(lambda) from 2 (DMT) to 1.5 (JKR), from Maugis-Dugdale
# (Maugis, J. Colloid Interface Sci. 150, 243 (1992), Eqs. 6.17-6.18): with m = c/a (the edge
# of the cohesive zone over the contact radius), u = sqrt(m^2 - 1), A = a (K / (pi w R^2))^(1/3)
# and P_ = P / (pi w R), delta_ = delta (K^2 / (pi^2 w^2 R))^(1/3):
#     (lambda A^2 / 2) (u + (m^2 - 2) atan u) + (4 lambda^2 A / 3) (u atan u - m + 1) = 1
#     P_ = A^3 - lambda A^2 (u + m^2 atan u),   delta_ = A^2 - (4/3) A lambda u;
# the load-controlled pull-off is the minimum of P_ over m. Between the limits the adhesive
# change of the small-signal stiffness is taken as (2 - chi) / (2 - 1.5) of JKR's (0 for DMT,
# whose constant attraction changes no stiffness): an interpolation, stated as such.
# JKR (Johnson, Kendall & Roberts 1971) for a paraboloid, parametric in the contact radius a,
# K = 4 E* / 3: P = K a^3 / R - sqrt(6 pi w K a^3), h = a^2 / R - (2/3) sqrt(6 pi w a / K).
# ---------------------------------------------------------------------------------------------

#: Equilibrium separation z0 (m) of the Tabor parameter (a typical 0.3 nm).
Z0 = 0.3e-9
#: Maugis' lambda per Tabor's mu (Johnson & Greenwood 1997).
MAUGIS_PER_TABOR = 1.1570
DMT_LIMIT, JKR_LIMIT = 0.1, 5.0  # Maugis lambda below which DMT, above which JKR holds


def tabor_parameter(tip_radius: float, work_of_adhesion: float, contact_modulus: float,
                    z0: float = Z0) -> float:
    """Tabor's mu = (R w^2 / (E*^2 z0^3))^(1/3) (dimensionless); R (m), w (J/m^2), E* (Pa)."""
    r, w, e = float(tip_radius), float(work_of_adhesion), float(contact_modulus)
    if not (r > 0 and e > 0 and w >= 0 and z0 > 0):
        raise ValueError("tabor_parameter needs R > 0, E* > 0, w >= 0 and z0 > 0")
    return float((r * w * w / (e * e * z0**3)) ** (1.0 / 3.0))


def maugis_dugdale(maugis_lambda: float, u: ArrayLike) -> tuple[np.ndarray, ...]:
    """Maugis-Dugdale's solution, parametric in u = sqrt(m^2 - 1) > 0: (A, P_, delta_), the
    dimensionless contact radius, load and indentation defined above."""
    lam = float(maugis_lambda)
    uu = np.asarray(u, dtype=float)
    m2 = 1.0 + uu * uu
    at = np.arctan(uu)
    c2 = 0.5 * lam * (uu + (m2 - 2.0) * at)
    c1 = 4.0 * lam * lam / 3.0 * (uu * at - np.sqrt(m2) + 1.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        a = 2.0 / (c1 + np.sqrt(c1 * c1 + 4.0 * c2))  # the positive root of c2 A^2 + c1 A = 1
        p = a**3 - lam * a * a * (uu + m2 * at)
        d = a * a - 4.0 / 3.0 * a * lam * uu
    return a, p, d


#: chi(lambda) tabulated (`tools/pull_off_table.py`, `_pull_off_exact` at every node): its
#: value and d chi / d log10 lambda on a uniform grid of PULL_OFF_PER_DECADE nodes per decade
#: of log10 lambda over PULL_OFF_RANGE, read between the nodes by cubic Hermite interpolation.
#: Against the minimisation: within 3e-10 for lambda in [1e-4, 10^2.5], within 2e-9 on
#: [1e-6, 1e-4], where the load is flat to rounding and the minimisation's own value scatters
#: by ~2e-10 (tests/test_contact.py). Beyond 10^2.5 the minimisation itself (its minimum is
#: rounding noise there, 1e-5 of chi at 5e5, and chi is 1.5 to 2e-6).
PULL_OFF_TABLE = Path(__file__).with_name("pull_off_chi.npz")
PULL_OFF_RANGE = (-6.0, 2.5)
PULL_OFF_PER_DECADE = 100


def pull_off_grid() -> np.ndarray:
    """The table's nodes, log10 lambda."""
    lo, hi = PULL_OFF_RANGE
    return np.linspace(lo, hi, int(round((hi - lo) * PULL_OFF_PER_DECADE)) + 1)


def _pull_off_exact(maugis_lambda: float) -> float:
    """chi(lambda) by minimising Maugis-Dugdale's load over log u: the 4001-point grid's
    minimum, then scipy's bounded Brent search between its neighbours (xatol 1e-10)."""
    lam = float(maugis_lambda)
    if lam <= 1e-6:
        return 2.0
    if lam >= 1e6:
        return 1.5
    u = np.geomspace(1e-9, 1e9, 4001)
    _, p, _ = maugis_dugdale(lam, u)
    i = int(np.nanargmin(p))
    lo, hi = np.log(u[max(i - 1, 0)]), np.log(u[min(i + 1, u.size - 1)])
    from scipy.optimize import minimize_scalar

    best = minimize_scalar(lambda x: float(maugis_dugdale(lam, np.exp(x))[1]),
                           bounds=(lo, hi), method="bounded",
                           options={"xatol": 1e-10})
    return float(-min(best.fun, p[i]))


@functools.lru_cache(maxsize=1)
def _pull_off_table() -> tuple[np.ndarray, np.ndarray]:
    with np.load(PULL_OFF_TABLE) as z:
        x, chi, slope = z["log10_lambda"], z["chi"], z["dchi_dlog10"]
    if not np.array_equal(x, pull_off_grid()):
        raise RuntimeError(f"{PULL_OFF_TABLE.name} was made on another grid: run "
                           "tools/pull_off_table.py")
    chi.setflags(write=False)
    slope.setflags(write=False)
    return chi, slope


def pull_off_coefficients(maugis_lambda: ArrayLike) -> np.ndarray:
    """chi in F_c = chi pi w R for each Maugis lambda (dimensionless, >= 0; array of any
    shape): the minimum of Maugis-Dugdale's load, 2 at lambda -> 0 (DMT), 1.5 as lambda ->
    inf (JKR); DMT and JKR taken outside [1e-6, 1e6]; the table (PULL_OFF_TABLE, its accuracy
    stated there) up to 10^2.5, the minimisation above. Raises ValueError for a negative or
    non-finite lambda."""
    lam = np.asarray(maugis_lambda, dtype=float)
    if not np.all(np.isfinite(lam)) or np.any(lam < 0):
        raise ValueError("Maugis lambda must be finite and >= 0")
    out = np.where(lam <= 1e-6, 2.0, 1.5)
    lo, hi = PULL_OFF_RANGE
    tab = (lam > 1e-6) & (lam <= 10.0**hi)
    if np.any(tab):
        chi, slope = _pull_off_table()
        step = 1.0 / PULL_OFF_PER_DECADE
        s = (np.log10(lam[tab]) - lo) * PULL_OFF_PER_DECADE
        i = np.clip(np.floor(s).astype(np.intp), 0, chi.size - 2)
        t = s - i
        u = 1.0 - t
        out[tab] = ((1.0 + 2.0 * t) * u * u * chi[i] + t * u * u * step * slope[i]
                    + t * t * (3.0 - 2.0 * t) * chi[i + 1] - t * t * u * step * slope[i + 1])
    for k in np.flatnonzero((lam > 10.0**hi) & (lam < 1e6)):
        out.flat[k] = _pull_off_exact(float(lam.flat[k]))
    return out


def pull_off_coefficient(maugis_lambda: float) -> float:
    """chi in F_c = chi pi w R: the minimum of Maugis-Dugdale's load, 2 at lambda -> 0 (DMT),
    1.5 as lambda -> inf (JKR); DMT and JKR taken outside [1e-6, 1e6]
    (`pull_off_coefficients` of one lambda, the same bits)."""
    return float(pull_off_coefficients(np.array([float(maugis_lambda)]))[0])


def transition_weight(maugis_lambda: float) -> float:
    """(2 - chi(lambda)) / 0.5 in [0, 1]: 0 for DMT, 1 for JKR (see the section comment)."""
    return float(min(max((2.0 - pull_off_coefficient(maugis_lambda)) / 0.5, 0.0), 1.0))


def work_of_adhesion(pull_off: float, tip_radius: float, contact_modulus: float,
                     z0: float = Z0) -> tuple[float, float]:
    """(w in J/m^2, Maugis lambda) consistent with a measured pull-off force (N, >= 0), tip
    radius R (m) and contact modulus E* (Pa): the fixed point of w = F_c / (chi(lambda) pi R),
    lambda = 1.157 mu(R, w, E*) (chi between 1.5 and 2 and slowly varying: it contracts)."""
    f = float(pull_off)
    if f <= 0:
        return 0.0, 0.0
    chi = 1.75
    lam = 0.0
    for _ in range(100):
        w = f / (chi * np.pi * float(tip_radius))
        lam = MAUGIS_PER_TABOR * tabor_parameter(tip_radius, w, contact_modulus, z0)
        new = pull_off_coefficient(lam)
        if abs(new - chi) < 1e-10:
            break
        chi = new
    return float(f / (chi * np.pi * float(tip_radius))), float(lam)


def jkr_contact_radius(load: ArrayLike, *, tip_radius: float, work_of_adhesion: float,
                       contact_modulus: float) -> np.ndarray:
    """JKR contact radius a (m) at the load P (N, the applied force; >= -F_c on the stable
    branch): a^3 = (R/K) (P + 3 pi w R + sqrt(6 pi w R P + (3 pi w R)^2)), K = 4 E*/3."""
    r, w = float(tip_radius), float(work_of_adhesion)
    kk = 4.0 * float(contact_modulus) / 3.0
    p = np.asarray(load, dtype=float)
    c = 3.0 * np.pi * w * r
    disc = np.clip(2.0 * c * p + c * c, 0.0, None)
    return np.cbrt(r / kk * (p + c + np.sqrt(disc)))


def jkr_indentation(contact_radius: ArrayLike, *, tip_radius: float, work_of_adhesion: float,
                    contact_modulus: float) -> np.ndarray:
    """JKR indentation h (m) at the contact radius a (m): a^2/R - (2/3) sqrt(6 pi w a / K)."""
    a = np.asarray(contact_radius, dtype=float)
    kk = 4.0 * float(contact_modulus) / 3.0
    return a * a / float(tip_radius) - (2.0 / 3.0) * np.sqrt(
        6.0 * np.pi * float(work_of_adhesion) * a / kk)


def jkr_table(h: float, geometry: Callable, table_points: int = 4001) -> tuple:
    """The tables `jkr_stiffness_ratio` works on at the indentation h (m), for the tip's
    f(h) (m -> m^2): log-spaced depths h0 (m), f'(h0), the radius a = f'/2 (m), da/dh0 and
    f'(h); made once per indentation, shared by every modulus (and by the map kernel)."""
    h0 = np.geomspace(1e-4 * h, 4.0 * h, int(table_points))
    fp = np.gradient(geometry(h0), h0)
    a_tab = 0.5 * fp
    da_tab = np.gradient(a_tab, h0)
    fp_h = float(np.interp(h, h0, fp))
    return h0, fp, a_tab, da_tab, fp_h


def jkr_point(h: float, w: float, ei: float, table: tuple) -> tuple[float, float]:
    """(stiffness ratio, JKR contact radius in m) of `jkr_stiffness_ratio` at indentation h
    (m), work of adhesion w (J/m^2) and contact modulus ei (Pa), on its `jkr_table`."""
    h0, _, a_tab, da_tab, fp_h = table
    depth = h0 - np.sqrt(2 * np.pi * w * a_tab / ei)
    if depth[0] >= h or depth[-1] < h:
        raise ValueError(f"indentation {h * 1e9:.3g} nm is outside the JKR table")
    # the stable branch: depth increasing in h0; take the last crossing
    k = int(np.nonzero((depth[:-1] < h) & (depth[1:] >= h))[0][-1])
    x = (h - depth[k]) / (depth[k + 1] - depth[k])
    ai = a_tab[k] + x * (a_tab[k + 1] - a_tab[k])
    dai = da_tab[k] + x * (da_tab[k + 1] - da_tab[k])
    num = ei * 2 * ai - 1.5 * np.sqrt(8 * np.pi * w * ei * ai) * dai
    den = 1.0 - 0.5 * np.sqrt(2 * np.pi * w / (ei * ai)) * dai
    if den <= 0 or num <= 0:
        raise ValueError("the JKR contact is past its stable branch at this indentation")
    return num / den / (ei * fp_h), ai


def jkr_stiffness_ratio(indentation: float, *, tip_radius: float, work_of_adhesion: float,
                        contact_modulus: ArrayLike, shape: str = "paraboloid",
                        tip_half_angle_deg: float = 0.0,
                        table_points: int = 4001) -> tuple[np.ndarray, np.ndarray]:
    """(small-signal stiffness dP/dh of the JKR contact, along its equilibrium, over E* f'(h)
    of the adhesion-free contact at the same indentation h (m); the JKR contact radius a in
    m), per contact modulus E* (Pa, scalar or array; float results for a scalar).

    JKR for any axisymmetric tip (Johnson 1985; Maugis 2000): the adhesion-free contact at
    depth h0 has the radius a = f'(h0) / 2 (Sneddon: dP/dh = 2 E* a) and the load E* f(h0);
    adhesion adds a flat punch, P = E* f(h0) - sqrt(8 pi w E* a^3),
    h = h0 - sqrt(2 pi w a / E*) (for the paraboloid the parametric law above), so
    dP/dh = (E* f'(h0) - 1.5 sqrt(8 pi w E* a) a'(h0)) / (1 - 0.5 sqrt(2 pi w / (E* a))
    a'(h0)). f' and f'' come from a log-spaced table of f (table_points) and h0 by
    interpolation on it. Dimensionless ratio; 1 for w = 0."""
    from spmdaq.contact.geometry import geometry_function

    e = np.asarray(contact_modulus, dtype=float)
    scalar = e.ndim == 0
    e = np.atleast_1d(e)
    w, h = float(work_of_adhesion), float(indentation)
    f = geometry_function(shape, tip_radius=tip_radius, tip_half_angle_deg=tip_half_angle_deg)
    table = jkr_table(h, f, table_points)
    if w <= 0:
        ratio, a = np.ones_like(e), np.full_like(e, 0.5 * table[4])
    else:
        ratio, a = np.empty_like(e), np.empty_like(e)
        for i, ei in enumerate(e):
            ratio[i], a[i] = jkr_point(h, w, ei, table)
    if scalar:
        return float(ratio[0]), float(a[0])
    return ratio, a


def adhesive_stiffness_ratio(indentation: float, *, pull_off: float,
                             contact_modulus: ArrayLike, tip_radius: float,
                             shape: str = "paraboloid", tip_half_angle_deg: float = 0.0,
                             z0: float = Z0) -> dict[str, np.ndarray | float]:
    """The adhesion regime a measured pull-off force (N) implies for this tip (R in m, shape)
    on a sample of contact modulus E* (Pa, scalar or array), and what it does to the
    small-signal contact stiffness at the indentation h (m) against the constant-force DMT
    offset: {"work_of_adhesion" (J/m^2), "maugis_lambda", "tabor", "alpha" (transition
    weight, 0 DMT .. 1 JKR), "ratio": 1 + alpha (JKR ratio - 1) (dimensionless; DMT changes
    no stiffness)}, each per E*. The blend between the limits is an interpolation (section
    comment)."""
    e = np.asarray(contact_modulus, dtype=float)
    scalar = e.ndim == 0
    e = np.atleast_1d(e)
    pairs = [work_of_adhesion(pull_off, tip_radius, ei, z0) for ei in e]
    w = np.array([p[0] for p in pairs])
    lam = np.array([p[1] for p in pairs])
    alpha = np.array([transition_weight(x) if x > 0 else 0.0 for x in lam])
    ratio = np.ones_like(e)
    for i, ei in enumerate(e):
        if w[i] > 0:
            jkr, _ = jkr_stiffness_ratio(indentation, tip_radius=tip_radius,
                                         work_of_adhesion=w[i], contact_modulus=ei,
                                         shape=shape, tip_half_angle_deg=tip_half_angle_deg)
            ratio[i] = 1.0 + alpha[i] * (jkr - 1.0)
    out = {"work_of_adhesion": w, "maugis_lambda": lam, "tabor": lam / MAUGIS_PER_TABOR,
           "alpha": alpha, "ratio": ratio}
    return {k: float(v[0]) for k, v in out.items()} if scalar else out

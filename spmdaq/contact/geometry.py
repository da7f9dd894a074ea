"""Elastic geometry functions f(h) of axisymmetric rigid tips on a half-space (Sneddon 1965).

For an elastic half-space of Young's modulus E and Poisson ratio nu, the load is

    P = E / (1 - nu^2) * f(h)

with h the indentation (m) and f in m^2. Lee-Radok / Ting's creep form of the same law is
f(h(t)) = (1 - nu^2) * integral J(t - s) dP/ds ds, so in the frequency domain
F{f(h)}(w) = (1 - nu^2) J*(w) P(w). Pure functions, SI units (m, m^2, rad).

- paraboloid of apex radius R (Hertz): f = 4 sqrt(R) h^(3/2) / 3
- sphere of radius R (Sneddon's exact law, no small-indentation approximation): with the
  contact radius a, h = (a / 2) ln((R + a) / (R - a)) and
  f = ((a^2 + R^2) / 2) ln((R + a) / (R - a)) - a R; f -> 4 sqrt(R) h^(3/2) / 3 as h -> 0
- cone of half-opening angle alpha: f = 2 tan(alpha) h^2 / pi
- sphero-cone (a cone of half-angle alpha whose apex is a spherical cap of radius R meeting
  the cone tangentially at the radius b = R cos(alpha); Briscoe, Sebastian & Adams, J. Phys.
  D 27, 1156 (1994) Eq. 4-5, as used by Briscoe, Fiori & Pelillo, J. Phys. D 31, 2395
  (1998)): for a <= b the cap is Hertz's (h = a^2 / R, f = 4 a^3 / (3 R)); for a > b

      h = (a / tan(alpha)) (pi/2 - asin(b/a)) - (a / R) (sqrt(a^2 - b^2) - a)
      f = 2 [a h - (a^2 / (2 tan(alpha))) (pi/2 - asin(b/a)) - a^3 / (3 R)
             + sqrt(a^2 - b^2) (b / (2 tan(alpha)) + (a^2 - b^2) / (3 R))]

  (Sneddon's general punch integrals for that profile); the transition depth is
  h_b = b^2 / R = R cos^2(alpha), and f -> the cone's law for h >> h_b.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from spmdaq.contact.pyramid import pyramid3_f, pyramid4_f

__all__ = ["TABLE_POINTS", "TIP_SHAPES", "TabulatedLaw", "TipShape", "cone_f",
           "geometry_function", "geometry_log_slopes", "paraboloid_f", "sphere_contact_radius",
           "sphere_f", "sphero_cone_contact_radius", "sphero_cone_f",
           "sphero_cone_transition_depth", "tip_shape"]


def _h(h: ArrayLike) -> NDArray:
    return np.clip(np.asarray(h, dtype=float), 0.0, None)


def paraboloid_f(h: ArrayLike, *, tip_radius: float) -> NDArray:
    """Hertz paraboloid: f = 4 sqrt(R) h^1.5 / 3 (m^2), h and R in m (h < 0 counts as 0)."""
    return 4.0 * np.sqrt(float(tip_radius)) / 3.0 * _h(h) ** 1.5


def sphere_contact_radius(h: ArrayLike, *, tip_radius: float) -> NDArray:
    """Contact radius a (m) of a rigid sphere of radius R (m) at indentation h (m) (Sneddon):
    the root of h = (a/2) ln((R + a)/(R - a)), 0 <= a < R, by safeguarded Newton iteration
    (vectorised; each depth stops when its step is below 1e-13 a / R)."""
    r = float(tip_radius)
    hh = _h(h)
    u = np.clip(np.sqrt(hh / r), 0.0, 0.999)  # a/R, Hertz start
    x = hh / r
    u, x = u.reshape(-1).copy(), x.reshape(-1)
    act = np.arange(u.size)  # the depths still iterating: each stops once converged
    for _ in range(60):
        ua, xa = u[act], x[act]
        lg = np.log1p(ua) - np.log1p(-ua)
        g = 0.5 * ua * lg - xa
        dg = 0.5 * lg + ua / (1.0 - ua * ua)
        with np.errstate(divide="ignore", invalid="ignore"):
            step = np.where(dg > 0, g / dg, 0.0)
        u_new = np.clip(ua - step, 0.0, 1.0 - 1e-12)
        u_new = np.where(u_new <= 0, 0.5 * ua, u_new)
        u[act] = u_new
        act = act[np.abs(u_new - ua) > 1e-15 + 1e-13 * ua]
        if act.size == 0:
            break
    return np.where(hh > 0, u.reshape(hh.shape) * r, 0.0)


def sphere_f(h: ArrayLike, *, tip_radius: float) -> NDArray:
    """Sneddon's exact sphere law (m^2): f = ((a^2 + R^2)/2) ln((R+a)/(R-a)) - a R."""
    r = float(tip_radius)
    a = sphere_contact_radius(h, tip_radius=r)
    u = a / r
    lg = np.log1p(u) - np.log1p(-u)
    # written in u = a/R; the small-u limit 4 u^3/3 R^2 is reached without cancellation
    small = u < 1e-3
    exact = r * r * (0.5 * (u * u + 1.0) * lg - u)
    series = r * r * (4.0 / 3.0 * u**3 + 4.0 / 15.0 * u**5)
    return np.where(small, series, exact)


def cone_f(h: ArrayLike, *, tip_half_angle_deg: float) -> NDArray:
    """Sneddon's cone (m^2): f = 2 tan(alpha) h^2 / pi, alpha the half-opening angle."""
    return 2.0 * np.tan(np.deg2rad(float(tip_half_angle_deg))) / np.pi * _h(h) ** 2


def sphero_cone_transition_depth(*, tip_radius: float, tip_half_angle_deg: float) -> float:
    """Depth h_b = R cos^2(alpha) (m) at which the contact edge leaves the spherical cap."""
    return float(tip_radius) * np.cos(np.deg2rad(float(tip_half_angle_deg))) ** 2


def sphero_cone_contact_radius(h: ArrayLike, *, tip_radius: float,
                               tip_half_angle_deg: float) -> NDArray:
    """Contact radius a (m) of the sphero-cone at indentation h (m): sqrt(R h) on the cap,
    beyond the transition the root of Briscoe's h(a) (Eq. 4). The root is sought in
    s = sqrt(a^2 - b^2), b = R cos(alpha), where h is smooth and convex (in a its slope is
    infinite at the transition):

        h(s) = a cot(alpha) atan2(s, b) + a b^2 / ((a + s) R),   a = sqrt(b^2 + s^2)
        dh/ds = (s cot(alpha) atan2(s, b) + b cot(alpha)) / a - (b^2 / (a + s))^2 / (a R)

    (a - s written as b^2 / (a + s), without cancellation). Newton's iteration starts from
    the smaller of two upper bounds of s (the tangent at the transition, slope
    cot(alpha) - cos(alpha), and the cone's asymptote h = (pi/2) a cot(alpha) - b cot(alpha)
    + b^2 / (2 R)), so it descends monotonically; bisection where a step would leave the
    bracket; vectorised, each depth stops once its step is below 1e-14 a and its residual
    below 1e-12 h (a's error is then ~1e-16 relative)."""
    r = float(tip_radius)
    alpha = np.deg2rad(float(tip_half_angle_deg))
    b = r * np.cos(alpha)
    cot = 1.0 / np.tan(alpha)
    hh = _h(h)
    shape = hh.shape
    hh = hh.reshape(-1)
    hb = b * b / r
    cap = np.sqrt(r * hh)
    deep = hh > hb
    if not np.any(deep):
        return cap.reshape(shape)
    x = hh[deep]
    s_tangent = (x - hb) / (cot - b / r)
    a_cone = (x + b * cot - 0.5 * b * b / r) / (0.5 * np.pi * cot)
    s = np.minimum(s_tangent, np.sqrt(np.clip(a_cone * a_cone - b * b, 0.0, None)))
    s = np.where(s > 0, s, s_tangent)
    lo, hi = np.zeros_like(x), s_tangent.copy()
    act = np.arange(x.size)  # the depths still iterating: each stops once converged
    for _ in range(200):
        ss, xx, ls, hs = s[act], x[act], lo[act], hi[act]
        a = np.sqrt(b * b + ss * ss)
        theta = np.arctan2(ss, b)
        gap = b * b / (a + ss)
        g = a * cot * theta + a * gap / r - xx
        ls = np.where(g < 0, ss, ls)
        hs = np.where(g > 0, ss, hs)
        with np.errstate(divide="ignore", invalid="ignore"):
            nxt = ss - g / ((ss * cot * theta + b * cot) / a - gap * gap / (a * r))
        bad = ~np.isfinite(nxt) | (nxt < ls) | (nxt > hs)
        nxt = np.where(bad, 0.5 * (ls + hs), nxt)
        done = (np.abs(nxt - ss) <= 1e-14 * a) & (np.abs(g) <= 1e-12 * xx)
        s[act], lo[act], hi[act] = nxt, ls, hs
        act = act[~done]
        if act.size == 0:
            break
    out = cap.copy()
    out[deep] = np.sqrt(b * b + s * s)
    return out.reshape(shape)


def sphero_cone_f(h: ArrayLike, *, tip_radius: float, tip_half_angle_deg: float) -> NDArray:
    """Briscoe's blunted (sphero-) cone law f(h) (m^2), see the module docstring."""
    r = float(tip_radius)
    alpha = np.deg2rad(float(tip_half_angle_deg))
    b = r * np.cos(alpha)
    cot = 1.0 / np.tan(alpha)
    hh = _h(h)
    a = sphero_cone_contact_radius(hh, tip_radius=r, tip_half_angle_deg=tip_half_angle_deg)
    hertz = 4.0 * a**3 / (3.0 * r)
    root = np.sqrt(np.clip(a * a - b * b, 0.0, None))
    arc = 0.5 * np.pi - np.arcsin(np.clip(np.divide(b, a, out=np.ones_like(a), where=a > 0),
                                          0.0, 1.0))
    blunt = 2.0 * (a * hh - 0.5 * a * a * cot * arc - a**3 / (3.0 * r)
                   + root * (0.5 * b * cot + (a * a - b * b) / (3.0 * r)))
    return np.where(a <= b, hertz, blunt)


@dataclass(frozen=True)
class TipShape:
    """Frozen spec of one tip shape: key, the parameters it takes (config names, SI units) and
    f(h, **params) in m^2. Registered once in TIP_SHAPES."""

    key: str
    params: tuple[str, ...]
    units: dict[str, str] = field(hash=False, compare=False)
    f: Callable[..., NDArray] = field(hash=False, compare=False)
    reference: str = ""

    def __call__(self, h: ArrayLike, **params: float) -> NDArray:
        return self.f(h, **{k: params[k] for k in self.params})


TIP_SHAPES: dict[str, TipShape] = {
    s.key: s for s in (
        TipShape("paraboloid", ("tip_radius",), {"tip_radius": "m"}, paraboloid_f,
                 "Hertz (1881)"),
        TipShape("sphere", ("tip_radius",), {"tip_radius": "m"}, sphere_f,
                 "Sneddon, Int. J. Eng. Sci. 3, 47 (1965), Eq. 6.13-6.14"),
        TipShape("cone", ("tip_half_angle_deg",), {"tip_half_angle_deg": "deg"}, cone_f,
                 "Sneddon, Int. J. Eng. Sci. 3, 47 (1965), Eq. 6.4"),
        TipShape("pyramid3", ("tip_half_angle_deg",), {"tip_half_angle_deg": "deg"},
                 pyramid3_f, "Bilodeau, J. Appl. Mech. 59, 519 (1992); half angle to face"),
        TipShape("pyramid4", ("tip_half_angle_deg",), {"tip_half_angle_deg": "deg"},
                 pyramid4_f, "Bilodeau, J. Appl. Mech. 59, 519 (1992); half angle to face"),
        TipShape("sphero_cone", ("tip_radius", "tip_half_angle_deg"),
                 {"tip_radius": "m", "tip_half_angle_deg": "deg"}, sphero_cone_f,
                 "Briscoe, Sebastian & Adams, J. Phys. D 27, 1156 (1994), Eq. 4-5; Briscoe, "
                 "Fiori & Pelillo, J. Phys. D 31, 2395 (1998)"),
    )
}


def tip_shape(key: str) -> TipShape:
    """The registered TipShape called `key`; ValueError naming the choices otherwise."""
    try:
        return TIP_SHAPES[key]
    except KeyError:
        raise ValueError(f"unknown tip shape {key!r}: one of {sorted(TIP_SHAPES)}") from None


def geometry_function(shape: str, *, tip_radius: float = 0.0,
                      tip_half_angle_deg: float = 0.0) -> Callable[[ArrayLike], NDArray]:
    """f(h) (m -> m^2) of the named shape with its parameters bound."""
    spec = tip_shape(shape)
    values = {"tip_radius": tip_radius, "tip_half_angle_deg": tip_half_angle_deg}
    for p in spec.params:
        if not np.isfinite(values[p]) or values[p] <= 0:
            raise ValueError(f"tip shape {shape!r} needs {p} > 0, got {values[p]!r}")
    bound = {p: values[p] for p in spec.params}
    return lambda h: spec.f(h, **bound)


def geometry_log_slopes(shape: str, h: float, *, tip_radius: float = 0.0,
                        tip_half_angle_deg: float = 0.0, rel_step: float = 1e-4) -> dict:
    """Logarithmic sensitivities of the tip law at the working depth h (m), by central
    differences of f: {"h": d ln f / d ln h, "h2": d ln f'(h) / d ln h (the small-signal
    stiffness f'), "tip_radius": d ln f' / d ln R, "tip_half_angle_deg": d ln f' / d ln alpha}
    (dimensionless; a parameter the shape does not take has 0). Paraboloid: 1.5, 0.5, 0.5;
    cone: 2, 1, alpha / (sin(alpha) cos(alpha))."""
    spec = tip_shape(shape)
    base = {"tip_radius": float(tip_radius), "tip_half_angle_deg": float(tip_half_angle_deg)}
    e = float(rel_step)
    up, dn = 1 + e, 1 - e

    def law(hh: NDArray, **kw: float) -> NDArray:  # f at the depths hh, one call per law
        p = {**base, **kw}
        return np.asarray(spec.f(hh, **{k: p[k] for k in spec.params}), dtype=float)

    def fp(f_up: NDArray, f_dn: NDArray, hh: NDArray) -> NDArray:  # central difference of f
        return (f_up - f_dn) / (2 * e * hh)

    h = float(h)
    # the base law at h, h(1 +- e) and h(1 +- e)(1 +- e) (f'(h(1 +- e)) for "h2"), at once
    hs = np.array([h, h * up, h * dn, h * up * up, h * up * dn, h * dn * up, h * dn * dn])
    f0, f_hi, f_lo, f_uu, f_ud, f_du, f_dd = law(hs)
    out = {"h": (np.log(f_hi) - np.log(f_lo)) / (2 * e) if f0 > 0 else float("nan"),
           "h2": (np.log(fp(f_uu, f_ud, h * up)) - np.log(fp(f_du, f_dd, h * dn))) / (2 * e)}
    pair = np.array([h * up, h * dn])
    for p in ("tip_radius", "tip_half_angle_deg"):
        if p in spec.params:
            hi_p, lo_p = law(pair, **{p: base[p] * up}), law(pair, **{p: base[p] * dn})
            out[p] = (np.log(fp(hi_p[0], hi_p[1], h)) - np.log(fp(lo_p[0], lo_p[1], h))) / (2 * e)
        else:
            out[p] = 0.0
    return {k: float(v) for k, v in out.items()}


#: Default points of a `TabulatedLaw`.
TABLE_POINTS = 20001


class TabulatedLaw:
    """A tip law f(h) (m -> m^2) tabulated on `points` equally spaced depths of [0, top]
    (m) and interpolated linearly, by direct indexing (no search: ~10x np.interp on 10^5
    samples); h < 0 counts as 0, h > top gets the exact law. The laws that solve for the
    contact radius (sphere, sphero-cone: safeguarded Newton per sample) cost ~5 us per
    sample exactly; the table costs that once per point of the table.

    Accuracy (linear interpolation, step D = top / (points - 1)): |error| <= D^2 |f''| / 8,
    i.e. a relative error <= (h^2 |f''| / f) (D / h)^2 / 8 <= 0.25 (D / h)^2 for these laws
    (h^2 |f''| / f = 3/4 for Hertz, 2 for a cone or pyramid, in between for the
    sphero-cone; the sphere's grows as the contact radius nears R, h >~ R / 2), and on the
    first step of a Hertz cap an absolute error <= 0.15 (D / top)^1.5 f(top). With the
    default 20001 points: <= 2e-6 relative for h >= top / 50, <= 3e-9 for h >= top / 2,
    <= 6e-8 f(top) absolute anywhere (tests/test_analysis_speed_equivalence.py checks
    it against the exact laws)."""

    def __init__(self, law: Callable[[ArrayLike], NDArray], top: float,
                 points: int = TABLE_POINTS) -> None:
        if not (np.isfinite(top) and top > 0) or points < 2:
            raise ValueError(f"a table needs top > 0 m and >= 2 points, got {top!r}, {points}")
        self.law, self.top, self.points = law, float(top), int(points)
        self.grid = np.linspace(0.0, self.top, self.points)
        self.table = np.asarray(law(self.grid), dtype=float)
        self._slope = np.diff(self.table)
        self._inv_step = (self.points - 1) / self.top

    def __call__(self, h: ArrayLike) -> NDArray:
        x = np.clip(np.asarray(h, dtype=float), 0.0, None)
        u = x * self._inv_step
        # clipped both ways: a NaN depth gets a valid index and stays NaN through u - i
        with np.errstate(invalid="ignore"):
            i = np.clip(u.astype(np.intp), 0, self.points - 2)
        out = self.table[i] + (u - i) * self._slope[i]
        over = x > self.top
        if np.any(over):
            out = np.array(out, dtype=float)
            out[over] = self.law(x[over])
        return out

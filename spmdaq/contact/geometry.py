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
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["TIP_SHAPES", "TipShape", "cone_f", "geometry_function", "paraboloid_f",
           "sphere_contact_radius", "sphere_f", "tip_shape"]


def _h(h: ArrayLike) -> NDArray:
    return np.clip(np.asarray(h, dtype=float), 0.0, None)


def paraboloid_f(h: ArrayLike, *, tip_radius: float) -> NDArray:
    """Hertz paraboloid: f = 4 sqrt(R) h^1.5 / 3 (m^2), h and R in m (h < 0 counts as 0)."""
    return 4.0 * np.sqrt(float(tip_radius)) / 3.0 * _h(h) ** 1.5


def sphere_contact_radius(h: ArrayLike, *, tip_radius: float) -> NDArray:
    """Contact radius a (m) of a rigid sphere of radius R (m) at indentation h (m) (Sneddon):
    the root of h = (a/2) ln((R + a)/(R - a)), 0 <= a < R, by safeguarded Newton iteration."""
    r = float(tip_radius)
    hh = _h(h)
    u = np.clip(np.sqrt(hh / r), 0.0, 0.999)  # a/R, Hertz start
    x = hh / r
    for _ in range(60):
        lg = np.log1p(u) - np.log1p(-u)
        g = 0.5 * u * lg - x
        dg = 0.5 * lg + u / (1.0 - u * u)
        with np.errstate(divide="ignore", invalid="ignore"):
            step = np.where(dg > 0, g / dg, 0.0)
        u_new = np.clip(u - step, 0.0, 1.0 - 1e-12)
        u_new = np.where(u_new <= 0, 0.5 * u, u_new)
        if np.all(np.abs(u_new - u) <= 1e-15 + 1e-13 * u):
            u = u_new
            break
        u = u_new
    return np.where(hh > 0, u * r, 0.0)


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

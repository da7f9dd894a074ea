"""Tip radius (and half angle) from force curves at several loads on a reference elastomer.

A nearly elastic reference of certified Young's modulus E (Poisson ratio nu) is indented
along extension curves to several maximum loads. With the calibrated spring constant k,
deflection d (m) and z travel z (m, rising towards the sample), the indentation is
h = z - z_c - d and the elastic law of the tip (`spmdaq.contact.geometry`, Sneddon's and
Briscoe's laws) gives

    k d = E / (1 - nu^2) f(h; R, alpha).

All curves are fitted together by least squares in deflection: one tip (R, and alpha for a
sphero-cone; alpha only for a cone) and one contact point z_c per curve. The loads must reach
beyond the cap for the half angle to be seen (a sphero-cone's transition depth is
R cos^2(alpha)).

The result is relative to the certificate: R scales as E^-2 on the cap (the cap's law is
E sqrt(R)), tan(alpha) as E^-1 on the cone, and the fit reports the sensitivity
d ln R / d ln E it found. The uncertainty has the fit's share (least-squares covariance,
inflated by the Birge ratio when the law misfits), the certificate's share, and the
sensitivities d ln R / d ln (k, invols, z scale) that carry the upstream calibrations'
uncertainties (`spmdaq.calibration.chain`). Pure numerics, SI units.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from spmdaq.contact.geometry import tip_shape

__all__ = ["FIT_FRACTION", "TipCurve", "TipFit", "tip_from_force_curves"]

#: Points of each loading branch used: from the free baseline up to this share of its rise.
FIT_FRACTION = 0.95

#: Share of the extension (by z travel, from its start) that is the free baseline.
BASELINE_FRACTION = 0.08

#: Points per curve the fit uses (block means of neighbouring samples beyond that).
MAX_POINTS = 400

#: Relative step of the sensitivity re-fits (k, invols, z scale, modulus).
SENSITIVITY_STEP = 0.01


@dataclass(frozen=True)
class TipCurve:
    """One extension curve on the reference: z (m) and deflection (m), z rising."""

    z: np.ndarray
    deflection: np.ndarray


@dataclass(frozen=True)
class TipFit:
    """Result of `tip_from_force_curves`.

    shape: the tip law fitted; tip_radius: m (NaN for a cone); tip_half_angle_deg: deg (the
    prior for a sphere or paraboloid: not fitted); *_fit_rel_std: the fit's relative standard
    uncertainty; *_certificate_rel_std: the reference certificate's share; sensitivity:
    {"tip_radius" | "tip_half_angle_deg": {"spring_constant" | "invols" | "z_sensor" |
    "modulus": d ln result / d ln input}}; contact_z: m, per curve; max_indentation: m, per
    curve; max_force: N, per curve; rms_residual: m of deflection; birge_ratio: sqrt of the
    reduced chi-square against the free baseline's noise (>= 1 inflates the fit share);
    reference_modulus: the certified E (Pa) the result is relative to; fit_correlation: the
    correlation of the fit's errors of ln R and ln alpha (a sphero-cone's radius and angle
    trade off along curves that reach just past the cap; `spmdaq.calibration.chain` carries
    it, so that the geometry function at the working depth gets the fit's real spread).
    """

    shape: str
    tip_radius: float
    tip_half_angle_deg: float
    tip_radius_fit_rel_std: float
    tip_half_angle_fit_rel_std: float
    tip_radius_certificate_rel_std: float
    tip_half_angle_certificate_rel_std: float
    sensitivity: dict[str, dict[str, float]]
    contact_z: list[float]
    max_indentation: list[float]
    max_force: list[float]
    rms_residual: float
    birge_ratio: float
    reference_modulus: float
    fitted: tuple[str, ...] = field(default=())
    fit_correlation: float = 0.0  # of the fit's ln R and ln alpha errors (both fitted)


def _prepare(curve: TipCurve) -> tuple[np.ndarray, np.ndarray, float]:
    """Loading branch (z, deflection above the free baseline) and the baseline noise (m)."""
    z = np.asarray(curve.z, dtype=float)
    d = np.asarray(curve.deflection, dtype=float)
    if z.ndim != 1 or z.shape != d.shape or z.size < 50:
        raise ValueError("each curve needs equal-length 1-D z and deflection arrays of >= 50 "
                         "samples")
    if not (np.all(np.isfinite(z)) and np.all(np.isfinite(d))):
        raise ValueError("a curve holds non-finite samples")
    if not z[-1] > z[0]:
        raise ValueError("an extension curve must run towards the sample (z rising)")
    free = z <= z[0] + BASELINE_FRACTION * (z[-1] - z[0])
    if np.count_nonzero(free) < 10:
        raise ValueError("a curve has fewer than 10 free-baseline samples")
    base = float(np.median(d[free]))
    noise = float(np.std(d[free] - np.polyval(np.polyfit(z[free], d[free], 1), z[free])))
    d = d - base
    top = int(np.argmax(d))
    rise = float(d[top])
    stop = int(np.argmax(d >= FIT_FRACTION * rise))
    if rise <= 0 or stop < 20:
        raise ValueError("a curve never reaches contact")
    z, d = z[:stop + 1], d[:stop + 1]
    m = -(-z.size // MAX_POINTS)  # block means of m samples: at most MAX_POINTS per curve
    if m > 1:
        n = z.size // m * m
        z, d = z[:n].reshape(-1, m).mean(axis=1), d[:n].reshape(-1, m).mean(axis=1)
        noise /= np.sqrt(m)
    return z, d, max(noise, 1e-15)


def _fit(curves: list[tuple[np.ndarray, np.ndarray]], *, shape: str, k: float,
         e_star: float, radius: float, half_angle: float, zc0: list[float] | None = None):
    """Joint least squares; returns (params dict, contact points, jacobian, residuals)."""
    spec = tip_shape(shape)
    fit_r = "tip_radius" in spec.params
    fit_a = "tip_half_angle_deg" in spec.params
    if zc0 is None:
        zc0 = []
        for z, d in curves:
            i = int(np.argmax(d >= 0.3 * d[-1]))
            params = {"tip_radius": radius, "tip_half_angle_deg": half_angle}
            hh = np.geomspace(1e-12, 1e-5, 400)
            ff = spec(hh, **params) * e_star / k
            h0 = float(np.interp(d[i], ff, hh))
            zc0.append(float(z[i] - d[i] - h0))
    scale = 1e-9  # contact points fitted in nm

    def unpack(p):
        j = 0
        r, a = radius, half_angle
        if fit_r:
            r = float(np.exp(p[j]))
            j += 1
        if fit_a:
            a = float(np.degrees(np.arctan(np.exp(p[j]))))
            j += 1
        return r, a, [float(x) * scale for x in p[j:]]

    def resid(p):
        r, a, zc = unpack(p)
        out = []
        for (z, d), c in zip(curves, zc, strict=True):
            h = z - c - d
            out.append(d - spec(h, tip_radius=r, tip_half_angle_deg=a) * e_star / k)
        return np.concatenate(out)

    p0 = ([np.log(radius)] if fit_r else []) + (
        [np.log(np.tan(np.radians(half_angle)))] if fit_a else []) + [c / scale for c in zc0]
    import scipy.optimize  # lazily: ~0.2 s that `spmdaq analyze` does not need
    sol = scipy.optimize.least_squares(resid, np.array(p0), x_scale="jac", method="lm",
                                       xtol=1e-12, ftol=1e-12, max_nfev=4000)
    r, a, zc = unpack(sol.x)
    return r, a, zc, sol, fit_r, fit_a


def tip_from_force_curves(curves: Sequence[TipCurve], *, spring_constant: float,
                          reference_modulus: float, reference_poisson: float,
                          reference_modulus_rel_std: float, shape: str,
                          tip_radius: float, tip_half_angle_deg: float,
                          sensitivities: bool = True) -> TipFit:
    """Fit the tip to extension curves on a reference elastomer of certified modulus.

    curves: extension curves (z travel and deflection, m) at several maximum loads;
    spring_constant: N/m (calibrated); reference_modulus: certified E, Pa;
    reference_poisson: its Poisson ratio; reference_modulus_rel_std: the certificate's
    relative standard uncertainty; shape: the tip law (`spmdaq.contact.geometry.TIP_SHAPES`);
    tip_radius (m), tip_half_angle_deg (deg): the nominal tip, the fit's start (and the
    value kept for a parameter the shape does not take). sensitivities: also re-fit with k,
    deflection, z and E perturbed by `SENSITIVITY_STEP` to give d ln result / d ln input.
    """
    if len(curves) < 1:
        raise ValueError("the tip calibration needs at least one force curve")
    for name, v in (("spring_constant", spring_constant),
                    ("reference_modulus", reference_modulus),
                    ("tip_radius", tip_radius), ("tip_half_angle_deg", tip_half_angle_deg)):
        if not np.isfinite(v) or v <= 0:
            raise ValueError(f"{name} must be > 0, got {v!r}")
    if not -1 < reference_poisson <= 0.5:
        raise ValueError(f"reference_poisson must lie in (-1, 0.5], got {reference_poisson!r}")
    prepared = [_prepare(c) for c in curves]
    data = [(z, d) for z, d, _ in prepared]
    noise = float(np.sqrt(np.mean([n**2 for _, _, n in prepared])))
    e_star = float(reference_modulus) / (1.0 - float(reference_poisson) ** 2)
    k = float(spring_constant)
    r, a, zc, sol, fit_r, fit_a = _fit(data, shape=shape, k=k, e_star=e_star,
                                       radius=tip_radius, half_angle=tip_half_angle_deg)
    if not sol.success:
        raise ValueError(f"the tip fit did not converge: {sol.message}")
    res = sol.fun
    dof = max(res.size - sol.x.size, 1)
    chi2 = float(res @ res) / dof
    birge = max(float(np.sqrt(chi2)) / noise, 1.0)
    jac = sol.jac
    # cov = s^2 (J^T J)^-1, s^2 the residual variance (a misfitting law inflates it), times
    # (1 + rho) / (1 - rho) for residuals correlated from sample to sample (lag-1 rho: the
    # lever's thermal motion in contact is low-passed, so neighbours are not independent)
    rho = float(np.clip(np.corrcoef(res[:-1], res[1:])[0, 1], 0.0, 0.99)) if res.size > 3 \
        else 0.0
    _, sv, vt = np.linalg.svd(jac, full_matrices=False)
    sv = np.maximum(sv, sv[0] * 1e-15)  # an unidentified direction: a huge, honest variance
    cov = (vt.T / sv**2) @ vt * max(chi2, noise**2) * (1 + rho) / (1 - rho)  # (J^T J)^-1 s^2
    j = 0
    r_std = a_std = corr = 0.0
    if fit_r and fit_a:  # radius and angle trade off along the curves: strongly correlated
        corr = float(np.clip(cov[0, 1] / np.sqrt(cov[0, 0] * cov[1, 1]), -1.0, 1.0))
    if fit_r:
        r_std = float(np.sqrt(cov[j, j]))  # d ln R
        j += 1
    if fit_a:
        t = np.tan(np.radians(a))
        # p = ln tan(alpha): d ln alpha = d p * tan / (alpha (1 + tan^2))
        a_std = float(np.sqrt(cov[j, j]) * t / (np.radians(a) * (1 + t * t)))
    sens: dict[str, dict[str, float]] = {"tip_radius": {}, "tip_half_angle_deg": {}}
    if sensitivities:
        eps = SENSITIVITY_STEP

        def refit(scale_k=1.0, scale_d=1.0, scale_z=1.0, scale_e=1.0):
            moved = [(z * scale_z, d * scale_d) for z, d in data]
            zc0 = [c * scale_z for c in zc]
            r2, a2, _, _, _, _ = _fit(moved, shape=shape, k=k * scale_k,
                                      e_star=e_star * scale_e, radius=r, half_angle=a,
                                      zc0=zc0)
            return r2, a2

        for name, kw in (("spring_constant", "scale_k"), ("invols", "scale_d"),
                         ("z_sensor", "scale_z"), ("modulus", "scale_e")):
            up = refit(**{kw: 1 + eps})
            dn = refit(**{kw: 1 - eps})
            den = np.log(1 + eps) - np.log(1 - eps)
            sens["tip_radius"][name] = (float((np.log(up[0]) - np.log(dn[0])) / den)
                                        if fit_r else 0.0)
            sens["tip_half_angle_deg"][name] = (float((np.log(up[1]) - np.log(dn[1])) / den)
                                                if fit_a else 0.0)
    u_e = float(reference_modulus_rel_std)
    h_max, p_max = [], []
    for (z, d), c in zip(data, zc, strict=True):
        h_max.append(float(np.max(z - c - d)))
        p_max.append(float(np.max(d)) * k)
    return TipFit(
        shape=shape, tip_radius=r if fit_r else float("nan"), tip_half_angle_deg=a,
        tip_radius_fit_rel_std=r_std, tip_half_angle_fit_rel_std=a_std,
        tip_radius_certificate_rel_std=abs(sens["tip_radius"].get("modulus", -2.0)) * u_e
        if fit_r else 0.0,
        tip_half_angle_certificate_rel_std=abs(sens["tip_half_angle_deg"].get("modulus", 0.0))
        * u_e if fit_a else 0.0,
        sensitivity=sens, contact_z=zc, max_indentation=h_max, max_force=p_max,
        rms_residual=float(np.sqrt(chi2)), birge_ratio=birge,
        reference_modulus=float(reference_modulus),
        fitted=tuple(p for p, on in (("tip_radius", fit_r), ("tip_half_angle_deg", fit_a))
                     if on), fit_correlation=corr)

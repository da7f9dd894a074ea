"""The map's per-pixel analysis batched over a chunk of pixels (pure numerics, no I/O).

`analyze_chunk` gives, for every pixel of a chunk, exactly what
`spmdaq.maps.pixel.analyze_pixel` (the single-point `analyze_point`, pixel by pixel)
gives: the same floating-point operations on the same numbers, so the same bits (a test
holds them equal). It runs `spmdaq.analysis.point._analyze` step for step over the chunk,
stage by stage for all its pixels, and shares or batches what a chunk has in common:

- once per chunk: the reference site's contact point, the calibration chain (the same for
  every pixel);
- batched over the chunk: the adhesion regime's stiffness correction of every spectrum
  (three spectra per pixel; it was the single point's costliest step on an adhesive sample,
  ~60 ms per spectrum, until chi(lambda) came from a table): the work-of-adhesion fixed
  points of all pixels' contact moduli run
  in lock-step, their Maugis-Dugdale pull-off coefficients read from the table for all of
  them at once (`spmdaq.contact.adhesion.pull_off_coefficients`, which the single point's
  `pull_off_coefficient` reads one at a time);
- per pixel, through the single point's own code (so a change there is followed): the
  spectra (`_Spectrum`, whose nominal stage also serves the budget's moved resonance and
  Q), the model fits, the receding-contact correction, the uncertainty budget.

Bit-for-bit rather than "to rounding" because the map's second Prony fit (after the
receding-contact correction) can turn a 1e-13 change of its input into 1e-8 of its
parameters. A pixel that fails anywhere in the batch is analysed again by the per-pixel
function, so its status line is the single point's. SI units (m, N, s, Hz, Pa, 1/Pa).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from spmdaq.analysis.bands import log_bands
from spmdaq.analysis.models import fit_model, refit_model
from spmdaq.analysis.point import (
    ADHESION_GRID,
    RECEDING_CORRECTION_SHARE,
    RECEDING_UNCORRECTED,
    AnalysisSettings,
    CaptureLayout,
    PointCalibration,
    SiteData,
    tip_parameters,
)
from spmdaq.analysis.prony_fit import coherence_weights
from spmdaq.analysis.uncertainty import THERMAL_STD_SCATTER, output_sensitivities, propagate
from spmdaq.contact.adhesion import (
    MAUGIS_PER_TABOR,
    Z0,
    jkr_point,
    jkr_table,
    pull_off_coefficients,
    pull_off_force,
)
from spmdaq.contact.geometry import geometry_function, geometry_log_slopes

__all__ = ["adhesive_stiffness_ratios", "analyze_chunk", "pull_off_coefficients"]


def _work_of_adhesion(pull_off: Sequence[float], tip_radius: float,
                      contact_modulus: Sequence[float], z0: float = Z0) -> tuple[list, list]:
    """`spmdaq.contact.adhesion.work_of_adhesion(pull_off[j], tip_radius,
    contact_modulus[j])` for every j: the fixed-point iterations run element by element in
    Python floats (the same bits), all elements' chi(lambda) batched per iteration.
    Returns ([w in J/m^2], [Maugis lambda])."""
    r = float(tip_radius)
    fs = [float(x) for x in pull_off]
    es = [float(x) for x in contact_modulus]
    chi = [1.75] * len(es)
    lam = [0.0] * len(es)
    act = [j for j in range(len(es)) if fs[j] > 0]
    for j in act:
        if not (r > 0 and es[j] > 0 and z0 > 0):
            raise ValueError("tabor_parameter needs R > 0, E* > 0, w >= 0 and z0 > 0")
    for _ in range(100):
        if not act:
            break
        for j in act:
            w = fs[j] / (chi[j] * np.pi * r)
            lam[j] = MAUGIS_PER_TABOR * float((r * w * w / (es[j] * es[j] * z0**3))
                                              ** (1.0 / 3.0))
        new = pull_off_coefficients([lam[j] for j in act])
        nxt = []
        for j, c in zip(act, new, strict=True):
            c = float(c)
            if abs(c - chi[j]) < 1e-10:
                continue
            chi[j] = c
            nxt.append(j)
        act = nxt
    w = [float(f / (c * np.pi * r)) if f > 0 else 0.0 for f, c in zip(fs, chi, strict=True)]
    return w, [x if f > 0 else 0.0 for f, x in zip(fs, lam, strict=True)]


def adhesive_stiffness_ratios(cases: Sequence[tuple[float, float, NDArray]], *,
                              tip_radius: float, geometry: Callable,
                              tables: Sequence[tuple] | None = None) -> list:
    """`spmdaq.contact.adhesion.adhesive_stiffness_ratio(h, pull_off=F, contact_modulus=E,
    tip_radius=R, ...)["ratio"]` for each case (h in m, F in N, E* array in Pa) of a batch,
    the same bits: the work-of-adhesion fixed points of all cases and moduli run together,
    their chi(lambda) batched (`pull_off_coefficients`). geometry: the tip's f(h) (m ->
    m^2); tables: `spmdaq.contact.adhesion.jkr_table` per case, if already made. A case
    for which the single point raises gets the exception in its place in the returned list."""
    out = []
    moduli = [np.atleast_1d(np.asarray(e, dtype=float)) for _, _, e in cases]
    w_all, lam_all = _work_of_adhesion(
        [float(f) for (_, f, _), e in zip(cases, moduli, strict=True) for _ in e], tip_radius,
        [x for e in moduli for x in e])
    pos = [x for x in lam_all if x > 0]
    chi_all = iter(pull_off_coefficients(pos)) if pos else iter(())
    at = 0
    for c, ((h, _, _), e) in enumerate(zip(cases, moduli, strict=True)):
        w, lam = w_all[at:at + e.size], lam_all[at:at + e.size]
        at += e.size
        alpha = []
        for x in lam:
            if x > 0:
                alpha.append(float(min(max((2.0 - float(next(chi_all))) / 0.5, 0.0), 1.0)))
            else:
                alpha.append(0.0)
        ratio = np.ones_like(e)
        table = None
        try:
            for i, ei in enumerate(e):
                if w[i] > 0:
                    if table is None:
                        table = tables[c] if tables is not None else \
                            jkr_table(float(h), geometry)
                    jkr = jkr_point(float(h), float(w[i]), float(ei), table)[0]
                    ratio[i] = 1.0 + alpha[i] * (jkr - 1.0)
        except Exception as exc:  # noqa: BLE001 - handed back: the caller's pixel fails
            out.append(exc)
            continue
        out.append(ratio)
    return out


# --- the batch --------------------------------------------------------------------------

def _adhesive_batch(specs: list, h_means: list[float], pull_offs: list[float],
                    st: AnalysisSettings, radius: float, geom: Callable,
                    tables: Sequence[tuple], rows: list[int], failed: set
                    ) -> tuple[list, list]:
    """`spmdaq.analysis.point._adhesive` for the spectra of rows `rows` at once (the same
    bits): the E* grids, the adhesion regime (batched), the interpolated ratio. Returns the
    corrected spectra and each one's type-B term; a row that raises goes to `failed`."""
    cases, grids, e_stars = [], [], []
    for spec, h, f in zip(specs, h_means, pull_offs, strict=True):
        e_star = 1.0 / ((1.0 - st.poisson**2) * np.abs(spec.J))
        lo, hi = float(np.min(e_star)), float(np.max(e_star))
        grid = np.geomspace(lo, hi, ADHESION_GRID) if hi > lo * (1 + 1e-9) else np.array([lo])
        cases.append((h, f, grid))
        grids.append(grid)
        e_stars.append(e_star)
    ratios = adhesive_stiffness_ratios(cases, tip_radius=radius, geometry=geom,
                                       tables=tables)
    out, type_b = [], []
    for spec, grid, e_star, rt, row in zip(specs, grids, e_stars, ratios, rows, strict=True):
        if isinstance(rt, Exception):
            failed.add(row)
            out.append(spec)
            type_b.append({})
            continue
        rt = np.atleast_1d(rt)
        ratio = np.interp(np.log(e_star), np.log(grid), rt) if grid.size > 1 else \
            np.full(e_star.shape, rt[0])
        out.append(replace(spec, J=spec.J * ratio))
        type_b.append({"adhesion_model": float(np.mean(np.abs(ratio - 1.0))) / np.sqrt(3)})
    return out, type_b


def analyze_chunk(samples: Sequence[SiteData], reference: SiteData, *, layout: CaptureLayout,
                  calibration: PointCalibration, settings: AnalysisSettings,
                  t_grid: NDArray,
                  reference_pixel: Callable[[SiteData], dict] | None = None
                  ) -> list[dict[str, Any]]:
    """Every pixel of `samples` (SiteData in SI units, one per pixel, sharing the reference
    and the drive) analysed as `analyze_pixel` does: one {name: value} dict per pixel with
    the map's numbers (moduli Pa, J 1/Pa, tan delta, indentation m, force N, the _std
    names), 'creep_J' (1/Pa on t_grid, s) and 'status'. Never raises: a pixel the batch
    cannot take is given to `reference_pixel(sample)` (default: `analyze_pixel`)."""
    t_grid = np.asarray(t_grid, dtype=float)
    if reference_pixel is None:
        from spmdaq.maps.pixel import analyze_pixel

        def reference_pixel(s):
            return analyze_pixel(s, reference, layout=layout, calibration=calibration,
                                 settings=settings, t_grid=t_grid)

    n = len(samples)
    out: list[dict | None] = [None] * n
    failed: set[int] = set()
    try:
        _analyze_batch(samples, reference, layout, calibration, settings, t_grid, out, failed)
    except Exception:  # anything the batch as a whole cannot do: pixel by pixel
        failed = set(range(n))
    for i in range(n):
        if i in failed or out[i] is None:
            out[i] = reference_pixel(samples[i])
    return out  # type: ignore[return-value]


def _analyze_batch(samples, reference, lay, cal, st, t_grid, out, failed) -> None:
    """`spmdaq.analysis.point._analyze` for every pixel, step for step, its adhesion stage
    batched over the pixels (results into `out`, failures into `failed`)."""
    from spmdaq.analysis import point
    from spmdaq.calibration import contact_point, contact_point_std
    from spmdaq.maps.pixel import J_TIMES

    st.validate()
    if lay.copies < 3:
        raise ValueError("need at least 3 copies (one settles, two are analysed)")
    times = np.concatenate([list(J_TIMES.values()), t_grid])
    radius, angle = tip_parameters(cal, st)
    auto = st.adhesion_model == "auto"
    # the spectra without the adhesive correction, which is made here for all pixels at once
    st_free = replace(st, adhesion_model="dmt") if auto else st
    a, b = reference.extend
    z, d = reference.curve_z[a:b], reference.curve_deflection[a:b]
    fit = contact_point(z, d, model="linear", snap=False)
    zc_ref = fit.contact_z
    zc_ref_std = float(np.hypot(contact_point_std(z, d, fit), fit.snap_step))
    chain = point.chain_budget(cal, st)
    lever = {} if st.cantilever_model == "quasi_static" else {
        "resonance": cal.resonance_rel_std * (THERMAL_STD_SCATTER if cal.thermal else 1.0),
        "quality_factor": cal.quality_factor_rel_std * (THERMAL_STD_SCATTER if cal.thermal
                                                        else 1.0)}
    moves = [(key, 1.0 + float(lever.get(nm, 0.0))) for nm, key in
             (("resonance", "f0_scale"), ("quality_factor", "q_scale"))
             if float(lever.get(nm, 0.0)) and np.isfinite(float(lever.get(nm, 0.0)))]

    def fit_weights(sp):
        return coherence_weights(sp.coherence, sp.n_averages) \
            if st.fit_weights == "coherence" else np.ones_like(sp.freq_hz)

    px: dict[int, dict] = {}
    for i, s in enumerate(samples):
        try:
            a0 = s.extend[0]
            adhesion = pull_off_force(s.curve_deflection[:a0], cal.spring_constant) \
                if a0 >= 20 else 0.0
            a, b = s.extend
            z, d = s.curve_z[a:b], s.curve_deflection[a:b]
            zc, zc_std = point.curve_contact(z, d, adhesion, cal.spring_constant)
            if getattr(s, "after_curve", None) is not None:
                zc, zc_std = point._drift_contact(s, lay, zc, zc_std, adhesion, cal)
            spectrum_of = point._Spectrum(s, reference, lay, cal, st_free, zc, zc_ref,
                                          adhesion)
            spec, ind, _ = spectrum_of(full=True)
            px[i] = {"adhesion": float(adhesion), "zc_std": zc_std, "so": spectrum_of,
                     "spec": spec, "h_mean": float(ind.static_indentation), "type_b": {}}
        except Exception:
            failed.add(i)
    tables: dict = {}
    geom = geometry_function(st.tip_shape, tip_radius=radius, tip_half_angle_deg=angle)

    def adhesive(key: str) -> None:
        if not auto:
            return
        rows = [i for i in px if i not in failed and px[i]["adhesion"] > 0]
        for i in rows:  # a modulus the Tabor parameter refuses fails its pixel alone
            e_star = 1.0 / ((1.0 - st.poisson**2) * np.abs(px[i][key].J))
            if not (e_star.size and np.all(np.isfinite(e_star)) and np.all(e_star > 0)):
                failed.add(i)
        rows = [i for i in rows if i not in failed]
        if not rows:
            return
        for i in rows:  # one JKR table per pixel, as many spectra as there are
            if i not in tables:
                tables[i] = jkr_table(px[i]["h_mean"], geom)
        specs, tb = _adhesive_batch([px[i][key] for i in rows],
                                    [px[i]["h_mean"] for i in rows],
                                    [px[i]["adhesion"] for i in rows], st, radius, geom,
                                    [tables[i] for i in rows], rows, failed)
        for i, sp, t in zip(rows, specs, tb, strict=True):
            px[i][key] = sp
            if key == "spec":
                px[i]["type_b"] = t

    adhesive("spec")
    for i, p in px.items():
        if i in failed:
            continue
        try:
            spec, spectrum_of = p["spec"], p["so"]
            weights = fit_weights(spec)
            f_fit, j_fit, w_fit = log_bands(spec.freq_hz, spec.J, weights)
            if not (np.all(np.isfinite(w_fit)) and np.any(w_fit > 0)):
                w_fit = np.ones_like(f_fit)
            chosen, prony = fit_model(f_fit, j_fit, w_fit, model=st.model,
                                      prony_terms=st.prony_terms)
            rec_b: dict = {}
            bb = None
            if st.receding_contact == "ting" and prony.prony is not None:
                try:
                    bb = point._receding_bias(spectrum_of, prony.prony.series, spec)
                except ValueError:
                    rec_b = {"receding_contact": RECEDING_UNCORRECTED}
            if bb is not None:
                spectrum_of.receding = bb
                spec = replace(spec, J=spec.J / bb)
                f_fit, j_fit, w_fit2 = log_bands(spec.freq_hz, spec.J, weights)
                w_fit = w_fit2 if np.all(np.isfinite(w_fit2)) and np.any(w_fit2 > 0) \
                    else w_fit
                chosen, prony = refit_model(f_fit, j_fit, w_fit, model=chosen.kind,
                                            prony_terms=st.prony_terms,
                                            start=prony.prony.series)
                rec_b = {"receding_contact": RECEDING_CORRECTION_SHARE * float(
                    np.sqrt(np.mean(np.abs(bb - 1.0) ** 2)))}
            p.update(chosen=chosen, f_fit=f_fit, j_fit=j_fit, w_fit=w_fit,
                     type_b={**p["type_b"], **rec_b})
            for key, value in moves:  # propagate's spectra, their adhesion batched below
                p[(key, value)] = spectrum_of(**{key: value})
            p["steady"] = spectrum_of.steady
            del p["so"]  # its records and tables (MBs per pixel) are done with
        except Exception:
            failed.add(i)
    for move in moves:
        adhesive(move)
    for i, p in px.items():
        if i in failed:
            continue
        try:
            out[i] = _finish(samples[i], reference, p, moves, lay, cal, st, chain, lever,
                             fit_weights, zc_ref_std, times, radius, angle)
        except Exception:
            failed.add(i)


def _finish(sample, reference, p, moves, lay, cal, st, chain, lever, fit_weights,
            zc_ref_std, times, radius, angle) -> dict[str, Any]:
    """The uncertainty budget and the map's numbers of one pixel (analyze_point's end and
    analyze_pixel's reduction)."""
    chosen = p["chosen"]
    h_mean = p["h_mean"]
    slopes = geometry_log_slopes(st.tip_shape, h_mean, tip_radius=radius,
                                 tip_half_angle_deg=angle)
    sl = p["steady"]
    d_part = float(np.mean(reference.deflection[sl]) - np.mean(sample.deflection[sl]))
    sens = output_sensitivities(mean_indentation=h_mean, deflection_part=d_part,
                                log_slopes=slopes)

    def spectrum_of(**kw):
        (key, value), = kw.items()
        return p[(key, value)]

    unc = propagate(chosen, spectrum_of, p["f_fit"], p["j_fit"], p["w_fit"], times, chain,
                    sens, contacts={"contact_sample": p["zc_std"],
                                    "contact_reference": zc_ref_std},
                    lever=lever, fit_weights=fit_weights, type_b=p["type_b"])
    j_t = chosen.creep(times, chosen.theta)
    j0, jinf = chosen.limits(chosen.theta)
    res: dict[str, Any] = {
        "status": "ok",
        "instantaneous_modulus": 1.0 / j0, "instantaneous_modulus_std": unc.j0_std / j0**2,
        "relaxed_modulus": 1.0 / jinf, "relaxed_modulus_std": unc.jinf_std / jinf**2}
    from spmdaq.maps.pixel import J_TIMES, TAN_FREQS

    nj = len(J_TIMES)
    for i, name in enumerate(J_TIMES):
        res[name] = float(j_t[i])
        res[f"{name}_std"] = float(unc.creep_std[i])
    for name, f in TAN_FREQS.items():
        j = complex(np.asarray(chosen.complex(np.array([2 * np.pi * f]), chosen.theta))[0])
        res[name] = -j.imag / j.real
    res["static_indentation"] = h_mean
    res["adhesion_force"] = p["adhesion"]
    res["fit_residual"] = chosen.residual_rms
    res["creep_J"] = np.asarray(j_t[nj:], dtype=float)
    return res

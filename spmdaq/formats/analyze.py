"""Analysis of a vendor file: each force-distance curve fitted with the tip's law
(`spmdaq.analysis.force_distance`), each creep-compliance or stress-relaxation dwell turned
into J(t) or E(t) (`spmdaq.analysis.dwell`). Returns the JSON of `spmdaq analyze FILE
--json`: `curves` (one entry per curve) and, for dwells, `creep`, `model`, `moduli` as for a
broadband record."""

from __future__ import annotations

from typing import Any

import numpy as np

from spmdaq.analysis.force_distance import CurveFit, fit_curve
from spmdaq.formats.readers import Curve, VendorFile
from spmdaq.formats.settings import VendorSettings

__all__ = ["analyze_curve", "analyze_file", "fit_force_curve"]


def fit_force_curve(curve: Curve, settings: VendorSettings) -> CurveFit:
    """Fit the approach (segment 0) of one force-distance curve; the retract (segment 1, if
    any) gives the adhesion. Bad curves give a CurveFit with a status, never an exception."""
    fs = settings.fit
    if curve.segment_count < 1 or not np.any(curve.segment == 0):
        return CurveFit(status="no approach segment", tip_shape=fs.tip_shape)
    h, f, _ = curve.part(0)
    rf = None
    if np.any(curve.segment == 1):
        rf = curve.part(1)[1]
    try:
        return fit_curve(h, f, curve.spring_constant, fs, retract_force=rf)
    except (ValueError, FloatingPointError, np.linalg.LinAlgError) as exc:
        return CurveFit(status=f"fit failed: {exc}", tip_shape=fs.tip_shape)


def _entry(curve: Curve, fields: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {"index": curve.index}
    if curve.grid_index is not None:
        out["grid_index"] = list(curve.grid_index)
    if curve.position is not None:
        out["position"] = list(curve.position)
    out["spring_constant"] = curve.spring_constant
    out["sensitivity"] = curve.sensitivity if np.isfinite(curve.sensitivity) else None
    out.update(fields)
    return out


def analyze_curve(curve: Curve, settings: VendorSettings) -> dict[str, Any]:
    """The `curves` entry of one curve (a dwell's includes its creep analysis)."""
    if curve.modality == "force-distance":
        return _entry(curve, fit_force_curve(curve, settings).summary())
    from spmdaq.formats.dwells import analyze_dwell_curve

    return _entry(curve, analyze_dwell_curve(curve, settings))


def analyze_file(vf: VendorFile, settings: VendorSettings) -> dict[str, Any]:
    """Analyse every curve of a (non-map) vendor file; see the module docstring."""
    curves = [analyze_curve(c, settings) for c in vf.curves]
    out: dict[str, Any] = {
        "file": str(vf.path), "format": vf.maker, "modality": vf.modality,
        "found": vf.summary(), "settings": settings.describe(), "curves": curves,
    }
    if vf.modality != "force-distance":
        first = next((c for c in curves if c.get("status") == "ok"), curves[0])
        for key in ("creep", "relaxation", "model", "moduli", "prony", "indentation_residual",
                    "creep_residual", "force_residual"):
            if key in first:
                out[key] = first[key]
    ok = [c for c in curves if c.get("status") == "ok"]
    out["n_ok"] = len(ok)
    return out

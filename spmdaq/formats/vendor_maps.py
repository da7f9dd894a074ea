"""Vendor force maps and QI data (`.jpk-force-map`, `.jpk-qi-data`): one fit per pixel on
Dask (the same scheduler path as spmdaq maps: `--scheduler`, `--workers`), written as a map
record (`docs/maps.md`) so that `spmdaq plot` draws it, `spmdaq export` writes it for
Gwyddion, and `--phases K` labels it.

The record: attrs format "spmdaq-map", status "complete", grid (JSON; the vendor grid's
pixels, size and lower-left corner as the file states them), site "vendor:<file name>";
/config (JSON: the vendor file and the analysis settings); /pixels/done (1 where the file
has a curve); /pixels/info (x, y of the curve, status code); /analysis/maps/<name> (NY x NX,
rows = y, NaN where a pixel has no curve or its fit failed) with units; /analysis/code (per
pixel); /analysis/result (the JSON, with each pixel's status). Force-distance maps carry
no J(t): creep_t and creep_J are empty; their phases cluster log E. Creep-compliance maps
carry each pixel's instantaneous and relaxed modulus and J(t).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from spmdaq.formats.analyze import analyze_curve
from spmdaq.formats.readers import Curve, VendorFile
from spmdaq.formats.settings import VendorSettings

__all__ = ["FD_MAPS", "analyze_vendor_map", "cmd_analyze_vendor_map", "vendor_map_source",
           "write_vendor_map"]

#: maps of a force-distance map and their units
FD_MAPS = {"youngs_modulus": "Pa", "youngs_modulus_std": "Pa", "contact_point": "m",
           "fit_residual": "1", "adhesion_force": "N", "max_indentation": "m"}
DWELL_MAPS = {"instantaneous_modulus": "Pa", "instantaneous_modulus_std": "Pa",
              "relaxed_modulus": "Pa", "relaxed_modulus_std": "Pa", "contact_point": "m",
              "indentation_residual": "1"}
ST_OK, ST_MISSING, ST_FAILED = 0, 1, 4


def _pixel_values(entry: dict[str, Any]) -> dict[str, float]:
    out: dict[str, float] = {}
    if "moduli" in entry:
        m = entry["moduli"]
        out.update({"instantaneous_modulus": m.get("instantaneous"),
                    "instantaneous_modulus_std": m.get("instantaneous_std"),
                    "relaxed_modulus": m.get("relaxed"),
                    "relaxed_modulus_std": m.get("relaxed_std")})
    for key in ("youngs_modulus", "youngs_modulus_std", "contact_point", "fit_residual",
                "adhesion_force", "max_indentation", "indentation_residual"):
        if key in entry:
            out[key] = entry[key]
    return {k: math.nan if v is None else float(v) for k, v in out.items()}


def analyze_batch(curves: list[Curve], settings: VendorSettings) -> list[dict[str, Any]]:
    """A Dask task: the `curves` entries of a batch of pixels (never raises)."""
    out = []
    for c in curves:
        try:
            out.append(analyze_curve(c, settings))
        except Exception as exc:  # noqa: BLE001 - one bad pixel never aborts the map
            from spmdaq.error_text import one_line

            out.append({"index": c.index, "status": f"failed: {one_line(exc)}"})
    return out


def analyze_vendor_map(vf: VendorFile, settings: VendorSettings, *, scheduler: str | None =
                       None, workers: int | None = None, phases: int | None = None,
                       batch: int = 16, progress: Callable[[int, int], None] | None = None
                       ) -> dict[str, Any]:
    """Analyse every pixel of a vendor map on Dask; the JSON (grid, size_m, maps, units,
    status, curves, [phases]). `progress(done, n)` is called as each batch of curves is
    fitted (done curves of n)."""
    import dask

    from spmdaq.maps.analysis import _compute

    nx, ny = vf.grid_shape
    settings_d = dask.delayed(settings, traverse=False)
    starts = list(range(0, len(vf.curves), batch))
    tasks = [dask.delayed(analyze_batch, pure=True)(vf.curves[i:i + batch], settings_d)
             for i in starts]
    done = [0]

    def on_done(i: int) -> None:
        done[0] += min(batch, len(vf.curves) - starts[i])
        if progress is not None:
            progress(done[0], len(vf.curves))

    entries = [e for part in _compute(tasks, scheduler, workers, on_done) for e in part]
    names = FD_MAPS if vf.modality == "force-distance" else DWELL_MAPS
    maps = {name: np.full((ny, nx), np.nan) for name in names}
    codes = np.full(ny * nx, ST_MISSING, dtype=int)
    status = [["no curve"] * nx for _ in range(ny)]
    creep = np.full((ny * nx, 0), np.nan)
    t_grid = np.zeros(0)
    for c, e in zip(vf.curves, entries, strict=True):
        ix, iy = c.grid_index
        if not (0 <= ix < nx and 0 <= iy < ny):
            continue
        ok = e.get("status") == "ok"
        codes[iy * nx + ix] = ST_OK if ok else ST_FAILED
        status[iy][ix] = e.get("status", "failed")
        if not ok:
            continue
        for name, v in _pixel_values(e).items():
            if name in maps:
                maps[name][iy, ix] = v
        if "creep" in e:
            if creep.shape[1] == 0:
                t_grid = np.asarray(e["creep"]["t"], dtype=float)
                creep = np.full((ny * nx, t_grid.size), np.nan)
            j = np.asarray(e["creep"]["J"], dtype=float)
            if j.size == creep.shape[1]:
                creep[iy * nx + ix] = j
    lx, ly = vf.grid_size or (math.nan, math.nan)
    units = {name: unit for name, unit in names.items()}
    out: dict[str, Any] = {
        "file": str(vf.path), "format": vf.maker, "modality": vf.modality,
        "found": vf.summary(), "grid": [nx, ny], "size_m": [lx, ly],
        "settings": settings.describe(), "units": units,
        "pixels_ok": int(np.sum(codes == ST_OK)),
        "pixels_failed": int(np.sum(codes == ST_FAILED)),
        "pixels_missing": int(np.sum(codes == ST_MISSING)),
        "maps": {name: _nested(m) for name, m in maps.items()},
        "status": status, "curves": entries,
    }
    arrays = {"maps": maps, "codes": codes, "creep": creep, "t": t_grid}
    if phases:
        from spmdaq.maps.phases import label_phases, phase_creep

        if vf.modality == "force-distance":
            labels = label_phases(maps["youngs_modulus"], maps["youngs_modulus"], phases)
        else:
            labels = label_phases(maps["instantaneous_modulus"], maps["relaxed_modulus"],
                                  phases)
        out["phases"] = {"k": int(phases), "labels": _nested(labels),
                         "on": "youngs_modulus" if vf.modality == "force-distance"
                         else "instantaneous_modulus, relaxed_modulus"}
        arrays["labels"] = labels
        if creep.shape[1]:
            pj = phase_creep(labels, creep.reshape(ny, nx, -1))
            out["phases"]["t"] = t_grid.tolist()
            out["phases"]["J"] = [_nested(j) for j in pj]
            arrays["phase_J"] = np.asarray(pj)
    out["_arrays"] = arrays
    return out


def _nested(a: np.ndarray) -> list:
    a = np.asarray(a, dtype=float)
    if a.ndim == 1:
        return [None if not np.isfinite(x) else float(x) for x in a]
    return [_nested(row) for row in a]


def vendor_map_source(path: str | Path) -> str | None:
    """The vendor file a map record was analysed from (its site "vendor:<name>"), or None
    for a map spmdaq acquired."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            site = str(f.attrs.get("site", ""))
    except (OSError, ValueError):
        return None
    return site.removeprefix("vendor:") if site.startswith("vendor:") else None


def write_vendor_map(path: str | Path, vf: VendorFile, out: dict[str, Any]) -> None:
    """Write the map record (layout in the module docstring) to a new file at `path`
    (FileExistsError if it exists; a failure removes the partial file)."""
    import h5py

    from spmdaq.maps.grid import Grid
    from spmdaq.maps.store import FORMAT, FORMAT_VERSION, INFO_FIELDS
    from spmdaq.record import json_default

    path = Path(path)
    arrays = out["_arrays"]
    nx, ny = out["grid"]
    lx, ly = out["size_m"]
    if not (np.isfinite(lx) and lx > 0 and np.isfinite(ly) and ly > 0):
        lx, ly = float(nx), float(ny)  # no size stored: unit pitch
    grid = Grid(nx, ny, lx, ly, vf.grid_origin or (0.0, 0.0))
    result = {k: v for k, v in out.items() if k not in ("_arrays", "curves")}
    try:
        with h5py.File(path, "x") as f:
            f.attrs["format"] = FORMAT
            f.attrs["format_version"] = FORMAT_VERSION
            f.attrs["status"] = "complete"
            f.attrs["grid"] = json.dumps(grid.as_dict())
            f.attrs["site"] = f"vendor:{vf.path.name}"
            f.create_dataset("config", data=json.dumps(
                {"vendor_file": str(vf.path), "format": vf.maker, "modality": vf.modality,
                 "analysis": out["settings"], "measurement": {}}, default=json_default))
            info = np.full((nx * ny, len(INFO_FIELDS)), np.nan)
            done = np.zeros(nx * ny, dtype=np.uint8)
            for c in vf.curves:
                ix, iy = c.grid_index
                if 0 <= ix < nx and 0 <= iy < ny:
                    k = iy * nx + ix
                    done[k] = 1
                    if c.position is not None:
                        info[k, 0], info[k, 1] = c.position
                    info[k, INFO_FIELDS.index("status")] = 0
            px = f.create_group("pixels")
            px.create_dataset("done", data=done)
            px.create_dataset("info", data=info)
            g = f.create_group("analysis")
            mg = g.create_group("maps")
            for name, m in arrays["maps"].items():
                mg.create_dataset(name, data=m).attrs["units"] = out["units"][name]
            g.create_dataset("creep_t", data=arrays["t"]).attrs["units"] = "s"
            g.create_dataset("creep_J", data=arrays["creep"]).attrs["units"] = "1/Pa"
            g.create_dataset("code", data=arrays["codes"])
            if "labels" in arrays:
                pg = g.create_group("phases")
                pg.create_dataset("labels", data=np.asarray(arrays["labels"], dtype=float))
                if "phase_J" in arrays:
                    pg.create_dataset("t", data=arrays["t"]).attrs["units"] = "s"
                    pg.create_dataset("J", data=arrays["phase_J"]).attrs["units"] = "1/Pa"
            g.create_dataset("result", data=json.dumps(result, default=json_default))
    except FileExistsError:
        raise
    except BaseException:
        path.unlink(missing_ok=True)
        raise


def cmd_analyze_vendor_map(args: argparse.Namespace, vf: VendorFile, settings: VendorSettings,
                           console) -> int:
    """`spmdaq analyze FILE.jpk-force-map`: per-pixel fits on Dask, the map record at --out
    (default FILE's name + .map.h5 in the working directory; never overwritten)."""
    from spmdaq.formats.export import write_json_new

    out_path = Path(getattr(args, "out", None) or f"{vf.path.name}.map.h5")
    if out_path.exists():
        print(f"spmdaq analyze: {out_path} exists: not overwritten (give another --out)",
              file=sys.stderr)
        return 1
    from spmdaq.measure.view import CountProgress

    quiet = getattr(args, "quiet", False) or not sys.stderr.isatty()  # a terminal only
    with CountProgress("fitting curves", quiet=quiet) as progress:
        out = analyze_vendor_map(vf, settings, scheduler=getattr(args, "scheduler", None),
                                 workers=getattr(args, "workers", None),
                                 phases=getattr(args, "phases", None), progress=progress)
    write_vendor_map(out_path, vf, out)
    nx, ny = out["grid"]
    key = "youngs_modulus" if vf.modality == "force-distance" else "instantaneous_modulus"
    vals = np.asarray(out["_arrays"]["maps"][key], dtype=float)
    rng = (f"{np.nanmin(vals) / 1e3:.4g}..{np.nanmax(vals) / 1e3:.4g} kPa"
           if np.any(np.isfinite(vals)) else "no value")
    print(f"map {nx}x{ny}: {out['pixels_ok']} pixels analysed, {out['pixels_failed']} failed, "
          f"{out['pixels_missing']} without a curve; {key} {rng}; record {out_path}")
    if "phases" in out:
        labels = np.asarray(out["_arrays"]["labels"], dtype=float)
        counts = [int(np.sum(labels == i)) for i in range(out["phases"]["k"])]
        print(f"phases: {counts} pixels (0 = softest)")
    if args.json:
        write_json_new(args.json, {k: v for k, v in out.items() if k != "_arrays"})
    return 0 if out["pixels_ok"] else 1

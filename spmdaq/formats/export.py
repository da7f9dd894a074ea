"""`spmdaq export RECORD --format csv|gsf|gwy --out PATH`: records in formats others read.

- csv: a run record's complex compliance spectrum (freq, J', J'', coherence) to PATH and its
  J(t) (t, J, J_std) to PATH with `_creep` before the suffix; a map record's maps (one row
  per pixel: i, j, x, y, then a column per map); a vendor file's curves (curve, segment,
  time, height, tip position, force). Each file starts with `# ` comment lines naming the
  source and the units of every column, then one header row (names), then the rows.
- gsf: each map of a map record as a Gwyddion Simple Field (header `Gwyddion Simple Field
  1.0`, XRes/YRes/XReal/YReal/XOffset/YOffset/Title/XYUnits/ZUnits, NUL padding to a
  multiple of 4 bytes, then little-endian float32 rows); one file per map, PATH with
  `_<map>` before the suffix (or PATH itself with --map NAME). Pixels without a value are
  NaN (Gwyddion masks them on import).
- gwy: every map as a channel of one native Gwyddion file (gwyfile): GwyDataField with its
  physical size, lateral unit m and value unit; pixels without a value are filled with the
  mean of the valid ones and flagged in the channel's mask (/N/mask, 1 = no value).

Nothing is written over an existing file: every output path is checked before the first is
written, and a failure removes what this export wrote.
"""

from __future__ import annotations

import csv
import json
import os
import struct
from pathlib import Path
from typing import Any

import numpy as np

from spmdaq.protocol.errors import ConfigurationError

__all__ = ["ExportError", "export_record", "json_exists", "read_gsf", "write_gsf",
           "write_gwy", "write_json_new"]


class ExportError(ConfigurationError):
    """The record cannot be exported as asked (one-line message)."""


def json_exists(path: str | None) -> str | None:
    """Why the JSON output `path` may not be written (it exists), or None."""
    if path and os.path.lexists(path):
        return f"{path} exists: not overwritten (give another --json)"
    return None


def write_json_new(path: str, data: Any) -> None:
    """Write JSON to the new file `path` through a temporary file renamed into place: an
    existing `path` is never written over, and a failure leaves nothing (ExportError with
    one line naming `path`)."""
    from spmdaq.error_text import one_line
    from spmdaq.record import json_default

    if json_exists(path):
        raise ExportError(json_exists(path))
    tmp = f"{path}.tmp{os.getpid()}"
    try:
        with open(tmp, "w") as fh:
            json.dump(data, fh, indent=2, default=json_default)
        os.replace(tmp, path)
    except OSError as exc:
        reason = exc.strerror or one_line(exc)
        raise ExportError(f"--json {path}: {reason}") from None
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _suffixed(path: Path, tag: str) -> Path:
    return path.with_name(f"{path.stem}_{tag}{path.suffix}")


def _check_new(paths: list[Path]) -> None:
    for p in paths:
        if p.exists():
            raise ExportError(f"{p} exists: not overwritten (give another --out)")
        if not p.parent.exists():
            raise ExportError(f"{p.parent}: no such directory")


def _write_csv(path: Path, comments: list[str], names: list[str], units: list[str],
               columns: list[np.ndarray]) -> None:
    with open(path, "x", newline="") as fh:
        for line in comments:
            fh.write(f"# {line}\n")
        fh.write("# units: " + ", ".join(f"{n} [{u}]" for n, u in zip(names, units,
                                                                      strict=True)) + "\n")
        w = csv.writer(fh)
        w.writerow(names)
        for row in zip(*columns, strict=True):
            w.writerow(["" if isinstance(v, float) and not np.isfinite(v) else
                        (repr(float(v)) if isinstance(v, float | np.floating) else v)
                        for v in row])


def write_gsf(path: str | Path, values: np.ndarray, *, xreal: float, yreal: float,
              xoff: float = 0.0, yoff: float = 0.0, title: str = "", xy_units: str = "m",
              z_units: str = "") -> None:
    """A Gwyddion Simple Field file of the NY x NX array `values` (rows = y) over xreal x
    yreal (m). Fails if the file exists."""
    v = np.asarray(values, dtype="<f4")
    if v.ndim != 2:
        raise ExportError("a GSF field must be 2-D")
    ny, nx = v.shape
    head = (f"Gwyddion Simple Field 1.0\nXRes = {nx}\nYRes = {ny}\nXReal = {xreal!r}\n"
            f"YReal = {yreal!r}\nXOffset = {xoff!r}\nYOffset = {yoff!r}\nTitle = {title}\n"
            f"XYUnits = {xy_units}\nZUnits = {z_units}\n").encode()
    pad = 4 - len(head) % 4  # 1..4 NUL bytes
    with open(path, "xb") as fh:
        fh.write(head + b"\0" * pad)
        fh.write(v.tobytes(order="C"))


def read_gsf(path: str | Path) -> tuple[dict[str, str], np.ndarray]:
    """(header fields, NY x NX float32 array) of a Gwyddion Simple Field file."""
    raw = Path(path).read_bytes()
    end = raw.index(b"\0")
    lines = raw[:end].decode().splitlines()
    if not lines or lines[0] != "Gwyddion Simple Field 1.0":
        raise ExportError(f"{path}: not a Gwyddion Simple Field file")
    head = dict(ln.split(" = ", 1) for ln in lines[1:] if " = " in ln)
    start = end + (4 - end % 4)
    nx, ny = int(head["XRes"]), int(head["YRes"])
    data = np.frombuffer(raw[start:start + 4 * nx * ny], dtype="<f4").reshape(ny, nx)
    return head, data


def write_gwy(path: str | Path, channels: list[tuple[str, np.ndarray, str]], *, xreal: float,
              yreal: float, xoff: float = 0.0, yoff: float = 0.0) -> None:
    """One native Gwyddion file with a channel per (title, NY x NX values, unit)."""
    from gwyfile.objects import GwyContainer, GwyDataField, GwySIUnit

    obj = GwyContainer()
    for i, (title, values, unit) in enumerate(channels):
        v = np.asarray(values, dtype=float)
        bad = ~np.isfinite(v)
        fill = float(np.mean(v[~bad])) if np.any(~bad) else 0.0
        obj[f"/{i}/data"] = GwyDataField(np.where(bad, fill, v), xreal=float(xreal),
                                         yreal=float(yreal), xoff=float(xoff),
                                         yoff=float(yoff), si_unit_xy=GwySIUnit(unitstr="m"),
                                         si_unit_z=GwySIUnit(unitstr=unit))
        obj[f"/{i}/data/title"] = title
        if np.any(bad):
            obj[f"/{i}/mask"] = GwyDataField(bad.astype(float), xreal=float(xreal),
                                             yreal=float(yreal), xoff=float(xoff),
                                             yoff=float(yoff),
                                             si_unit_xy=GwySIUnit(unitstr="m"),
                                             si_unit_z=GwySIUnit(unitstr=""))
    if os.path.exists(path):
        raise ExportError(f"{path} exists: not overwritten")
    with open(path, "xb") as fh:
        obj.tofile(fh)


def _map_record(path: Path) -> dict[str, Any]:
    import h5py

    from spmdaq.maps.grid import Grid

    with h5py.File(path, "r") as f:
        if "analysis/maps" not in f:
            raise ExportError(f"{path} holds no analysis yet: run spmdaq analyze {path}")
        grid = Grid.from_dict(json.loads(f.attrs["grid"]))
        maps = {n: f[f"analysis/maps/{n}"][()] for n in f["analysis/maps"]}
        units = {n: str(f[f"analysis/maps/{n}"].attrs.get("units", "")) for n in maps}
    return {"grid": grid, "maps": maps, "units": units}


def _export_map(src: Path, fmt: str, out: Path, only: str | None) -> list[Path]:
    rec = _map_record(src)
    grid, maps, units = rec["grid"], rec["maps"], rec["units"]
    if only is not None:
        if only not in maps:
            raise ExportError(f"{src} has no map {only!r} (one of {', '.join(maps)})")
        maps = {only: maps[only]}
    x0, y0 = grid.origin
    if fmt == "csv":
        _check_new([out])
        xs, ys = grid.centres()
        jj, ii = np.meshgrid(np.arange(grid.ny), np.arange(grid.nx), indexing="ij")
        names = ["i", "j", "x", "y", *maps]
        cols = [ii.ravel(), jj.ravel(), xs.ravel(), ys.ravel(),
                *[np.asarray(m, dtype=float).ravel() for m in maps.values()]]
        _write_csv(out, [f"spmdaq export of the map record {src.name}: {grid.nx}x{grid.ny} "
                         f"pixels over {grid.lx:g} x {grid.ly:g} m; empty = no value"],
                   names, ["1", "1", "m", "m", *[units[n] for n in maps]],
                   [c.tolist() for c in cols])
        return [out]
    if fmt == "gsf":
        paths = [out] if only is not None else [_suffixed(out, n) for n in maps]
        _check_new(paths)
        done: list[Path] = []
        try:
            for p, (name, m) in zip(paths, maps.items(), strict=True):
                write_gsf(p, m, xreal=grid.lx, yreal=grid.ly, xoff=x0, yoff=y0, title=name,
                          z_units=units[name])
                done.append(p)
        except BaseException:
            for p in done:  # all or nothing
                p.unlink(missing_ok=True)
            raise
        return paths
    _check_new([out])
    write_gwy(out, [(n, m, units[n]) for n, m in maps.items()], xreal=grid.lx, yreal=grid.ly,
              xoff=x0, yoff=y0)
    return [out]


def _export_run(src: Path, fmt: str, out: Path) -> list[Path]:
    import h5py

    if fmt != "csv":
        raise ExportError(f"{src} is a run record (one point): only --format csv (gsf and "
                          "gwy take maps)")
    with h5py.File(src, "r") as f:
        if "analysis" not in f or "freq" not in f["analysis"]:
            raise ExportError(f"{src} holds no analysis yet: run spmdaq analyze {src}")
        a = {k: f[f"analysis/{k}"][()] for k in ("freq", "J_real", "J_imag", "coherence",
                                                 "creep_t", "creep_J", "creep_J_std")
             if k in f["analysis"]}
    creep_path = _suffixed(out, "creep")
    _check_new([out, creep_path])
    _write_csv(out, [f"spmdaq export of {src.name}: complex creep compliance "
                     "J*(f) = J' - i J'' (J'' = -imag)"],
               ["freq", "J_storage", "J_loss", "coherence"], ["Hz", "1/Pa", "1/Pa", "1"],
               [a["freq"].tolist(), a["J_real"].tolist(), (-a["J_imag"]).tolist(),
                a["coherence"].tolist()])
    _write_csv(creep_path, [f"spmdaq export of {src.name}: creep compliance J(t)"],
               ["t", "J", "J_std"], ["s", "1/Pa", "1/Pa"],
               [a["creep_t"].tolist(), a["creep_J"].tolist(), a["creep_J_std"].tolist()])
    return [out, creep_path]


def _export_vendor(src: Path, fmt: str, out: Path) -> list[Path]:
    from spmdaq.formats.readers import VendorFileError, read_vendor_file

    if fmt != "csv":
        raise ExportError(f"{src.name} is a vendor file: --format csv exports its curves; "
                          "for gsf/gwy analyse it first (spmdaq analyze FILE --out map.h5)")
    _check_new([out])
    try:
        vf = read_vendor_file(src)
    except VendorFileError as exc:
        raise ExportError(str(exc)) from None
    cols: list[list] = [[] for _ in range(6)]
    for c in vf.curves:
        z = c.height + c.force / c.spring_constant
        t = c.time if c.time is not None else np.full(c.force.size, np.nan)
        for col, vals in zip(cols, (np.full(c.force.size, c.index), c.segment, t, c.height, z,
                                    c.force), strict=True):
            col.extend(vals.tolist())
    _write_csv(out, [vf.summary(), "tip position = height + force / spring constant "
                     "(vertical tip position)"],
               ["curve", "segment", "time", "height", "tip_position", "force"],
               ["1", "1", "s", "m", "m", "N"], cols)
    return [out]


def export_record(record: str | os.PathLike, fmt: str, out: str | os.PathLike, *,
                  only: str | None = None) -> list[str]:
    """Export `record` (run record, map record or vendor file) as `fmt`; returns one line
    per file written. ExportError (one line) if it cannot."""
    import h5py

    from spmdaq.formats.readers import is_vendor_file

    src, dst = Path(record), Path(out)
    if fmt not in ("csv", "gsf", "gwy"):
        raise ExportError(f"--format {fmt!r}: one of csv, gsf, gwy")
    if not src.is_file():
        raise ExportError(f"{src}: no such file")
    kind = None
    if is_vendor_file(src):
        kind = "vendor"
    else:
        try:
            with h5py.File(src, "r") as f:
                kind = str(f.attrs.get("format", ""))
        except OSError:
            raise ExportError(f"{src}: not a run record, map record or vendor file") from None
    written: list[Path] = []
    try:
        if kind == "vendor":
            written = _export_vendor(src, fmt, dst)
        elif kind == "spmdaq-map":
            written = _export_map(src, fmt, dst, only)
        elif kind == "spmdaq-run":
            written = _export_run(src, fmt, dst)
        else:
            raise ExportError(f"{src}: not a run record, map record or vendor file")
    except ExportError:
        raise
    except (OSError, KeyError, ValueError, struct.error) as exc:
        from spmdaq.error_text import one_line

        raise ExportError(f"{src}: {one_line(exc)}") from None
    return [f"wrote {p}" for p in written]

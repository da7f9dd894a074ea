"""Vendor force-spectroscopy files read through afmformats, into plain arrays (SI units).

Supported (the suffix picks the reader): JPK `.jpk-force`, `.jpk-force-map`, `.jpk-qi-data`,
`.jpk-qi-series`; Asylum Research `.ibw`; AFM Workshop `.csv`; NT-MDT `.txt`; afmformats'
own `.h5`. Each curve comes with its spring constant (N/m), deflection sensitivity (m/V),
segment structure and modality ("force-distance", "creep-compliance", "stress-relaxation").
What a format does not store (AFM Workshop and NT-MDT: spring constant, sensitivity) must be
given by the operator; a file that cannot be read raises VendorFileError with one line.

NT-MDT's deflection signal (DFL) is a photodiode current in nA: its sensitivity is in nm/nA
(Nova shows the number as nm/V), the value the operator gives; a curve's `sensitivity` is
then in m/nA and the file's `deflection_unit` is "nA" (else "V").
"""

from __future__ import annotations

import logging
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from spmdaq.protocol.errors import ConfigurationError

__all__ = ["SUFFIXES", "Curve", "VendorFile", "VendorFileError", "is_vendor_file",
           "meta_override", "read_vendor_file"]

#: file suffix -> (maker, what the format stores about the cantilever)
SUFFIXES: dict[str, str] = {
    ".jpk-force": "JPK Instruments",
    ".jpk-force-map": "JPK Instruments (force map)",
    ".jpk-qi-data": "JPK Instruments (QI map)",
    ".jpk-qi-series": "JPK Instruments (QI series)",
    ".ibw": "Asylum Research (Igor binary wave)",
    ".csv": "AFM Workshop",
    ".txt": "NT-MDT Spectrum Instruments",
    ".h5": "afmformats HDF5",
}
#: formats whose files lack the spring constant and deflection sensitivity
NEEDS_CALIBRATION = (".csv", ".txt")
#: formats whose afmformats reader refuses a spring constant or sensitivity override: the
#: forces are rescaled here instead (F = deflection signal x sensitivity x k)
RESCALED_HERE = (".ibw", ".h5")
#: the unit of the deflection signal its sensitivity refers to (NT-MDT: a current)
DEFLECTION_UNIT = {".txt": "nA"}
MODALITIES = ("force-distance", "creep-compliance", "stress-relaxation")


class VendorFileError(ConfigurationError):
    """A vendor file cannot be read or lacks what the analysis needs (one-line message)."""


@dataclass
class Curve:
    """One curve of a vendor file. height: cantilever base height (m; "height (measured)",
    decreasing toward the sample), force (N, repulsive > 0), segment (int per sample), time
    (s, or None); spring_constant (N/m), sensitivity (m/V); index: the curve's number in the
    file; grid_index (ix, iy) and position (x, y) (m) for map pixels; segments: names."""

    index: int
    modality: str
    height: NDArray
    force: NDArray
    segment: NDArray
    time: NDArray | None
    spring_constant: float
    sensitivity: float
    grid_index: tuple[int, int] | None = None
    position: tuple[float, float] | None = None
    metadata: dict[str, Any] = field(default_factory=dict)

    def part(self, seg: int) -> tuple[NDArray, NDArray, NDArray | None]:
        """(height, force, time) of segment number `seg` (0 approach, 1 retract or dwell)."""
        sel = self.segment == seg
        t = None if self.time is None else self.time[sel]
        return self.height[sel], self.force[sel], t

    @property
    def segment_count(self) -> int:
        return int(np.unique(self.segment).size)


@dataclass
class VendorFile:
    """The curves of one file, with what was found (maker, modality, grid shape (nx, ny),
    grid size (m, m) and origin (m, m; lower-left corner), where the calibration came
    from)."""

    path: Path
    maker: str
    curves: list[Curve]
    modality: str
    grid_shape: tuple[int, int] | None = None
    grid_size: tuple[float, float] | None = None
    grid_origin: tuple[float, float] | None = None  # m, the grid's lower-left corner
    calibration_source: str = "file"
    deflection_unit: str = "V"  # the sensitivity is in m per this unit of the signal

    @property
    def is_map(self) -> bool:
        return self.grid_shape is not None

    def summary(self) -> str:
        """What was found, in one line."""
        c = self.curves[0]
        what = (f"{len(self.curves)} {self.modality} curve" + ("s" if len(self.curves) != 1
                                                                else ""))
        if self.grid_shape:
            nx, ny = self.grid_shape
            lx, ly = self.grid_size or (float("nan"), float("nan"))
            what += f" on a {nx}x{ny} grid ({lx * 1e6:.4g} x {ly * 1e6:.4g} um)"
        n = c.segment_count
        return (f"{self.path.name}: {self.maker}, {what}, {n} segment{'s' if n != 1 else ''}, "
                f"spring constant {c.spring_constant:.4g} N/m, sensitivity "
                f"{c.sensitivity * 1e9:.4g} nm/{self.deflection_unit} "
                f"({self.calibration_source})")


def is_vendor_file(path: str | os.PathLike) -> bool:
    """True if `path` names a file by a vendor suffix that is not an spmdaq record (`.h5`
    files are vendor files only if they are afmformats' own)."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in SUFFIXES:
        return False
    if suffix == ".h5":
        try:
            import h5py

            with h5py.File(p, "r") as f:
                return str(f.attrs.get("software", "")) == "afmformats"
        except (OSError, ValueError, TypeError, KeyError):
            return False
    return True


def _error_text(exc: BaseException) -> str:
    """The library's message in one line, without Python exception class names."""
    from spmdaq.error_text import one_line

    return one_line(exc)[:300]


def meta_override(suffix: str, spring_constant: float | None = None,
                  sensitivity: float | None = None) -> dict[str, float]:
    """The `meta_override` afmformats takes for these operator values (spring constant N/m,
    sensitivity m/V, or m/nA for NT-MDT, whose loader wants m/A of its nA signal)."""
    out: dict[str, float] = {}
    if spring_constant is not None:
        out["spring constant"] = float(spring_constant)
    if sensitivity is not None:
        out["sensitivity"] = float(sensitivity) * (1e9 if suffix.lower() == ".txt" else 1.0)
    return out


def read_vendor_file(path: str | os.PathLike, *, spring_constant: float | None = None,
                     sensitivity: float | None = None) -> VendorFile:
    """Read every curve of a vendor file. spring_constant (N/m) and sensitivity (m/V; m/nA
    for NT-MDT), if given, replace the file's values (and supply them where the format has
    none; the forces follow)."""
    import afmformats
    from afmformats import errors as afm_errors

    p = Path(path)
    if not p.is_file():
        raise VendorFileError(f"{p}: no such file")
    suffix = p.suffix.lower()
    if suffix not in SUFFIXES:
        raise VendorFileError(f"{p}: unsupported file type {suffix!r} (one of "
                              f"{', '.join(SUFFIXES)})")
    override = meta_override(suffix, spring_constant, sensitivity)
    if suffix in NEEDS_CALIBRATION and len(override) < 2:
        raise VendorFileError(f"{p.name}: {SUFFIXES[suffix]} files do not store the spring "
                              "constant and deflection sensitivity: give --spring-constant "
                              "and --invols (or analysis.spring_constant and "
                              "analysis.invols_nm_per_volt)")
    # afmformats logs a traceback for each failed loader; its errors derive BaseException
    previous = logging.root.manager.disable
    logging.disable(logging.CRITICAL)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            data = afmformats.load_data(
                p, meta_override=None if suffix in RESCALED_HERE else override or None)
    except afm_errors.MissingMetaDataError as exc:
        keys = ", ".join(getattr(exc, "meta_keys", []) or [])
        raise VendorFileError(f"{p.name}: the file lacks {keys or 'metadata'}: give "
                              "--spring-constant / --invols") from None
    except (afm_errors.AFMFileFormatError, Exception) as exc:  # noqa: BLE001
        raise VendorFileError(f"{p.name}: not a readable {SUFFIXES[suffix]} file "
                              f"({_error_text(exc)})") from None
    finally:
        logging.disable(previous)
    if not data:
        raise VendorFileError(f"{p.name}: no curves in the file")
    curves = []
    try:
        for i, d in enumerate(data):
            md = d.metadata
            cols = d.columns
            if "force" not in cols or "height (measured)" not in cols:
                raise VendorFileError(f"{p.name}: curve {i} has no force or measured height")
            k = float(md.get("spring constant", np.nan))
            s = float(md.get("sensitivity", np.nan))
            if not (np.isfinite(k) and k > 0):
                raise VendorFileError(f"{p.name}: no spring constant: give --spring-constant")
            force = np.asarray(d["force"], dtype=float)
            if suffix in RESCALED_HERE and override:
                if "sensitivity" in override and not (np.isfinite(s) and s > 0):
                    raise VendorFileError(f"{p.name}: the file's deflection sensitivity is "
                                          "unknown, so --invols cannot replace it")
                k_new = override.get("spring constant", k)
                s_new = override.get("sensitivity", s)
                force = force * (k_new / k) * (s_new / s if "sensitivity" in override else 1.0)
                k, s = k_new, s_new
            if suffix in DEFLECTION_UNIT:
                s *= 1e-9  # afmformats' m/A -> m/nA
            gi = None
            if "grid index x" in md and "grid index y" in md:
                gi = (int(md["grid index x"]), int(md["grid index y"]))
            pos = None
            if md.get("position x") is not None and md.get("position y") is not None:
                pos = (float(md["position x"]), float(md["position y"]))
            curves.append(Curve(
                index=i, modality=str(d.modality),
                height=np.asarray(d["height (measured)"], dtype=float),
                force=force,
                segment=np.asarray(d["segment"], dtype=int),
                time=np.asarray(d["time"], dtype=float) if "time" in cols else None,
                spring_constant=k, sensitivity=s, grid_index=gi, position=pos,
                metadata={key: md[key] for key in ("duration", "setpoint", "imaging mode",
                                                   "curve id", "date", "time",
                                                   "speed approach", "rate approach")
                          if key in md and isinstance(md[key], str | int | float)}))
    except VendorFileError:
        raise
    except Exception as exc:  # noqa: BLE001
        raise VendorFileError(f"{p.name}: corrupted data ({_error_text(exc)})") from None
    modalities = {c.modality for c in curves}
    if len(modalities) != 1:
        raise VendorFileError(f"{p.name}: mixed modalities {sorted(modalities)}")
    md0 = data[0].metadata
    shape = size = origin = None
    if suffix in (".jpk-force-map", ".jpk-qi-data") and all(c.grid_index for c in curves):
        nx = int(md0.get("grid shape x") or max(c.grid_index[0] for c in curves) + 1)
        ny = int(md0.get("grid shape y") or max(c.grid_index[1] for c in curves) + 1)
        shape = (nx, ny)
        size = (float(md0.get("grid size x", np.nan)), float(md0.get("grid size y", np.nan)))
        centre = (md0.get("grid center x"), md0.get("grid center y"))
        if all(isinstance(v, int | float) for v in centre):
            origin = (float(centre[0]) - size[0] / 2, float(centre[1]) - size[1] / 2)
    source = "file" if not override else (
        "operator" if len(override) == 2 else "file + operator")
    return VendorFile(path=p, maker=SUFFIXES[suffix], curves=curves,
                      modality=curves[0].modality, grid_shape=shape, grid_size=size,
                      grid_origin=origin, calibration_source=source,
                      deflection_unit=DEFLECTION_UNIT.get(suffix, "V"))

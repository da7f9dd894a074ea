"""The run record: one HDF5 file per measurement run, crash-safe by copy-on-write commits.

    rec = RunRecord.create("run.h5", config=cfg, seeds={"measure": 7}, device=info,
                           software_version=spmdaq.__version__)
    with rec:                                   # an exception marks the record incomplete
        with rec.transaction():                 # optional: one commit for data + step log
            rec.write_arrays("miic/iteration_000", {"drive": u, "response": z},
                             units={"drive": "V", "response": "m"})
            rec.complete_step("miic_000", {"rms_error": 0.12})
        rec.finalize()                          # "complete" is only ever written last

    with open_record("run.h5") as r:            # read-only
        r.complete, r.steps, r["miic/iteration_000"]["drive"]

Durability design (measured in docs/record-format.md, verified by tests/test_record.py):

HDF5 has no journal. A process killed while it holds an HDF5 file open for writing can leave
the file's metadata (superblock, B-trees, heaps, object headers) half written, and then the
whole file, including everything written before, may be unreadable. The options:

- SWMR (`libver="latest"`, `swmr_mode=True`, flush after each step): consistent for a SWMR
  reader while the writer lives, but no group or dataset may be created once SWMR writing has
  started (one group per step is impossible), and a writer killed in SWMR mode leaves the
  superblock's "file open for writing" flag set, so a plain `h5py.File(path, "r")` refuses the
  file until `h5clear -s` is run. Rejected.
- Keeping the file open and calling `flush()` + `os.fsync` after each step: the file is valid
  between flushes, but a kill during a write or a flush (most of the run's time is spent
  writing) can leave it corrupt. Rejected.
- Opening in append mode, writing, flushing and closing around each step: the file is valid
  between steps, but a kill during the write (or during the metadata flush at close) can
  still corrupt it, and freed metadata space is reused within a session, so even the old
  objects are not safe. Narrows the window, does not close it. Rejected.
- Copy-on-write (chosen): every commit copies the current file to a temporary file in the
  same directory (`os.copy_file_range`: a kernel-side copy, an extent clone on btrfs/XFS),
  writes the change there, flushes, closes, re-opens it read-only to verify, fsyncs it and
  atomically renames it over the record (`os.replace`), then fsyncs the directory. At any
  moment the record's path names either the previous or the next committed version, each a
  closed, valid HDF5 file; a SIGKILL can only leave a stale `.NAME.PID.XXXX.tmp` file beside
  it (removed by the next `create`/`resume` once its writer is dead). A full disk or any
  write error fails the commit before the rename: the record keeps its previous version.
  The price is copying the file once per commit (about 0.1 s per 100 MB from page cache on
  ext4, ~0 on filesystems that clone extents); batch writes with `transaction()`.

The status is "incomplete" from creation on; "complete" is written only by `finalize()`, in
the last commit. The step log (/steps/log) is appended in the same or a later commit than the
step's data, so every listed step's data is complete.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import errno
import json
import os
import platform
import re
import secrets
import shutil
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from spmdaq.record.errors import RecordError, RecordExistsError

FORMAT_NAME = "spmdaq-run"
FORMAT_VERSION = 1
STATUS_COMPLETE = "complete"
STATUS_INCOMPLETE = "incomplete"
LIBVER = ("v108", "v110")  # superblock v2: readable by HDF5 >= 1.8, no SWMR "open" flag
RESERVED_GROUPS = frozenset({"config", "seeds", "device", "steps", "sessions"})
COMPRESS_MIN_BYTES = 64 * 1024  # smaller arrays are stored contiguous, uncompressed
CHUNK_BYTES = 1 << 20
RESERVE_BASE = 512 * 1024  # disk space reserved per commit for HDF5 metadata ...
RESERVE_PER_OP = 64 * 1024  # ... and per write, on top of the data's own size
JSON_CONTENT_TYPE = "application/json"

_NAME = r"[A-Za-z0-9_][A-Za-z0-9_.\-]*"
_GROUP_RE = re.compile(rf"^{_NAME}(/{_NAME})*$")
_NAME_RE = re.compile(rf"^{_NAME}$")


def _now() -> str:
    """UTC time, ISO 8601 with microseconds and a "Z" suffix."""
    t = _dt.datetime.now(_dt.UTC).isoformat(timespec="microseconds")
    return t.replace("+00:00", "Z")


def _parse_time(text: str | None) -> _dt.datetime | None:
    return None if not text else _dt.datetime.fromisoformat(text)


# ------------------------------------------------------------------------ value conversion


def json_default(obj: Any) -> Any:
    """`json.dumps(default=...)` for numpy scalars and arrays, paths, dates and sets."""
    if isinstance(obj, np.generic):
        if np.iscomplexobj(obj):
            raise TypeError("complex values are not JSON: store them with write_arrays")
        return obj.item()
    if isinstance(obj, np.ndarray):
        if np.iscomplexobj(obj):
            raise TypeError("complex arrays are not JSON: store them with write_arrays")
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, _dt.datetime | _dt.date):
        return obj.isoformat()
    if isinstance(obj, set | frozenset):
        return sorted(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def _to_json(obj: Any, what: str) -> str:
    try:
        return json.dumps(obj, default=json_default, ensure_ascii=False)
    except (TypeError, ValueError) as exc:
        raise RecordError(f"{what}: {exc}") from exc


def _attr_value(key: str, value: Any, where: str) -> Any:
    """Convert `value` to something HDF5 stores as an attribute, or raise RecordError."""
    if not isinstance(key, str) or not key:
        raise RecordError(f"{where}: attribute names must be non-empty strings, got {key!r}")
    if isinstance(value, str):
        return value
    if isinstance(value, bool | np.bool_):
        return np.bool_(value)
    if isinstance(value, int) and not isinstance(value, bool):
        if not -(2**63) <= value < 2**63:
            raise RecordError(f"{where}: attribute {key!r} = {value} does not fit in int64")
        return np.int64(value)
    if isinstance(value, float):
        return np.float64(value)
    if isinstance(value, np.generic) and value.dtype.kind in "biufc":
        return value
    if isinstance(value, list | tuple | np.ndarray):
        arr = np.asarray(value)
        if arr.dtype.kind in "biufc":
            return arr
        if arr.dtype.kind == "U":
            return arr.astype(object)
    raise RecordError(f"{where}: attribute {key!r} has unsupported type {type(value).__name__} "
                      "(use numbers, strings, bools or arrays of them; write_json for the rest)")


def _attrs_out(attrs: h5py.AttributeManager, skip: tuple[str, ...] = ()) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in attrs.items():
        if k in skip:
            continue
        if isinstance(v, bytes):
            v = v.decode("utf-8")
        elif isinstance(v, np.generic):
            v = v.item()
        elif isinstance(v, np.ndarray) and v.dtype.kind == "O":
            v = np.array([x.decode() if isinstance(x, bytes) else x for x in v.ravel()],
                         dtype=str).reshape(v.shape)
        out[k] = v
    return out


def _check_group(group: str) -> str:
    if not isinstance(group, str) or not _GROUP_RE.match(group) or any(
            part in (".", "..") for part in group.split("/")):
        raise RecordError(f"invalid group name {group!r}: use slash-separated names of "
                          "letters, digits, '_', '.', '-' without a leading '/'")
    if group.split("/")[0] in RESERVED_GROUPS:
        raise RecordError(f"group {group!r} is reserved for the record's own metadata")
    return group


def _check_name(name: str, what: str) -> str:
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise RecordError(f"invalid {what} {name!r}: letters, digits, '_', '.', '-'")
    return name


def _array_for_hdf5(name: str, value: Any, where: str) -> np.ndarray:
    arr = np.asarray(value)
    kind = arr.dtype.kind
    if kind in "biufcS":
        return arr
    if kind == "U":
        return arr.astype(object)
    raise RecordError(f"{where}: dataset {name!r} has unsupported dtype {arr.dtype} "
                      "(numeric, bool or string arrays only)")


def _storage(arr: np.ndarray) -> dict[str, Any]:
    """Chunked gzip-1 + shuffle + fletcher32 for large numeric arrays, contiguous otherwise.

    gzip (deflate) is readable by every HDF5 build (h5dump, MATLAB, ...), unlike lzf; at
    level 1 with byte shuffle it costs ~10 ms per MB and shrinks 16-bit-quantised records.
    """
    if arr.dtype.kind not in "biufc" or arr.ndim == 0 or arr.nbytes < COMPRESS_MIN_BYTES:
        return {}
    row = arr.itemsize * int(np.prod(arr.shape[1:], dtype=np.int64))
    rows = max(1, min(arr.shape[0], CHUNK_BYTES // max(row, 1)))
    return {"chunks": (rows, *arr.shape[1:]), "compression": "gzip", "compression_opts": 1,
            "shuffle": True, "fletcher32": True}


def _string_dataset(parent: h5py.Group, name: str, text: str, **attrs: str) -> None:
    if name in parent:
        del parent[name]
    ds = parent.create_dataset(name, data=text, dtype=h5py.string_dtype("utf-8"))
    for k, v in attrs.items():
        ds.attrs[k] = v


def _read_string(ds: h5py.Dataset) -> str:
    value = ds[()]
    return value.decode("utf-8") if isinstance(value, bytes) else str(value)


def _append_log(ds: h5py.Dataset, entry: Mapping[str, Any], what: str) -> None:
    n = ds.shape[0]
    ds.resize((n + 1,))
    ds[n] = _to_json(dict(entry), what)


def _read_log(f: h5py.File, name: str) -> list[dict[str, Any]]:
    if name not in f:
        return []
    return [json.loads(s) for s in f[name].asstr()[()]]


def _seed_attr(name: str, value: Any) -> Any:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise RecordError(f"seed {name!r} must be an integer, got {type(value).__name__}")
    v = int(value)
    if -(2**63) <= v < 2**63:
        return np.int64(v)
    if 0 <= v < 2**64:
        return np.uint64(v)
    return str(v)  # SeedSequence entropy can exceed 64 bits: kept exactly as decimal text


def _session_entry(mode: str, software_version: str) -> dict[str, Any]:
    return {"mode": mode, "started": _now(), "software_version": software_version,
            "python": platform.python_version(), "numpy": np.__version__,
            "h5py": h5py.__version__, "hdf5": h5py.version.hdf5_version,
            "host": platform.node(), "pid": os.getpid()}


def _default_software_version() -> str:
    try:
        from spmdaq import __version__
    except ImportError:  # pragma: no cover - record.py used outside the package
        return "unknown"
    return str(__version__)


# ------------------------------------------------------------------------ file operations


def _clone_file(src: Path, dst: Path) -> None:
    """Copy `src` to the new file `dst` in the kernel (extent clone where supported)."""
    with open(src, "rb") as fi, open(dst, "xb") as fo:
        size = os.fstat(fi.fileno()).st_size
        copied = 0
        try:
            while copied < size:
                n = os.copy_file_range(fi.fileno(), fo.fileno(), size - copied)
                if n == 0:
                    break
                copied += n
        except OSError as exc:
            if copied or exc.errno not in (errno.EXDEV, errno.ENOSYS, errno.EOPNOTSUPP,
                                           errno.EINVAL, errno.EPERM):
                raise
            fi.seek(0)
            shutil.copyfileobj(fi, fo, 1 << 20)
            copied = size
        if copied != size:
            raise OSError(errno.EIO, f"short copy ({copied} of {size} bytes)", str(dst))
    shutil.copymode(src, dst)


def _fsync_path(path: Path, directory: bool = False) -> None:
    flags = os.O_RDONLY | (getattr(os, "O_DIRECTORY", 0) if directory else 0)
    try:
        fd = os.open(path, flags)
    except OSError:
        if directory:
            return  # some platforms cannot open directories
        raise
    try:
        os.fsync(fd)
    except OSError:
        if not directory:
            raise
    finally:
        os.close(fd)


def _reserve(path: Path, nbytes: int) -> None:
    """Allocate `nbytes` of disk space past the end of `path` (ENOSPC/EFBIG if impossible)."""
    fd = os.open(path, os.O_RDWR)
    try:
        size = os.fstat(fd).st_size
        try:
            os.posix_fallocate(fd, size, nbytes)
        except OSError as exc:
            if exc.errno not in (errno.EOPNOTSUPP, errno.EINVAL, errno.ENOSYS):
                raise
    finally:
        os.close(fd)


def _nbytes(arr: np.ndarray) -> int:
    if arr.dtype.kind == "O":  # strings: up to 4 UTF-8 bytes per character + heap overhead
        return sum(4 * len(str(x)) + 32 for x in arr.ravel())
    return int(arr.nbytes)


def _tmp_name(path: Path) -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")


def _remove_stale_tmp(path: Path) -> list[Path]:
    """Remove temporary files of `path` left by writers that are no longer alive."""
    removed = []
    pattern = re.compile(rf"^\.{re.escape(path.name)}\.(\d+)\.[0-9a-f]+\.tmp$")
    with contextlib.suppress(FileNotFoundError):
        for entry in path.parent.iterdir():
            m = pattern.match(entry.name)
            if not m:
                continue
            pid = int(m.group(1))
            alive = pid != os.getpid()
            if alive:
                try:
                    os.kill(pid, 0)
                except ProcessLookupError:
                    alive = False
                except PermissionError:
                    pass
            if not alive:
                with contextlib.suppress(FileNotFoundError):
                    entry.unlink()
                removed.append(entry)
    return removed


def _describe(exc: BaseException) -> str:
    text = str(exc) or type(exc).__name__
    if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EFBIG, errno.EDQUOT):
        return f"{text} (disk full or file size limit)"
    if "write" in text.lower() and isinstance(exc, OSError) and exc.errno is None:
        return f"{text} (is the disk full?)"
    return text


# ------------------------------------------------------------------------ writer


class _Txn:
    """Writes queued for one commit, and the in-memory state to restore if it fails."""

    __slots__ = ("ops", "saved")

    def __init__(self, saved: tuple):
        self.ops: list[tuple[str, Any, int]] = []  # (what, op(h5py.File), bytes to reserve)
        self.saved = saved


class RunRecord:
    """Writer of one run record. Every write is committed atomically before it returns (or at
    the end of the enclosing `transaction()`); between commits the file is closed."""

    def __init__(self, path: Path, *, durable: bool, steps: list[dict[str, Any]],
                 claimed: dict[str, str], status: str, lock: Any = None):
        self._path = path
        self._lock = lock  # the RecordLock this writer took itself (released at close)
        self._durable = durable
        self._steps = steps
        self._claimed = claimed
        self._pending: list[str] = []
        self._status = status
        self._txn: _Txn | None = None
        self._closed = False

    # -------------------------------------------------------------------- construction

    @classmethod
    def create(cls, path: str | os.PathLike, *, config: Mapping[str, Any],
               seeds: Mapping[str, int], device: Mapping[str, Any],
               software_version: str | None, config_toml: str | None = None,
               overwrite: bool = False, durable: bool = True, lock: Any = None) -> RunRecord:
        """Create a new record with the run's config, seeds and device description.

        `config` is the nested config dict (stored as JSON), `config_toml` its TOML text if
        the run was configured from one. Refuses an existing `path` (RecordExistsError)
        unless `overwrite`. `durable=False` skips the fsyncs (still SIGKILL-safe, not
        power-loss-safe). `software_version=None` uses `spmdaq.__version__`.

        The writer holds the record's lock (`spmdaq.record.RecordLock`, sidecar
        `<path>.lock`) until it is closed: a second writer gets RecordLockedError naming this
        one. `lock` is a RecordLock of `path` the caller already holds (and releases itself).
        """
        path = Path(path).absolute()
        if software_version is None:
            software_version = _default_software_version()
        own = _take_lock(path, lock)  # None: the caller's lock, the caller releases it
        try:
            return cls._create(path, config=config, seeds=seeds, device=device,
                               software_version=software_version, config_toml=config_toml,
                               overwrite=overwrite, durable=durable, lock=own)
        except BaseException:
            if own is not None:
                own.release()
            raise

    @classmethod
    def _create(cls, path: Path, *, config: Mapping[str, Any], seeds: Mapping[str, int],
                device: Mapping[str, Any], software_version: str, config_toml: str | None,
                overwrite: bool, durable: bool, lock: Any) -> RunRecord:
        if path.exists() and not overwrite:
            raise RecordExistsError(f"run record {path} already exists; pass overwrite=True "
                                    "or choose another path (resume with RunRecord.resume)")
        if not isinstance(config, Mapping):
            raise RecordError(f"config must be a mapping, got {type(config).__name__}")
        config_json = _to_json(dict(config), "config is not JSON serialisable")
        device_json = _to_json(dict(device), "device is not JSON serialisable")
        seed_attrs = {str(k): _seed_attr(str(k), v) for k, v in seeds.items()}
        device_attrs = {}
        for k, v in device.items():
            with contextlib.suppress(RecordError):
                if isinstance(v, str | int | float | bool | np.generic):
                    device_attrs[str(k)] = _attr_value(str(k), v, "device")
        path.parent.mkdir(parents=True, exist_ok=True)
        _remove_stale_tmp(path)

        tmp = _tmp_name(path)
        created = _now()
        try:
            with h5py.File(tmp, "w-", libver=LIBVER) as f:
                f.attrs.update({"format": FORMAT_NAME, "format_version": FORMAT_VERSION,
                                "status": STATUS_INCOMPLETE, "error": "", "created": created,
                                "updated": created, "finalized": "", "revision": 0,
                                "software_version": str(software_version)})
                g = f.create_group("config")
                _string_dataset(g, "json", config_json, content_type=JSON_CONTENT_TYPE)
                if config_toml is not None:
                    _string_dataset(g, "toml", str(config_toml), content_type="application/toml")
                f.create_group("seeds").attrs.update(seed_attrs)
                g = f.create_group("device")
                _string_dataset(g, "json", device_json, content_type=JSON_CONTENT_TYPE)
                g.attrs.update(device_attrs)
                for name in ("steps", "sessions"):
                    f.create_group(name).create_dataset(
                        "log", shape=(0,), maxshape=(None,), chunks=(64,),
                        dtype=h5py.string_dtype("utf-8"))
                _append_log(f["sessions/log"], _session_entry("create", software_version),
                            "session")
                f.flush()
            _verify(tmp, 0)
            if durable:
                _fsync_path(tmp)
            if overwrite:
                os.replace(tmp, path)
            else:
                try:
                    os.link(tmp, path)  # atomic "create if absent"
                except FileExistsError:
                    raise RecordExistsError(f"run record {path} already exists") from None
                except OSError:  # filesystem without hard links
                    if path.exists():
                        raise RecordExistsError(f"run record {path} already exists") from None
                    os.replace(tmp, path)
            if durable:
                _fsync_path(path.parent, directory=True)
        except RecordError:
            raise
        except Exception as exc:
            raise RecordError(f"could not create run record {path}: {_describe(exc)}") from exc
        finally:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
        return cls(path, durable=durable, steps=[], claimed={}, status=STATUS_INCOMPLETE,
                   lock=lock)

    @classmethod
    def resume(cls, path: str | os.PathLike, *, software_version: str | None = None,
               durable: bool = True, lock: Any = None) -> RunRecord:
        """Reopen an incomplete record to append further steps.

        Refuses a complete record (RecordError). The last session's error is moved into the
        new session's log entry; groups written after the last completed step (an
        interrupted step) may be written again. Takes the record's lock like `create`.
        """
        path = Path(path).absolute()
        own = _take_lock(path, lock)  # None: the caller's lock, the caller releases it
        try:
            return cls._resume(path, software_version=software_version, durable=durable,
                               lock=own)
        except BaseException:
            if own is not None:
                own.release()
            raise

    @classmethod
    def _resume(cls, path: Path, *, software_version: str | None, durable: bool,
                lock: Any) -> RunRecord:
        reader = open_record(path)
        with reader:
            status, error = reader.status, reader.error
            log = reader.step_log
            finalized = reader.finalized
        if status == STATUS_COMPLETE:
            raise RecordError(f"run record {path} is complete (finalized {finalized}); a "
                              "complete record is not reopened: start a new run")
        claimed = {g: e["name"] for e in log for g in e.get("groups", [])}
        _remove_stale_tmp(path)
        rec = cls(path, durable=durable, steps=log, claimed=claimed, status=status, lock=lock)
        entry = _session_entry("resume", software_version or _default_software_version())
        entry["resumed_after"] = {"status": status, "error": error,
                                  "steps": [e["name"] for e in log]}

        def start(f: h5py.File) -> None:
            _append_log(f["sessions/log"], entry, "session")
            f.attrs["error"] = ""

        rec._write("the resume session entry", start)
        return rec

    # -------------------------------------------------------------------- properties

    @property
    def path(self) -> Path:
        return self._path

    @property
    def steps(self) -> list[str]:
        """Names of the completed steps, in order."""
        return [e["name"] for e in self._steps]

    @property
    def step_log(self) -> list[dict[str, Any]]:
        """Completed steps: dicts with index, name, time, info, groups."""
        return json.loads(json.dumps(self._steps))

    @property
    def status(self) -> str:
        return self._status

    @property
    def closed(self) -> bool:
        return self._closed

    # -------------------------------------------------------------------- transactions

    @contextlib.contextmanager
    def transaction(self) -> Iterator[RunRecord]:
        """Group writes into one commit: all of them are in the file, or none of them.

        The writes are checked when called and carried out together at the end of the block
        (a commit failure raises RecordError there). Nested transactions join the outer one.
        An exception inside discards the whole transaction (the file keeps its previous
        version) and propagates.
        """
        with self._transaction():
            yield self

    @contextlib.contextmanager
    def _transaction(self) -> Iterator[RunRecord]:
        self._check_open()
        if self._txn is not None:
            yield self
            return
        self._txn = _Txn((list(self._steps), dict(self._claimed), list(self._pending),
                          self._status))
        try:
            yield self
            ops = self._txn.ops
            if ops:
                self._commit(ops)
        except BaseException:
            self._steps, self._claimed, self._pending, self._status = self._txn.saved
            raise
        finally:
            self._txn = None

    def _write(self, what: str, op, nbytes: int = 0) -> None:
        """Queue `op(h5py.File)` in the current transaction (or commit it at once)."""
        with self._transaction():
            assert self._txn is not None
            self._txn.ops.append((what, op, nbytes))

    def _commit(self, ops: list[tuple[str, Any, int]]) -> None:
        """Copy the record, reserve disk space, apply `ops`, verify, rename over the record.

        The space is reserved (posix_fallocate) before HDF5 opens the copy, so a full disk
        fails here, cleanly, instead of inside HDF5 (whose state after a failed write is not
        recoverable: h5py may even crash at exit). HDF5 truncates the unused reserve at close.
        """
        what = ", ".join(w for w, _, _ in ops)
        reserve = RESERVE_BASE + sum(int(n * 1.01) + RESERVE_PER_OP for _, _, n in ops)
        tmp = _tmp_name(self._path)
        stage = "copying it to " + tmp.name
        try:
            _clone_file(self._path, tmp)
            stage = f"reserving {reserve / 1e6:.1f} MB for it"
            _reserve(tmp, reserve)
            stage = "writing it"
            with h5py.File(tmp, "r+", libver=LIBVER) as f:
                revision = int(f.attrs["revision"]) + 1
                for _, op, _ in ops:
                    op(f)
                f.attrs["revision"] = revision
                f.attrs["updated"] = _now()
                f.flush()
            stage = "verifying it"
            _verify(tmp, revision)
            if self._durable:
                _fsync_path(tmp)
            stage = "renaming it over the record"
            os.replace(tmp, self._path)
        except Exception as exc:
            with contextlib.suppress(OSError):
                tmp.unlink()
            raise RecordError(f"could not write {what} to run record {self._path} ({stage} "
                              f"failed): {_describe(exc)}; the record keeps its previous "
                              "version") from exc
        if self._durable:
            _fsync_path(self._path.parent, directory=True)

    def _check_open(self) -> None:
        if self._closed:
            raise RecordError(f"run record {self._path} is closed for writing "
                              f"(status {self._status!r})")

    def _check_unclaimed(self, group: str) -> None:
        step = self._claimed.get(group)
        if step is not None:
            raise RecordError(f"group {group!r} of run record {self._path} belongs to the "
                              f"completed step {step!r} and is not rewritten")

    def _touch(self, group: str) -> None:
        if group not in self._pending:
            self._pending.append(group)

    # -------------------------------------------------------------------- writes

    def write_arrays(self, group: str, arrays: Mapping[str, Any],
                     attrs: Mapping[str, Any] | None = None, *,
                     units: Mapping[str, str] | None = None,
                     dataset_attrs: Mapping[str, Mapping[str, Any]] | None = None) -> None:
        """Write `arrays` as datasets of `group` (created if needed) and merge `attrs` into
        the group's attributes.

        `units[name]` becomes dataset attribute "units" (SI or "V"); `dataset_attrs[name]`
        further dataset attributes. Datasets of the same name are replaced unless the group
        belongs to a completed step (then RecordError). Arrays of 64 KiB or more are stored
        chunked with gzip level 1, byte shuffle and a Fletcher-32 checksum.
        """
        self._check_open()
        _check_group(group)
        self._check_unclaimed(group)
        where = f"group {group!r}"
        data = {_check_name(k, "dataset name"): _array_for_hdf5(k, v, where)
                for k, v in arrays.items()}
        units = dict(units or {})
        dataset_attrs = dict(dataset_attrs or {})
        for key in (*units, *dataset_attrs):
            if key not in data:
                raise RecordError(f"{where}: units/dataset_attrs name {key!r} is not among the "
                                  f"arrays {sorted(data)}")
        ds_attrs = {k: {a: _attr_value(a, v, f"{where}/{k}") for a, v in m.items()}
                    for k, m in dataset_attrs.items()}
        for k, u in units.items():
            ds_attrs.setdefault(k, {})["units"] = _attr_value("units", str(u), where)
        group_attrs = {k: _attr_value(k, v, where) for k, v in (attrs or {}).items()}

        def op(f: h5py.File) -> None:
            g = f.require_group(group)
            for name, arr in data.items():
                if name in g:
                    del g[name]
                ds = g.create_dataset(name, data=arr, **_storage(arr))
                ds.attrs.update(ds_attrs.get(name, {}))
            g.attrs.update(group_attrs)

        names = ", ".join(data) if data else "attributes only"
        self._write(f"group {group!r} ({names})", op, sum(_nbytes(a) for a in data.values()))
        self._touch(group)

    def write_attrs(self, group: str, attrs: Mapping[str, Any]) -> None:
        """Merge `attrs` into the attributes of `group` (created if needed)."""
        self._check_open()
        _check_group(group)
        self._check_unclaimed(group)
        values = {k: _attr_value(k, v, f"group {group!r}") for k, v in attrs.items()}

        def op(f: h5py.File) -> None:
            f.require_group(group).attrs.update(values)

        self._write(f"attributes of {group!r}", op)
        self._touch(group)

    def write_json(self, group: str, name: str, obj: Any) -> None:
        """Store a JSON-serialisable `obj` as the UTF-8 string dataset `group/name`
        (attribute content_type = "application/json"). numpy scalars and arrays become
        numbers and lists; NaN and infinities are kept (as JSON's NaN/Infinity tokens)."""
        self._check_open()
        _check_group(group)
        _check_name(name, "dataset name")
        self._check_unclaimed(group)
        text = _to_json(obj, f"{group}/{name} is not JSON serialisable")

        def op(f: h5py.File) -> None:
            _string_dataset(f.require_group(group), name, text, content_type=JSON_CONTENT_TYPE)

        self._write(f"JSON {group}/{name}", op, len(text.encode("utf-8")))
        self._touch(group)

    def complete_step(self, name: str, info: Mapping[str, Any] | None = None) -> None:
        """Append step `name` to the step log with a UTC timestamp and `info` (JSON).

        The step claims the groups written since the previous step: they are not rewritten
        afterwards, and a resumed run knows they are complete. Step names are unique.
        """
        self._check_open()
        _check_name(name, "step name")
        if name in self.steps:
            raise RecordError(f"step {name!r} is already complete in run record {self._path}")
        entry = {"index": len(self._steps), "name": name, "time": _now(),
                 "info": dict(info or {}), "groups": list(self._pending)}
        _to_json(entry, f"info of step {name!r} is not JSON serialisable")

        def op(f: h5py.File) -> None:
            _append_log(f["steps/log"], entry, f"step {name!r}")

        with self._transaction():
            self._write(f"step {name!r}", op)
            self._steps.append(entry)
            for g in self._pending:
                self._claimed[g] = name
            self._pending = []

    # -------------------------------------------------------------------- end of run

    def finalize(self, status: str = STATUS_COMPLETE) -> None:
        """Write the final status (the last commit) and close the writer."""
        self._check_open()
        if not isinstance(status, str) or not status:
            raise RecordError(f"invalid status {status!r}")
        if self._txn is not None:
            raise RecordError("finalize() inside a transaction: finish the transaction first")

        def op(f: h5py.File) -> None:
            f.attrs["status"] = status
            f.attrs["finalized"] = _now()

        self._write(f"status {status!r}", op)
        self._status = status
        self._closed = True
        self._release()

    def fail(self, message: str) -> None:
        """Mark the record incomplete with `message` as its error, then close the writer.

        If the error cannot be written (disk full), the record still reads as incomplete,
        since "complete" is only ever written by finalize; RecordError is raised.
        """
        if self._closed:
            return
        if self._txn is not None:  # called inside a transaction: its writes are dropped
            self._txn.ops.clear()
            self._closed = True
            raise RecordError("fail() inside a transaction: mark the record from outside it")
        try:
            def op(f: h5py.File) -> None:
                f.attrs["status"] = STATUS_INCOMPLETE
                f.attrs["error"] = str(message)
                f.attrs["failed"] = _now()

            self._write("the error message", op)
            self._status = STATUS_INCOMPLETE
        finally:
            self._closed = True
            self._release()

    def close(self) -> None:
        """Stop writing. The file is already closed and committed; an unfinalized record
        stays "incomplete" and can be resumed."""
        self._closed = True
        self._release()

    def _release(self) -> None:
        lock, self._lock = self._lock, None
        if lock is not None:
            lock.release()

    def __enter__(self) -> RunRecord:
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is not None and not self._closed:
            text = f"{exc_type.__name__}: {exc}" if str(exc) else exc_type.__name__
            try:
                self.fail(text)
            except RecordError as rec_exc:
                if hasattr(exc, "add_note"):
                    exc.add_note(f"(the run record could not be marked failed: {rec_exc})")
        self.close()
        return False

    def __repr__(self) -> str:
        return (f"RunRecord({str(self._path)!r}, status={self._status!r}, "
                f"steps={len(self._steps)}, closed={self._closed})")


def _take_lock(path: Path, lock: Any) -> Any:
    """A new writer lock of `path` (the writer's own), or None if the caller holds `lock`."""
    from spmdaq.record.guard import RecordLock

    if lock is None:
        return RecordLock(path).acquire()
    if not lock.held or Path(lock.record) != path:
        raise RecordError(f"the lock handed to the writer of {path} is not held for it")
    return None


def _verify(path: Path, revision: int) -> None:
    """Re-open a just written file read-only: the commit must be a readable record."""
    with h5py.File(path, "r", locking=False) as f:
        if f.attrs.get("format") != FORMAT_NAME or int(f.attrs["revision"]) != revision:
            raise OSError(errno.EIO, "verification of the written file failed", str(path))
        f["steps/log"].shape  # noqa: B018 - touches the step log's metadata


# ------------------------------------------------------------------------ reader


def _open_readonly(path: Path) -> h5py.File:
    """h5py.File(path, "r"), with errors a user can read: FileNotFoundError,
    PermissionError, or RecordError saying what is wrong with the file."""
    try:
        return h5py.File(path, "r", locking=False)
    except OSError as exc:
        if not path.exists():
            raise FileNotFoundError(errno.ENOENT, "no such run record", str(path)) from None
        if path.is_dir():
            raise RecordError(f"{path} is a directory, not a run record") from None
        if not os.access(path, os.R_OK):
            raise PermissionError(errno.EACCES, "permission denied reading run record",
                                  str(path)) from None
        text = str(exc)
        if "file signature not found" in text:
            why = "not an HDF5 file"
        elif "truncated file" in text:
            m = re.search(r"eof = (\d+).*stored_eof = (\d+)", text)
            why = (f"truncated HDF5 file ({m.group(1)} of {m.group(2)} bytes)" if m else
                   "truncated HDF5 file")
        else:
            why = " ".join(text.split())
        raise RecordError(f"cannot read run record {path}: {why}") from None


class GroupData(dict):
    """Datasets of one group as numpy arrays (str for scalar strings); `.attrs` holds the
    group's attributes, `.units` the "units" attribute per dataset, `.dataset_attrs` all
    dataset attributes, `.json` the decoded JSON datasets."""

    def __init__(self, name: str):
        super().__init__()
        self.name = name
        self.attrs: dict[str, Any] = {}
        self.units: dict[str, str] = {}
        self.dataset_attrs: dict[str, dict[str, Any]] = {}
        self.json: dict[str, Any] = {}


class RecordReader:
    """Read-only view of a run record. Each access opens and closes the file, unless the
    reader is used as a context manager (one open handle, one consistent version)."""

    def __init__(self, path: str | os.PathLike):
        self._path = Path(path)
        self._file: h5py.File | None = None
        with self._open() as f:
            if f.attrs.get("format") != FORMAT_NAME:
                raise RecordError(f"{self._path} is not a spmdaq run record "
                                  f"(format attribute {f.attrs.get('format')!r})")
            version = int(f.attrs.get("format_version", 0))
            if version > FORMAT_VERSION:
                raise RecordError(f"{self._path} has record format version {version}; this "
                                  f"spmdaq reads up to {FORMAT_VERSION}")

    @contextlib.contextmanager
    def _open(self) -> Iterator[h5py.File]:
        if self._file is not None:
            yield self._file
            return
        f = _open_readonly(self._path)
        try:
            yield f
        finally:
            f.close()

    def __enter__(self) -> RecordReader:
        if self._file is None:
            self._file = _open_readonly(self._path)
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def _attr(self, name: str, default: Any = None) -> Any:
        with self._open() as f:
            value = f.attrs.get(name, default)
        if isinstance(value, bytes):
            value = value.decode("utf-8")
        return value.item() if isinstance(value, np.generic) else value

    @property
    def path(self) -> Path:
        return self._path

    @property
    def status(self) -> str:
        return str(self._attr("status", STATUS_INCOMPLETE))

    @property
    def complete(self) -> bool:
        return self.status == STATUS_COMPLETE

    @property
    def error(self) -> str | None:
        return self._attr("error") or None

    @property
    def software_version(self) -> str:
        return str(self._attr("software_version", ""))

    @property
    def format_version(self) -> int:
        return int(self._attr("format_version", 0))

    @property
    def revision(self) -> int:
        return int(self._attr("revision", 0))

    @property
    def created(self) -> _dt.datetime:
        return _parse_time(self._attr("created"))

    @property
    def updated(self) -> _dt.datetime:
        return _parse_time(self._attr("updated"))

    @property
    def finalized(self) -> _dt.datetime | None:
        return _parse_time(self._attr("finalized"))

    @property
    def step_log(self) -> list[dict[str, Any]]:
        with self._open() as f:
            return _read_log(f, "steps/log")

    @property
    def steps(self) -> list[str]:
        return [e["name"] for e in self.step_log]

    @property
    def sessions(self) -> list[dict[str, Any]]:
        with self._open() as f:
            return _read_log(f, "sessions/log")

    @property
    def config(self) -> dict[str, Any]:
        with self._open() as f:
            return json.loads(_read_string(f["config/json"]))

    @property
    def config_toml(self) -> str | None:
        with self._open() as f:
            return _read_string(f["config/toml"]) if "config/toml" in f else None

    @property
    def seeds(self) -> dict[str, int]:
        with self._open() as f:
            return {k: int(v) for k, v in _attrs_out(f["seeds"].attrs).items()}

    @property
    def device(self) -> dict[str, Any]:
        with self._open() as f:
            return json.loads(_read_string(f["device/json"]))

    def groups(self, prefix: str = "") -> list[str]:
        """All group paths (no leading '/') starting with `prefix`, sorted."""
        found: list[str] = []
        with self._open() as f:
            f.visititems(lambda name, obj: found.append(name)
                         if isinstance(obj, h5py.Group) and name.startswith(prefix) else None)
        return sorted(found)

    def __contains__(self, group: str) -> bool:
        with self._open() as f:
            return group in f and isinstance(f[group], h5py.Group)

    def __getitem__(self, group: str) -> GroupData:
        out = GroupData(group)
        with self._open() as f:
            if group not in f or not isinstance(f[group], h5py.Group):
                raise KeyError(f"no group {group!r} in run record {self._path}")
            g = f[group]
            out.attrs = _attrs_out(g.attrs)
            for name, ds in g.items():
                if not isinstance(ds, h5py.Dataset):
                    continue
                a = _attrs_out(ds.attrs)
                out.dataset_attrs[name] = a
                if "units" in a:
                    out.units[name] = a["units"]
                if ds.dtype.kind == "O" or h5py.check_string_dtype(ds.dtype) is not None:
                    if a.get("content_type") == JSON_CONTENT_TYPE:
                        out.json[name] = json.loads(_read_string(ds))
                        continue
                    value = ds.asstr()[()]
                    out[name] = str(value) if ds.shape == () else np.array(value, dtype=str)
                else:
                    out[name] = ds[()]
        return out

    def attrs(self, group: str) -> dict[str, Any]:
        """The attributes of `group` alone, without reading its datasets (a thermal
        calibration's group holds a 1.5 M-sample trace its attributes summarise)."""
        with self._open() as f:
            if group not in f or not isinstance(f[group], h5py.Group):
                raise KeyError(f"no group {group!r} in run record {self._path}")
            return _attrs_out(f[group].attrs)

    def json(self, group: str, name: str) -> Any:
        with self._open() as f:
            key = f"{group}/{name}"
            if key not in f:
                raise KeyError(f"no dataset {key!r} in run record {self._path}")
            return json.loads(_read_string(f[key]))

    def __repr__(self) -> str:
        return f"RecordReader({str(self._path)!r})"


def open_record(path: str | os.PathLike) -> RecordReader:
    """Open a run record read-only (RecordError if `path` is not one)."""
    return RecordReader(path)


__all__ = ["FORMAT_NAME", "FORMAT_VERSION", "GroupData", "RecordError", "RecordExistsError",
           "RecordReader", "RunRecord", "open_record"]


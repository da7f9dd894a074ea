"""The MDR elements' recursion (`spmdaq.analysis.receding`) as machine code, compiled by LLVM
through llvmlite (numba's own backend) from the IR below, its object code cached on disk
(`cache_paths`) so that later processes only load it (~1 ms against ~0.07 s to compile).

Why not numba: its import, its target registries and the load of a cached kernel cost
`spmdaq analyze` about 1 s before the ~0.1 s the loop takes; llvmlite alone loads in ~0.05 s
and compiles this module in ~0.05 s (0.01 s without the IR passes, which make the loop
15-25 % faster: as fast as numba's on a map pixel). The IR performs the recursion's
floating-point operations in the order the module docstring of `receding` writes them, with
no fast-math flags (no reassociation, no fused multiply-add), so the result is what an
IEEE-754 double evaluation of that loop gives, to the bit (`tests/test_analysis_receding.py`
holds it against a plain Python loop).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import threading
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

# void mdr(h[nt], nt, g[ne], ne, scale, q[ne] (in/out), eta[ne*np] (in/out), a[np],
#          beta[np], c[np], np, j_eff, clamp, force[nt] (out))
_IR = r"""
define void @mdr(ptr noalias %h, i64 %nt, ptr noalias %g, i64 %ne, double %scale,
                 ptr noalias %q, ptr noalias %eta, ptr noalias %a, ptr noalias %beta,
                 ptr noalias %c, i64 %np, double %jeff, i32 %clamp, ptr noalias %force) {
entry:
  %docl = icmp ne i32 %clamp, 0
  %hast = icmp sgt i64 %nt, 0
  %hase = icmp sgt i64 %ne, 0
  %hasp = icmp sgt i64 %np, 0
  br i1 %hast, label %tloop, label %done

tloop:
  %t = phi i64 [ 0, %entry ], [ %tn, %tend ]
  %hp = getelementptr double, ptr %h, i64 %t
  %ht = load double, ptr %hp
  br i1 %hase, label %jloop, label %tend

jloop:
  %j = phi i64 [ 0, %tloop ], [ %jn, %uend ]
  %tot = phi double [ 0.0, %tloop ], [ %tot2, %uend ]
  %qp = getelementptr double, ptr %q, i64 %j
  %qj = load double, ptr %qp
  %row = mul i64 %j, %np
  br i1 %hasp, label %iloop, label %iend

iloop:
  %i = phi i64 [ 0, %jloop ], [ %in, %iloop ]
  %mem = phi double [ 0.0, %jloop ], [ %mem2, %iloop ]
  %ap = getelementptr double, ptr %a, i64 %i
  %ai = load double, ptr %ap
  %bp = getelementptr double, ptr %beta, i64 %i
  %bi = load double, ptr %bp
  %cp = getelementptr double, ptr %c, i64 %i
  %ci = load double, ptr %cp
  %k = add i64 %row, %i
  %ep = getelementptr double, ptr %eta, i64 %k
  %ek = load double, ptr %ep
  %x1 = fmul double %bi, %qj
  %x2 = fmul double %ai, %ek
  %x3 = fsub double %x1, %x2
  %x4 = fmul double %ci, %x3
  %mem2 = fadd double %mem, %x4
  %in = add i64 %i, 1
  %imore = icmp slt i64 %in, %np
  br i1 %imore, label %iloop, label %iend

iend:
  %memf = phi double [ 0.0, %jloop ], [ %mem2, %iloop ]
  %gp = getelementptr double, ptr %g, i64 %j
  %gj = load double, ptr %gp
  %y1 = fsub double %ht, %gj
  %y2 = fsub double %y1, %memf
  %qn0 = fdiv double %y2, %jeff
  %neg = fcmp olt double %qn0, 0.0
  %cut = and i1 %neg, %docl
  %qn = select i1 %cut, double 0.0, double %qn0
  %dq = fsub double %qn, %qj
  br i1 %hasp, label %uloop, label %uend

uloop:
  %u = phi i64 [ 0, %iend ], [ %un, %uloop ]
  %aup = getelementptr double, ptr %a, i64 %u
  %au = load double, ptr %aup
  %bup = getelementptr double, ptr %beta, i64 %u
  %bu = load double, ptr %bup
  %ku = add i64 %row, %u
  %eup = getelementptr double, ptr %eta, i64 %ku
  %eu = load double, ptr %eup
  %z1 = fmul double %au, %eu
  %z2 = fmul double %bu, %dq
  %z3 = fadd double %z1, %z2
  store double %z3, ptr %eup
  %un = add i64 %u, 1
  %umore = icmp slt i64 %un, %np
  br i1 %umore, label %uloop, label %uend

uend:
  store double %qn, ptr %qp
  %tot2 = fadd double %tot, %qn
  %jn = add i64 %j, 1
  %jmore = icmp slt i64 %jn, %ne
  br i1 %jmore, label %jloop, label %tend

tend:
  %totf = phi double [ 0.0, %tloop ], [ %tot2, %uend ]
  %f = fmul double %scale, %totf
  %fp = getelementptr double, ptr %force, i64 %t
  store double %f, ptr %fp
  %tn = add i64 %t, 1
  %tmore = icmp slt i64 %tn, %nt
  br i1 %tmore, label %tloop, label %done

done:
  ret void
}
"""

_D = ctypes.POINTER(ctypes.c_double)
_SIGNATURE = ctypes.CFUNCTYPE(None, _D, ctypes.c_int64, _D, ctypes.c_int64, ctypes.c_double,
                              _D, _D, _D, _D, _D, ctypes.c_int64, ctypes.c_double,
                              ctypes.c_int32, _D)
_lock = threading.Lock()
_compiled: list = []  # [function, engine]: the engine owns the code and must stay alive


def _target_machine(llvm):
    llvm.initialize_native_target()
    llvm.initialize_native_asmprinter()
    target = llvm.Target.from_default_triple()
    return target.create_target_machine(
        cpu=llvm.get_host_cpu_name(), features=llvm.get_host_cpu_features().flatten(), opt=3)


def _object_code(llvm, machine) -> bytes:
    """The IR, optimised and compiled to this machine's object code."""
    module = llvm.parse_assembly(_IR)
    module.verify()
    try:  # the new pass manager (llvmlite >= 0.44); the result is the same without
        tuning = llvm.create_pipeline_tuning_options(speed_level=3)
        # the element-wise updates vectorise; the reductions (mem, the force's sum)
        # do not: without fast-math LLVM keeps their order
        tuning.loop_vectorization = True
        tuning.slp_vectorization = True
        builder = llvm.create_pass_builder(machine, tuning)
    except AttributeError:  # pragma: no cover - an llvmlite without it: ~15 % slower
        builder = None
    if builder is not None:
        builder.getModulePassManager().run(module, builder)
    return bytes(machine.emit_object(module))


def cache_paths(llvm, machine) -> list[Path]:
    """Where the compiled object is kept (first writable wins): the package's __pycache__,
    as numba's cache, else the user's cache directory. The name holds a hash of the IR, the
    llvmlite version, the target triple, the CPU and its features: another machine, CPU or
    llvmlite compiles afresh."""
    key = hashlib.sha256("\n".join([
        _IR, repr(getattr(llvm, "llvm_version_info", "")), _llvmlite_version(), machine.triple,
        llvm.get_host_cpu_name(), llvm.get_host_cpu_features().flatten()]).encode()
    ).hexdigest()[:20]
    name = f"_mdr_jit-{key}.o"
    user = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "spmdaq"
    return [Path(__file__).parent / "__pycache__" / name, user / name]


def _llvmlite_version() -> str:
    import llvmlite

    return str(getattr(llvmlite, "__version__", ""))


def _store(paths: list[Path], obj: bytes) -> None:
    for path in paths:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f"{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
            tmp.write_bytes(hashlib.sha256(obj).digest() + obj)
            os.replace(tmp, path)
            return
        except OSError:
            continue


def _read(path: Path) -> bytes:
    """The object code stored at path, checked against its stored SHA-256 (a file damaged or
    cut short is compiled afresh, never loaded)."""
    data = path.read_bytes()
    digest, obj = data[:32], data[32:]
    if len(data) <= 32 or hashlib.sha256(obj).digest() != digest:
        raise RuntimeError(f"{path}: damaged")
    return obj


def _load(llvm, machine, obj: bytes):
    """(function, engine) from object code: the engine owns the code and must stay alive."""
    engine = llvm.create_mcjit_compiler(llvm.parse_assembly(""), machine)
    engine.add_object_file(llvm.ObjectFileRef.from_data(obj))
    engine.finalize_object()
    address = engine.get_function_address("mdr")
    if not address:
        raise RuntimeError("the object code has no mdr")
    return _SIGNATURE(address), engine


def compiled_kernel(paths: list[Path] | None = None):
    """(function, engine) of the recursion: loaded from the first of `paths` (default
    `cache_paths`) that holds valid object code, else compiled and stored at the first
    writable one. The engine owns the code and must stay alive while the function is used."""
    import llvmlite.binding as llvm

    machine = _target_machine(llvm)
    paths = cache_paths(llvm, machine) if paths is None else paths
    for path in paths:
        try:
            return _load(llvm, machine, _read(path))
        except (OSError, RuntimeError):
            continue
    obj = _object_code(llvm, machine)
    loaded = _load(llvm, machine, obj)
    _store(paths, obj)
    return loaded


def _kernel():
    """The process's compiled recursion (`compiled_kernel`): LLVM's passes and code
    generation cost ~0.07 s of every `spmdaq analyze`, loading the cached object ~1 ms."""
    if _compiled:
        return _compiled[0]
    with _lock:
        if not _compiled:
            _compiled.extend(compiled_kernel())
    return _compiled[0]


def _ptr(x: NDArray) -> ctypes._Pointer:
    return x.ctypes.data_as(_D)


def _vector(x, name: str) -> NDArray:
    v = np.ascontiguousarray(x, dtype=np.float64)
    if v.ndim != 1:
        raise ValueError(f"{name} must be one-dimensional, got shape {v.shape}")
    return v


def mdr(h: NDArray, g: NDArray, scale: float, q0: NDArray, a: NDArray, beta: NDArray,
        c: NDArray, j_eff: float, *, clamp: bool = True, kernel=None) -> NDArray:
    """The elements' recursion over the indentation history h (m, n_t samples): per step
    and element j, mem = sum_i c_i (beta_i q_j - a_i eta_ji), q_j' = (h - g_j - mem) / j_eff
    (cut at 0 when `clamp`: the element leaves the contact), eta_ji' = a_i eta_ji +
    beta_i (q_j' - q_j); returns scale * sum_j q_j per step. q0: the elements' initial line
    forces (N/m), eta starts at 0; g (m) the equivalent profile; a, beta, c (1/Pa) and j_eff
    (1/Pa) the Prony terms' step coefficients (`receding` module docstring). kernel: another
    compiled recursion than the process's (`compiled_kernel`; for tests)."""
    h, g, q = _vector(h, "h"), _vector(g, "g"), _vector(q0, "q0").copy()
    a, beta, c = _vector(a, "a"), _vector(beta, "beta"), _vector(c, "c")
    if q.size != g.size or beta.size != a.size or c.size != a.size:
        raise ValueError("q0 must match g, and beta and c must match a")
    eta = np.zeros(g.size * a.size)
    force = np.empty(h.size)
    (kernel or _kernel())(_ptr(h), h.size, _ptr(g), g.size, float(scale), _ptr(q), _ptr(eta),
                          _ptr(a), _ptr(beta), _ptr(c), a.size, float(j_eff),
                          int(bool(clamp)), _ptr(force))
    return force

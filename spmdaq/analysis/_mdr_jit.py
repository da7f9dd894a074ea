"""The MDR elements' recursion (`spmdaq.analysis.receding`) as machine code, compiled once per
process by LLVM through llvmlite (numba's own backend) from the IR below.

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
import threading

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


def _kernel():
    if _compiled:
        return _compiled[0]
    with _lock:
        if not _compiled:
            import llvmlite.binding as llvm

            llvm.initialize_native_target()
            llvm.initialize_native_asmprinter()
            target = llvm.Target.from_default_triple()
            machine = target.create_target_machine(
                cpu=llvm.get_host_cpu_name(), features=llvm.get_host_cpu_features().flatten(),
                opt=3)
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
            engine = llvm.create_mcjit_compiler(module, machine)
            engine.finalize_object()
            fn = _SIGNATURE(engine.get_function_address("mdr"))
            _compiled.extend([fn, engine])
    return _compiled[0]


def _ptr(x: NDArray) -> ctypes._Pointer:
    return x.ctypes.data_as(_D)


def _vector(x, name: str) -> NDArray:
    v = np.ascontiguousarray(x, dtype=np.float64)
    if v.ndim != 1:
        raise ValueError(f"{name} must be one-dimensional, got shape {v.shape}")
    return v


def mdr(h: NDArray, g: NDArray, scale: float, q0: NDArray, a: NDArray, beta: NDArray,
        c: NDArray, j_eff: float, *, clamp: bool = True) -> NDArray:
    """The elements' recursion over the indentation history h (m, n_t samples): per step
    and element j, mem = sum_i c_i (beta_i q_j - a_i eta_ji), q_j' = (h - g_j - mem) / j_eff
    (cut at 0 when `clamp`: the element leaves the contact), eta_ji' = a_i eta_ji +
    beta_i (q_j' - q_j); returns scale * sum_j q_j per step. q0: the elements' initial line
    forces (N/m), eta starts at 0; g (m) the equivalent profile; a, beta, c (1/Pa) and j_eff
    (1/Pa) the Prony terms' step coefficients (`receding` module docstring)."""
    h, g, q = _vector(h, "h"), _vector(g, "g"), _vector(q0, "q0").copy()
    a, beta, c = _vector(a, "a"), _vector(beta, "beta"), _vector(c, "c")
    if q.size != g.size or beta.size != a.size or c.size != a.size:
        raise ValueError("q0 must match g, and beta and c must match a")
    eta = np.zeros(g.size * a.size)
    force = np.empty(h.size)
    _kernel()(_ptr(h), h.size, _ptr(g), g.size, float(scale), _ptr(q), _ptr(eta), _ptr(a),
              _ptr(beta), _ptr(c), a.size, float(j_eff), int(bool(clamp)), _ptr(force))
    return force

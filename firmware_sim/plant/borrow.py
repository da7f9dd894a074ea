"""Borrowed array views for the compiled kernels: no reference counting in hot loops.

numba counts references on every array a compiled function hands to another one (the
kernel's helpers, even when inlined), an atomic increment and decrement per array per call.
In the plant's sub-step loop that was most of the cost of a contact step (about 225 of
275 ns per unilateral-contact step on the 2-core bench machine, 51 ns without). A borrowed
view has the same data, shape and strides and no owner, so numba does not count it.

Only for arrays whose owner outlives every use of the view: the kernel's arguments, which
the calling Python code holds for the whole call. Never return a borrowed view.
"""

from __future__ import annotations

import numpy as np
from numba.core import cgutils
from numba.extending import intrinsic, overload


def borrowed(a: np.ndarray) -> np.ndarray:
    """The array itself when interpreted (the kernels' pure-Python form); compiled, a view
    without an owner (see the module docstring)."""
    return a


@intrinsic
def _borrowed(typingctx, arr):
    def codegen(context, builder, signature, args):
        src = context.make_array(signature.args[0])(context, builder, value=args[0])
        dst = context.make_array(signature.return_type)(context, builder)
        for name in ("nitems", "itemsize", "data", "shape", "strides"):
            setattr(dst, name, getattr(src, name))
        dst.meminfo = cgutils.get_null_value(dst.meminfo.type)
        dst.parent = cgutils.get_null_value(dst.parent.type)
        return dst._getvalue()

    return arr(arr), codegen


@overload(borrowed, jit_options={"cache": True})
def _borrowed_overload(a):
    def impl(a):
        return _borrowed(a)

    return impl

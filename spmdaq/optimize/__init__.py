"""The optimisers the analysis uses, without scipy.optimize's import.

scipy.optimize loads scipy.linalg, scipy.sparse and the array-API layer with it: 0.2-0.4 s of
every `spmdaq analyze`, a quarter of its wall time. The analysis needs four of its solvers, and
their results define the analysis' results (a Prony term-count search stops its refinements at
an evaluation budget, so even another convergent solver would pick other term counts on some
records). So each function here takes scipy's algorithm step for step, with numpy's LAPACK
(tests/test_optimize.py holds each against scipy.optimize on the analysis' own problems and on
textbook ones; the iterates then agree to rounding):

- `least_squares`: scipy's ``least_squares(method="trf", x_scale="jac")`` with bounds, the
  exact trust-region solver and the linear loss: the trust-region reflective algorithm
  (Branch, Coleman and Li 1999, SIAM J. Sci. Comput. 21, 1), a callable Jacobian or forward
  differences (scipy's "2-point", relative steps `diff_step`);
- `nnls`: min |A x - b| over x >= 0, Lawson and Hanson's active set on the Gram matrix
  (Bro and de Jong 1997); scipy's is the same algorithm with Householder updates, and the
  solutions agree to ~1e-9 relative on the analysis' problems;
- `minimize_scalar_bounded`: Brent's bounded minimiser as ``minimize_scalar(method="bounded")``;
- `nelder_mead`: ``minimize(method="Nelder-Mead", bounds=...)`` (standard coefficients).

scipy is BSD-3-Clause licensed (Copyright (c) 2001-2002 Enthought, Inc.; 2003-2024, SciPy
Developers); the algorithms follow its implementation. Pure numerics over numpy arrays.
"""

from .lsq import LeastSquaresResult, least_squares, nnls
from .minimize import MinimizeResult, minimize_scalar_bounded, nelder_mead

__all__ = ["LeastSquaresResult", "MinimizeResult", "least_squares", "minimize_scalar_bounded",
           "nelder_mead", "nnls"]

"""Write spmdaq/contact/pull_off_chi.npz: Maugis-Dugdale's pull-off coefficient chi(lambda)
and its slope d chi / d log10 lambda on the nodes of `spmdaq.contact.adhesion.pull_off_grid`,
each by the minimisation `_pull_off_exact` (the slope by a fourth-order central difference,
step 2e-3 decades), for `pull_off_coefficients`' cubic Hermite interpolation.

    python tools/pull_off_table.py

Run it again after changing the grid or the minimisation; ~2 s.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from spmdaq.contact import adhesion as A  # noqa: E402

STEP = 2e-3  # decades


def chi_at(x: np.ndarray) -> np.ndarray:
    return np.array([A._pull_off_exact(10.0**v) for v in x])


def main() -> None:
    x = A.pull_off_grid()
    chi = chi_at(x)
    slope = (chi_at(x - 2 * STEP) - 8 * chi_at(x - STEP) + 8 * chi_at(x + STEP)
             - chi_at(x + 2 * STEP)) / (12 * STEP)
    np.savez_compressed(A.PULL_OFF_TABLE, log10_lambda=x, chi=chi, dchi_dlog10=slope)
    print(f"{A.PULL_OFF_TABLE}: {x.size} nodes, {A.PULL_OFF_TABLE.stat().st_size:,} bytes")


if __name__ == "__main__":
    main()

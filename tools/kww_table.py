"""Write spmdaq/contact/kww_realisations.npz: the KWW realisation's weights on the fit's beta
grid (beta = 0.002, 0.004, .., 1.0), each the NNLS of `spmdaq.contact.materials._kww_nnls`,
with the s and u grids they were made on (the table is used only where those match).

    python tools/kww_table.py

Run it again after changing the realisation (its grids or its solve); ~2.5 s.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from spmdaq.contact import materials as M  # noqa: E402


def main() -> None:
    keys = np.arange(M.KWW_TABLE_STEP, 1_000_000 + 1, M.KWW_TABLE_STEP, dtype=np.int64)
    weights = np.array([M._kww_nnls(int(k)) for k in keys])
    s, u = M._kww_grids()
    np.savez_compressed(M.KWW_TABLE, beta_keys=keys, weights=weights, s=s, u=u)
    print(f"{M.KWW_TABLE}: {keys.size} betas x {s.size} retardation times, "
          f"{M.KWW_TABLE.stat().st_size:,} bytes")


if __name__ == "__main__":
    main()

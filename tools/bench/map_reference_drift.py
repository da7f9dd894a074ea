"""Does a map's sapphire reference go stale over the map? (docs/maps.md, "The plan")

    python tools/bench/map_reference_drift.py map.h5

From the record's own data, per good pixel against the reference capture taken in the
setup: the free deflection baseline of the pixel's force curve (the zero the indentation
h = d_ref - d_pixel + static shares with the reference), and the rms difference of the
z-sensor records of the analysed copies, means removed (the analysis takes the
reference's piezo motion for every pixel's), next to the rms of the indentation signal
d_ref - d_pixel. Printed for the first and the last eighth of the map.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from spmdaq.maps.analysis import map_context  # noqa: E402
from spmdaq.maps.store import INFO_FIELDS, ST_OK, MapReader  # noqa: E402


def reference_drift(path: str) -> dict[str, np.ndarray]:
    """Per good pixel (raster order): t (s of experiment time at its start), baseline (m),
    z_mismatch (m rms), indentation_ac (m rms)."""
    with MapReader(path) as r:
        ctx = map_context(r)
        lay = ctx["layout"]
        steady = slice(lay.first + lay.copy_length, lay.first + lay.copies * lay.copy_length)
        ref = ctx["reference"]
        zs, ds = ref.zsensor[steady], ref.deflection[steady]
        a = ctx["extend"][0]
        rows = []
        for k in np.flatnonzero(r.done_mask()):
            p = r.pixel(int(k))
            info = dict(zip(INFO_FIELDS, p["info"], strict=True))
            if int(info["status"]) != ST_OK:
                continue
            d = p["fc_deflection"] * ctx["invols"]
            zp = p["zsensor"][steady] * ctx["zscale"]
            dp = p["deflection"][steady] * ctx["invols"]
            dz = (zp - zp.mean()) - (zs - zs.mean())
            dh = (ds - ds.mean()) - (dp - dp.mean())
            rows.append((info["first_counter"] / lay.sample_rate, np.median(d[a:a + 500]),
                         np.sqrt(np.mean(dz**2)), np.sqrt(np.mean(dh**2))))
    t, base, zmis, hac = (np.array(c) for c in zip(*rows, strict=True))
    return {"t": t, "baseline": base, "z_mismatch": zmis, "indentation_ac": hac}


def main() -> int:
    if len(sys.argv) != 2:
        print(__doc__.splitlines()[2].strip(), file=sys.stderr)
        return 2
    d = reference_drift(sys.argv[1])
    q = max(len(d["t"]) // 8, 1)
    first, last = slice(0, q), slice(-q, None)
    print(f"{len(d['t'])} pixels over {d['t'][-1] - d['t'][0]:.0f} s of experiment time")
    print(f"free deflection baseline: first 1/8 {np.median(d['baseline'][first]) * 1e12:.1f} pm,"
          f" last 1/8 {np.median(d['baseline'][last]) * 1e12:.1f} pm, "
          f"max |.| {np.max(np.abs(d['baseline'])) * 1e12:.1f} pm")
    print(f"rms z(pixel) - z(reference): first 1/8 {np.median(d['z_mismatch'][first]) * 1e12:.1f}"
          f" pm, last 1/8 {np.median(d['z_mismatch'][last]) * 1e12:.1f} pm; rms indentation "
          f"signal {np.median(d['indentation_ac']) * 1e9:.2f} nm")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Figures of an analysed map: one heat map per quantity (scale bar, colour bar) and the
J(t) curves of selected pixels. `plot_map(record, out_dir)` writes PNGs and returns their
paths; the record must hold an analysis (`spmdaq analyze map.h5`)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from spmdaq.maps.store import MapReader

SCALE = {"Pa": (1e-3, "kPa"), "1/Pa": (1e6, "1/MPa"), "m": (1e9, "nm"), "N": (1e9, "nN"),
         "1": (1.0, "")}


def _scale_bar_length(width_m: float) -> float:
    """A round length near a fifth of the map width (m)."""
    target = width_m / 5
    exp = np.floor(np.log10(target))
    for m in (5, 2, 1):
        if m * 10**exp <= target:
            return float(m * 10**exp)
    return float(10**exp)


def _label(length: float) -> str:
    return f"{length * 1e6:g} um" if length >= 1e-6 else f"{length * 1e9:g} nm"


def heat_map(ax, values: np.ndarray, grid, *, title: str, unit: str, cmap: str = "viridis"):
    """One NY x NX map on `ax` in site coordinates (um), with a scale bar and a colour bar."""
    from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

    factor, shown = SCALE.get(unit, (1.0, unit))
    x0, y0 = grid.origin
    extent = (x0 * 1e6, (x0 + grid.lx) * 1e6, y0 * 1e6, (y0 + grid.ly) * 1e6)
    data = np.ma.masked_invalid(np.asarray(values, dtype=float) * factor)
    import matplotlib

    colours = matplotlib.colormaps[cmap].with_extremes(bad="0.8")  # grey: no value
    im = ax.imshow(data, origin="lower", extent=extent, cmap=colours, interpolation="nearest")
    length = _scale_bar_length(grid.lx)
    ax.add_artist(AnchoredSizeBar(ax.transData, length * 1e6, _label(length), "lower right",
                                  pad=0.4, color="white", frameon=False, size_vertical=
                                  grid.ly * 1e6 / 80))
    ax.set_xlabel("x (um)")
    ax.set_ylabel("y (um)")
    ax.set_title(title)
    cbar = ax.figure.colorbar(im, ax=ax)
    cbar.set_label(shown or "1")
    return im


def plot_map(record: str | Path, out_dir: str | Path) -> list[Path]:
    """Heat maps of every analysed quantity and J(t) of selected pixels, as PNGs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    with MapReader(record) as reader:
        f = reader.file
        if "analysis/maps" not in f:
            raise ValueError(f"{record} holds no analysis yet: run spmdaq analyze {record}")
        grid = reader.grid
        maps = {name: f[f"analysis/maps/{name}"][()] for name in f["analysis/maps"]}
        units = {name: str(f[f"analysis/maps/{name}"].attrs.get("units", "")) for name in maps}
        t = f["analysis/creep_t"][()]
        creep = f["analysis/creep_J"][()]
        labels = f["analysis/phases/labels"][()] if "analysis/phases" in f else None
        result = json.loads(f["analysis/result"][()])
    for name, values in maps.items():
        fig, ax = plt.subplots(figsize=(5.2, 4.2))
        heat_map(ax, values, grid, title=name, unit=units[name],
                 cmap="magma" if name.endswith("_std") else "viridis")
        fig.tight_layout()
        p = out / f"map_{name}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)
    if labels is not None:
        fig, ax = plt.subplots(figsize=(5.2, 4.2))
        heat_map(ax, labels, grid, title="phase (0 = softest)", unit="1", cmap="coolwarm")
        fig.tight_layout()
        p = out / "map_phases.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)
    # J(t) of selected pixels: the softest, the stiffest and the median pixel
    e0 = maps["instantaneous_modulus"].ravel()
    ok = np.flatnonzero(np.isfinite(e0))
    fig, ax = plt.subplots(figsize=(5.6, 4.0))
    if len(ok):
        order = ok[np.argsort(e0[ok])]
        picks = {"softest": order[0], "median": order[len(order) // 2], "stiffest": order[-1]}
        for what, k in picks.items():
            i, j = grid.ij(int(k))
            ax.loglog(t, creep[k], label=f"{what} pixel ({i}, {j})")
    if "phases" in result:
        for i, jt in enumerate(result["phases"]["J"]):
            ax.loglog(result["phases"]["t"], np.array(jt, dtype=float), "k--" if i == 0
                      else "k:", label=f"phase {i} median")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("J(t) (1/Pa)")
    ax.set_title("creep compliance of selected pixels")
    ax.legend(fontsize=8)
    fig.tight_layout()
    p = out / "map_creep_pixels.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    return paths

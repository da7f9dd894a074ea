"""Figures of an analysed map: one heat map per quantity (scale bar, colour bar) and the
J(t) curves of selected pixels.

`map_figures(record)` builds them as matplotlib `Figure` objects (Agg, no pyplot state);
`plot_map(record, out_dir)` writes them as PNG files and returns their paths. The record
must hold an analysis (`spmdaq analyze map.h5`).

Good practice for a paper, applied to every map:
- titles say what is shown in words (`instantaneous modulus 1/J(0)`), units use proper
  symbols (µm, kPa, MPa⁻¹, nN);
- colour limits are robust (2nd..98th percentile) and never narrower than the noise: at
  least +/- MIN_RELATIVE_SPAN / 2 of the median and +/- 3 median standard uncertainties
  where the map has a `_std` companion, so a uniform sample is drawn uniform;
- labels (phases) and flags (contact lost) get a discrete colour bar with one tick per
  value and a fixed range, whatever the data;
- `map_creep_pixels` draws the softest, median and stiffest pixel in panels of their own,
  each titled with its (i, j) = (column along x, row along y) from the lower-left corner,
  and on the emulator the true J(t) of the material under that pixel (read from the
  record's config/emulator for the figure only; the analysis never reads it).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from spmdaq.maps.store import MapReader

#: SI unit -> (factor, unit shown on the colour bar)
SCALE = {"Pa": (1e-3, "kPa"), "1/Pa": (1e6, "MPa⁻¹"), "m": (1e9, "nm"), "N": (1e9, "nN"),
         "1": (1.0, "")}
#: map name -> what the title says
TITLES = {
    "instantaneous_modulus": "instantaneous modulus 1/J(0)",
    "relaxed_modulus": "relaxed modulus 1/J(∞)",
    "J_1ms": "creep compliance J(1 ms)",
    "J_10ms": "creep compliance J(10 ms)",
    "J_30ms": "creep compliance J(30 ms)",
    "tan_delta_10Hz": "loss tangent tan δ at 10 Hz",
    "tan_delta_100Hz": "loss tangent tan δ at 100 Hz",
    "tan_delta_1kHz": "loss tangent tan δ at 1 kHz",
    "static_indentation": "static indentation at the normal load",
    "adhesion_force": "adhesion (pull-off) force",
    "fit_residual": "relative residual of the J(t) fit",
    "contact_lost": "tip lost contact during the pixel",
}
#: the maps of a vendor force map (spmdaq.formats.vendor_maps): force-curve fits per pixel
VENDOR_TITLES = {
    "youngs_modulus": "Young's modulus E (force-curve fit)",
    "contact_point": "contact point (vertical tip position)",
    "fit_residual": "relative residual of the force-curve fit",
    "adhesion_force": "adhesion (pull-off) force",
    "max_indentation": "maximum indentation in the fit",
}
#: quantities shown as symbols on the colour bar when they have no unit
SYMBOLS = {"tan_delta_10Hz": "tan δ", "tan_delta_100Hz": "tan δ", "tan_delta_1kHz": "tan δ",
           "fit_residual": "residual"}
#: colour limits never span less than this fraction of the median (noise shown as noise)
MIN_RELATIVE_SPAN = 0.5
NOISE_SIGMAS = 3.0
DPI = 110


def title_of(name: str, *, vendor: bool = False) -> str:
    """The readable title of map `name` (`<name>_std`: its 1-sigma uncertainty); vendor:
    a map of a vendor force map (force-curve fits)."""
    titles = {**TITLES, **VENDOR_TITLES} if vendor else TITLES
    if name.endswith("_std"):
        return f"1σ uncertainty of the {titles.get(name[:-4], name[:-4].replace('_', ' '))}"
    return titles.get(name, name.replace("_", " "))


def unit_label(name: str, unit: str) -> tuple[float, str]:
    """(factor to apply, colour-bar label) for map `name` stored in SI `unit`."""
    factor, shown = SCALE.get(unit, (1.0, unit))
    symbol = SYMBOLS.get(name.removesuffix("_std"))
    if shown:
        return factor, shown
    return factor, f"{symbol} (dimensionless)" if symbol else "dimensionless"


def robust_limits(values: np.ndarray, std: np.ndarray | None = None, *,
                  min_relative_span: float = MIN_RELATIVE_SPAN,
                  sigmas: float = NOISE_SIGMAS) -> tuple[float, float, bool]:
    """Colour limits (vmin, vmax) of a map and whether they were widened beyond the data's
    2nd..98th percentile: the span is at least `min_relative_span` x |median| and at least
    2 x `sigmas` x the median of `std` (the pixels' standard uncertainty), centred on the
    percentile range's middle. NaN are ignored; (0, 1, False) when nothing is finite."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return 0.0, 1.0, False
    lo, hi = (float(x) for x in np.percentile(v, [2, 98]))
    need = min_relative_span * abs(float(np.median(v)))
    if std is not None:
        s = np.asarray(std, dtype=float)
        s = s[np.isfinite(s)]
        if s.size:
            need = max(need, 2 * sigmas * float(np.median(s)))
    if hi - lo >= need and hi > lo:
        return lo, hi, False
    if need <= 0:  # a constant map of zeros
        need = 1.0
    mid = 0.5 * (lo + hi)
    return mid - need / 2, mid + need / 2, True


def _scale_bar_length(width_m: float) -> float:
    """A round length near a fifth of the map width (m)."""
    target = width_m / 5
    exp = np.floor(np.log10(target))
    for m in (5, 2, 1):
        if m * 10**exp <= target:
            return float(m * 10**exp)
    return float(10**exp)


def _label(length: float) -> str:
    return f"{length * 1e6:g} µm" if length >= 1e-6 else f"{length * 1e9:g} nm"


def _extent(grid) -> tuple[float, float, float, float]:
    x0, y0 = grid.origin
    return (x0 * 1e6, (x0 + grid.lx) * 1e6, y0 * 1e6, (y0 + grid.ly) * 1e6)


def _frame(ax, grid, title: str) -> None:
    from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

    length = _scale_bar_length(grid.lx)
    ax.add_artist(AnchoredSizeBar(ax.transData, length * 1e6, _label(length), "lower right",
                                  pad=0.4, color="white", frameon=False,
                                  size_vertical=grid.ly * 1e6 / 80))
    ax.set_xlabel("x (µm)")
    ax.set_ylabel("y (µm)")
    ax.set_title(title)


def heat_map(ax, values: np.ndarray, grid, *, title: str, unit: str, cmap: str = "viridis",
             name: str = "", std: np.ndarray | None = None):
    """One NY x NX map on `ax` in site coordinates (µm), with a scale bar and a colour bar
    whose limits are `robust_limits` of the values (and of `std`, their uncertainty)."""
    import matplotlib

    factor, shown = unit_label(name, unit)
    data = np.ma.masked_invalid(np.asarray(values, dtype=float) * factor)
    vmin, vmax, widened = robust_limits(data.filled(np.nan),
                                        None if std is None else np.asarray(std) * factor)
    colours = matplotlib.colormaps[cmap].with_extremes(bad="0.8")  # grey: no value
    im = ax.imshow(data, origin="lower", extent=_extent(grid), cmap=colours,
                   interpolation="nearest", vmin=vmin, vmax=vmax)
    _frame(ax, grid, title)
    cbar = ax.figure.colorbar(im, ax=ax, extend="both" if widened else "neither")
    label = shown
    if widened:
        label += "\n(range widened: the spread is within the noise)"
    cbar.set_label(label)
    return im


def label_map(ax, labels: np.ndarray, grid, *, title: str, names: list[str],
              colours: list[str]):
    """A map of integer labels 0..len(names)-1 with a discrete colour bar (one tick and one
    colour per label, whatever labels the data holds)."""
    from matplotlib.colors import BoundaryNorm, ListedColormap

    k = len(names)
    cmap = ListedColormap(colours[:k]).with_extremes(bad="0.8")
    norm = BoundaryNorm(np.arange(-0.5, k + 0.5, 1.0), k)
    data = np.ma.masked_invalid(np.asarray(labels, dtype=float))
    im = ax.imshow(data, origin="lower", extent=_extent(grid), cmap=cmap, norm=norm,
                   interpolation="nearest")
    _frame(ax, grid, title)
    cbar = ax.figure.colorbar(im, ax=ax, ticks=np.arange(k))
    cbar.ax.set_yticklabels(names)
    cbar.minorticks_off()
    return im


def _phase_names(k: int) -> list[str]:
    if k == 1:
        return ["0"]
    return ["0 (softest)", *[str(i) for i in range(1, k - 1)], f"{k - 1} (stiffest)"]


def _flat_config(emulator: Mapping[str, Any] | None) -> dict[str, Any] | None:
    """The record's emulator config as dotted keys (it is stored flat), or None."""
    if not emulator:
        return None
    return dict(emulator)


def material_at(emulator: Mapping[str, Any], site: str, x: float, y: float) -> str:
    """The [samples.<name>] table under (x, y) m of `site` in a flat emulator config: the
    inclusion's where (x, y) lies in one of its circles [cx, cy, r], else the matrix's, or
    the site itself when it is uniform."""
    if f"samples.{site}.matrix" not in emulator:
        return site
    for cx, cy, r in emulator.get(f"samples.{site}.inclusions", []):
        if (x - cx) ** 2 + (y - cy) ** 2 <= r * r:
            return str(emulator[f"samples.{site}.inclusion"])
    return str(emulator[f"samples.{site}.matrix"])


def true_creep(emulator: Mapping[str, Any], material: str, t: np.ndarray) -> np.ndarray | None:
    """J(t) (1/Pa) of the emulator's Prony table of `material`, or None if it has none."""
    try:
        j0 = float(emulator[f"samples.{material}.J0"])
        ji = np.asarray(emulator[f"samples.{material}.Ji"], dtype=float)
        tau = np.asarray(emulator[f"samples.{material}.tau_i"], dtype=float)
    except (KeyError, TypeError, ValueError):
        return None
    t = np.asarray(t, dtype=float)
    return j0 + np.sum(ji[:, None] * np.exp(-t[None, :] / tau[:, None]), axis=0)


def map_figures(record: str | Path) -> dict[str, Figure]:
    """The figures of an analysed map record (name -> Figure), not yet written: one
    `map_<quantity>` per analysed map, `map_phases` when phases were labelled, and
    `map_creep_pixels`. Raises ValueError if the record holds no analysis."""
    with MapReader(record) as reader:
        f = reader.file
        if "analysis/maps" not in f:
            raise ValueError(f"{record} holds no analysis yet: run spmdaq analyze {record}")
        grid = reader.grid
        site = reader.site
        maps = {name: f[f"analysis/maps/{name}"][()] for name in f["analysis/maps"]}
        units = {name: str(f[f"analysis/maps/{name}"].attrs.get("units", "")) for name in maps}
        t = f["analysis/creep_t"][()]
        creep = f["analysis/creep_J"][()]
        labels = f["analysis/phases/labels"][()] if "analysis/phases" in f else None
        result = json.loads(f["analysis/result"][()])
        emulator = _flat_config((reader.config or {}).get("emulator"))
    figures: dict[str, Figure] = {}
    vendor = str(site).startswith("vendor:")  # spmdaq.formats.vendor_maps' records
    for name, values in maps.items():
        fig = Figure(figsize=(5.4, 4.3), dpi=DPI)
        ax = fig.subplots()
        if name == "contact_lost":
            label_map(ax, values, grid, title=title_of(name), names=["kept", "lost"],
                      colours=["#d9e6f2", "#c0392b"])
        else:
            heat_map(ax, values, grid, title=title_of(name, vendor=vendor), unit=units[name],
                     name=name,
                     cmap="magma" if name.endswith("_std") else "viridis",
                     std=maps.get(f"{name}_std"))
        fig.tight_layout()
        figures[f"map_{name}"] = fig
    if labels is not None:
        k = int(result.get("phases", {}).get("k", int(np.nanmax(labels)) + 1))
        fig = Figure(figsize=(5.4, 4.3), dpi=DPI)
        ax = fig.subplots()
        palette = ["#2c7bb6", "#d7191c", "#fdae61", "#abd9e9", "#1a9641", "#7b3294"]
        label_map(ax, labels, grid, title="phases (k-means on log E)" if vendor and
                  "youngs_modulus" in maps else
                  "phases (k-means on the moduli)",
                  names=_phase_names(k), colours=palette)
        fig.tight_layout()
        figures["map_phases"] = fig
    if creep.size:  # a vendor force-distance map (spmdaq.formats) has no J(t)
        figures["map_creep_pixels"] = _creep_pixels(maps, grid, site, t, creep, result,
                                                    emulator)
    return figures


def _creep_pixels(maps, grid, site, t, creep, result, emulator) -> Figure:
    """J(t) of the softest, median and stiffest pixel, one panel each (shared axes)."""
    e0 = np.asarray(maps["instantaneous_modulus"], dtype=float).ravel()
    ok = np.flatnonzero(np.isfinite(e0))
    fig = Figure(figsize=(10.5, 3.9), dpi=DPI)
    axes = fig.subplots(1, 3, sharex=True, sharey=True)
    picks: list[tuple[str, int]] = []
    if len(ok):
        order = ok[np.argsort(e0[ok])]
        picks = [("softest", int(order[0])), ("median", int(order[len(order) // 2])),
                 ("stiffest", int(order[-1]))]
    phases = result.get("phases")
    for ax, (what, k) in zip(axes, picks, strict=False):
        i, j = grid.ij(k)
        ax.loglog(t, creep[k], color="tab:blue", linewidth=1.8, label="measured")
        if emulator is not None:
            x, y = grid.centre(k)
            material = material_at(emulator, site, x, y)
            truth = true_creep(emulator, material, t)
            if truth is not None:
                ax.loglog(t, truth, color="black", linestyle="--", linewidth=1.2,
                          label=f"emulator truth ({material})")
        if phases:
            for p, jt in enumerate(phases["J"]):
                ax.loglog(phases["t"], np.array(jt, dtype=float), color="0.6",
                          linestyle=":" if p else "-.", linewidth=1.0,
                          label=f"phase {p} median")
        ax.set_title(f"{what} pixel (i, j) = ({i}, {j})", fontsize=10)
        ax.set_xlabel("time t (s)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    for ax in axes[len(picks):]:
        ax.text(0.5, 0.5, "no analysed pixel", transform=ax.transAxes, ha="center")
        ax.set_xlabel("time t (s)")
    axes[0].set_ylabel("creep compliance J(t) (Pa$^{-1}$)")
    fig.suptitle("creep compliance of selected pixels; (i, j) = (column along x, row along "
                 "y) from the lower-left pixel (0, 0)", fontsize=10)
    fig.tight_layout()
    return fig


def plot_map(record: str | Path, out_dir: str | Path) -> list[Path]:
    """Heat maps of every analysed quantity and J(t) of selected pixels, as PNGs in
    `out_dir` (created if needed); returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    for name, fig in map_figures(record).items():
        p = out / f"{name}.png"
        fig.savefig(p, dpi=DPI)
        paths.append(p)
    return paths


__all__ = ["MIN_RELATIVE_SPAN", "TITLES", "VENDOR_TITLES", "heat_map", "label_map",
           "map_figures", "material_at", "plot_map", "robust_limits", "title_of", "true_creep"]

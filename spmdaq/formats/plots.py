"""`spmdaq plot FILE` for a vendor file: its analysis drawn (PNG files in the output
directory). Force-distance: each curve's corrected approach against the vertical tip
position with the fitted law and the contact point (`curve_<i>.png`, at most MAX_CURVES).
Dwells: J(t) (creep) or E(t) (relaxation) with its 1-sigma band (`creep.png` /
`relaxation.png`) and the measured dwell against the one the fitted model predicts from the
measured input (`dwell.png`). `vendor_figures` builds them as matplotlib Figures (the tests
check their labels and units); `plot_vendor` writes them."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from spmdaq.formats.analyze import analyze_curve, fit_force_curve
from spmdaq.formats.readers import VendorFile
from spmdaq.formats.settings import VendorSettings

__all__ = ["MAX_CURVES", "plot_vendor", "vendor_figures"]

MAX_CURVES = 4


def _fig():
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5.6, 4.0), dpi=110)
    return fig, fig.subplots()


def _curve_figure(vf: VendorFile, c, fit):
    fig, ax = _fig()
    z0 = fit.contact_point
    ax.plot((fit.z - z0) * 1e6, fit.force * 1e9, ".", ms=2, color="0.5",
            label="approach (baseline corrected)")
    w = slice(*fit.window)
    ax.plot((fit.z[w] - z0) * 1e6, fit.fit * 1e9, color="tab:red",
            label=f"{fit.tip_shape}: E = {fit.youngs_modulus / 1e3:.4g} ± "
                  f"{fit.youngs_modulus_std / 1e3:.2g} kPa")
    ax.axvline(0.0, color="k", lw=0.8, ls="--", label=f"contact point {z0 * 1e6:.4f} µm")
    depth = float(np.max(z0 - fit.z[w]))
    ax.set_xlim(-1.2 * depth * 1e6, 1.5 * depth * 1e6)
    ax.set_xlabel("vertical tip position − contact point (µm)")
    ax.set_ylabel("force (nN)")
    ax.set_title(f"{vf.path.name}, curve {c.index}", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def _material_figure(vf: VendorFile, entry: dict, creep: bool):
    key, sym = ("creep", "J") if creep else ("relaxation", "E")
    t = np.array(entry[key]["t"])
    v = np.array(entry[key][sym])
    s = np.array(entry[key][f"{sym}_std"])
    fig, ax = _fig()
    if creep:  # as fig4_creep of a broadband record
        scale, label = 1.0, "creep compliance J(t) (Pa$^{-1}$)"
    else:
        scale, label = 1.0, "relaxation modulus E(t) (Pa)"
    ax.fill_between(t, (v - s) * scale, (v + s) * scale, color="tab:blue", alpha=0.25,
                    label="1σ uncertainty (fit, contact point, tip, calibration)")
    ax.loglog(t, v * scale, color="tab:blue", label=f"{entry['model']['kind']} fit")
    ax.set_xlabel("time since contact t (s)")
    ax.set_ylabel(label)
    ax.set_title(f"{vf.path.name}\n{'creep compliance' if creep else 'relaxation modulus'}",
                 fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def _dwell_figure(vf: VendorFile, entry: dict, creep: bool):
    d = entry["dwell"]
    fig, ax = _fig()
    tt = np.array(d["t"])
    if creep:
        ax.plot(tt, np.array(d["indentation"]) * 1e6, ".", ms=2, color="0.4", label="measured")
        ax.plot(tt, np.array(d["predicted_indentation"]) * 1e6, color="tab:red",
                label=f"predicted from the force (rms {entry['indentation_residual']:.2%})")
        ax.set_ylabel("indentation (µm)")
    else:
        ax.plot(tt, np.array(d["force"]) * 1e9, ".", ms=2, color="0.4", label="measured")
        ax.plot(tt, np.array(d["predicted_force"]) * 1e9, color="tab:red",
                label=f"predicted from the indentation (rms {entry['force_residual']:.2%})")
        ax.set_ylabel("force (nN)")
    ax.axvline(d["start"], color="k", lw=0.8, ls="--", label="dwell starts")
    ax.set_xlabel("time since contact t (s)")
    ax.set_title(f"{vf.path.name}\nthe dwell through the contact law", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def vendor_figures(vf: VendorFile, settings: VendorSettings) -> tuple[dict, list[str]]:
    """The figures of a (non-map) vendor file, name -> matplotlib Figure (not yet written),
    and the notes on what could not be drawn (one line each)."""
    figures: dict = {}
    notes: list[str] = []
    if vf.modality == "force-distance":
        for c in vf.curves[:MAX_CURVES]:
            fit = fit_force_curve(c, settings)
            if fit.status != "ok":
                notes.append(f"curve {c.index} not drawn: {fit.status}")
                continue
            figures[f"curve_{c.index}"] = _curve_figure(vf, c, fit)
        return figures, notes
    creep = vf.modality == "creep-compliance"
    entry = analyze_curve(vf.curves[0], settings)
    if entry.get("status") != "ok":
        return figures, [f"{vf.path.name}: {entry.get('status')}"]
    figures["creep" if creep else "relaxation"] = _material_figure(vf, entry, creep)
    figures["dwell"] = _dwell_figure(vf, entry, creep)
    return figures, notes


def plot_vendor(vf: VendorFile, settings: VendorSettings, out_dir: str | Path) -> list[Path]:
    """Draw the analysis of a (non-map) vendor file; returns the PNG paths written."""
    figures, notes = vendor_figures(vf, settings)
    for note in notes:
        print(f"spmdaq plot: {note}", file=sys.stderr)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    for name, fig in figures.items():
        p = out / f"{name}.png"
        fig.savefig(p)
        paths.append(p)
    return paths

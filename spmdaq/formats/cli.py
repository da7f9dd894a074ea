"""`spmdaq analyze FILE` for vendor files and `spmdaq export RECORD`: the verbs' logic (the
command line in spmdaq/cli.py only dispatches here). Errors are one line on stderr and a
non-zero status; no output file is written over an existing one."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["add_analyze_flags", "add_export_parser", "add_vendor_flags", "cmd_analyze_vendor",
           "cmd_export", "cmd_plot_vendor", "vendor_flags_problem"]

_ANALYZE_FLAGS = (
    ("--tip-shape", "tip_shape", "SHAPE", "vendor files: paraboloid, sphere, cone, pyramid3, "
     "pyramid4 or sphero_cone (default: [analysis] tip_shape, else paraboloid)"),
    ("--tip-radius", "tip_radius", "M[+-STD]", "vendor files: tip radius in m, optionally "
     "with its standard uncertainty (40e-9+-4e-9 or 40e-9+-10%%)"),
    ("--tip-half-angle", "tip_half_angle", "DEG[+-STD]", "vendor files: half angle in deg "
     "(a cone's half opening, a pyramid's to its face)"),
    ("--poisson", "poisson", "NU[+-STD]", "vendor files: Poisson's ratio of the sample"),
    ("--spring-constant", "spring_constant", "N/M[+-STD]", "vendor files: spring constant "
     "(replaces the file's; needed for AFM Workshop and NT-MDT exports)"),
    ("--invols", "invols", "NM/V[+-STD]", "vendor files: deflection sensitivity in nm/V "
     "(replaces the file's; needed for AFM Workshop and NT-MDT exports)"),
    ("--baseline", "baseline", "MODE", "vendor files: offset (default), offset_tilt, or fit"),
    ("--fit-range", "fit_range", "RANGE", "vendor files: auto (default, as JPK), "
     "indentation=M (depth from the contact point) or force=N (up to that force)"),
)


def add_vendor_flags(parser: argparse.ArgumentParser) -> None:
    """The operator flags for vendor files (tip, Poisson, calibration, baseline, range)."""
    for flag, dest, metavar, text in _ANALYZE_FLAGS:
        parser.add_argument(flag, dest=dest, metavar=metavar, help=text)


def vendor_flags_problem(args: argparse.Namespace) -> str | None:
    """Why the vendor-file flags given do not apply to this (non-vendor) record, or None."""
    given = [flag for flag, dest, _, _ in _ANALYZE_FLAGS if getattr(args, dest, None)]
    if getattr(args, "out", None):
        given.append("--out")
    if not given:
        return None
    return (f"{', '.join(given)}: for vendor files only ({args.record} is an spmdaq record: "
            "its tip and calibration come from the record and [analysis] of --config)")


def add_analyze_flags(parser: argparse.ArgumentParser) -> None:
    """The operator flags of `spmdaq analyze` for vendor files, and --out for their maps."""
    add_vendor_flags(parser)
    parser.add_argument("--out", metavar="map.h5", dest="out",
                        help="vendor force maps / QI: the map record to write (default: "
                             "FILE's name + .map.h5; never overwritten)")


def _fmt(v: float | None, scale: float = 1.0, spec: str = ".4g") -> str:
    return "-" if v is None else format(v * scale, spec)


def _print_fd(out: dict, console) -> None:
    from rich.table import Table

    table = Table(title=f"{out['settings']['tip_shape']} fits of {Path(out['file']).name}")
    for col in ("curve", "E (kPa)", "+/-", "contact point (um)", "residual", "adhesion (nN)",
                "status"):
        table.add_column(col, justify="right")
    for c in out["curves"][:50]:
        table.add_row(str(c["index"]), _fmt(c.get("youngs_modulus"), 1e-3),
                      _fmt(c.get("youngs_modulus_std"), 1e-3, ".2g"),
                      _fmt(c.get("contact_point"), 1e6, ".5g"),
                      _fmt(c.get("fit_residual"), 100, ".2f") + (" %" if c.get(
                          "fit_residual") is not None else ""),
                      _fmt(c.get("adhesion_force"), 1e9, ".3g"), c["status"])
    console.print(table)
    if len(out["curves"]) > 50:
        console.print(f"... {len(out['curves']) - 50} more curves in --json")


def _print_dwell(out: dict, console) -> None:
    for c in out["curves"]:
        if c["status"] != "ok":
            console.print(f"curve {c['index']}: {c['status']}")
            continue
        m = c["moduli"]
        if "indentation_residual" in c:  # creep: the indentation predicted from the force
            check = f"indentation residual {c['indentation_residual'] * 100:.2f} % rms"
        else:  # relaxation: the force predicted from the indentation
            check = f"force residual {c['force_residual'] * 100:.2f} % rms"
        line = (f"curve {c['index']}: {c['model']['kind']} model, instantaneous modulus "
                f"{_fmt(m.get('instantaneous'), 1e-3)} +/- "
                f"{_fmt(m.get('instantaneous_std'), 1e-3, '.2g')} kPa, relaxed "
                f"{_fmt(m.get('relaxed'), 1e-3)} +/- {_fmt(m.get('relaxed_std'), 1e-3, '.2g')}"
                f" kPa; {check}")
        print(line)


def _busy(args: argparse.Namespace, what: str):
    """A spinner with the elapsed time on stderr (a terminal only, not with -q)."""
    import contextlib

    if getattr(args, "quiet", False) or not sys.stderr.isatty():
        return contextlib.nullcontext()
    from rich.console import Console

    return Console(stderr=True).status(f"{what} ...")


def _load(args: argparse.Namespace, prog: str):
    """(VendorFile, VendorSettings) from the flags, or (None, exit status) after one line."""
    from spmdaq.formats.readers import VendorFileError, read_vendor_file
    from spmdaq.formats.settings import VendorSettingsError, settings_from

    try:
        settings = settings_from(
            getattr(args, "config", None), tip_shape=getattr(args, "tip_shape", None),
            tip_radius=getattr(args, "tip_radius", None),
            tip_half_angle=getattr(args, "tip_half_angle", None),
            poisson=getattr(args, "poisson", None),
            spring_constant=getattr(args, "spring_constant", None),
            invols=getattr(args, "invols", None), baseline=getattr(args, "baseline", None),
            fit_range=getattr(args, "fit_range", None))
    except VendorSettingsError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return None, 2
    try:
        with _busy(args, f"reading {args.record}"):  # afmformats takes a while on a big map
            vf = read_vendor_file(args.record, spring_constant=settings.spring_constant,
                                  sensitivity=settings.invols)
    except VendorFileError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return None, 1
    return vf, settings


def cmd_analyze_vendor(args: argparse.Namespace) -> int:
    """`spmdaq analyze FILE` on a vendor file."""
    from rich.console import Console

    from spmdaq.formats.analyze import analyze_file
    from spmdaq.formats.export import json_exists

    prog = "spmdaq analyze"
    if json_exists(getattr(args, "json", None)):  # refused before any work
        print(f"{prog}: {json_exists(args.json)}", file=sys.stderr)
        return 1
    vf, settings = _load(args, prog)
    if vf is None:
        return settings
    console = Console()
    print(vf.summary(), flush=True)
    if vf.is_map:
        from spmdaq.formats.vendor_maps import cmd_analyze_vendor_map

        return cmd_analyze_vendor_map(args, vf, settings, console)
    with _busy(args, f"fitting {len(vf.curves)} curve(s) of {vf.path.name}"):
        out = analyze_file(vf, settings)
    if vf.modality == "force-distance":
        _print_fd(out, console)
    else:
        _print_dwell(out, console)
    if args.json:
        from spmdaq.formats.export import write_json_new

        write_json_new(args.json, out)
    if out["n_ok"] == 0:
        why = out["curves"][0]["status"]
        print(f"{prog}: {vf.path.name}: no curve could be analysed ({why})", file=sys.stderr)
        return 1
    return 0


def add_export_parser(sub) -> argparse.ArgumentParser:
    """`spmdaq export RECORD --format csv|gsf|gwy --out PATH`."""
    exp = sub.add_parser("export", help="write a record's curves, spectra or maps in formats "
                                        "others read (CSV, Gwyddion .gsf / .gwy)")
    exp.add_argument("record", metavar="RECORD",
                     help="a run record, a map record, or a vendor file")
    exp.add_argument("--format", required=True, choices=("csv", "gsf", "gwy"), dest="format")
    exp.add_argument("--out", required=True, metavar="PATH",
                     help="output file (never overwritten); for .gsf one file per map: "
                          "PATH with the map's name before the suffix")
    exp.add_argument("--map", metavar="NAME", dest="map_name",
                     help="gsf/gwy: only this map (default: every map)")
    return exp


def cmd_export(args: argparse.Namespace) -> int:
    """`spmdaq export`: see spmdaq.formats.export."""
    from spmdaq.formats.export import ExportError, export_record

    try:
        written = export_record(args.record, args.format, args.out,
                                only=getattr(args, "map_name", None))
    except ExportError as exc:
        print(f"spmdaq export: {exc}", file=sys.stderr)
        return 1
    for line in written:
        print(line)
    return 0


def cmd_plot_vendor(args: argparse.Namespace) -> int:
    """`spmdaq plot FILE` on a vendor file: see spmdaq.formats.plots."""
    from spmdaq.formats.plots import plot_vendor

    vf, settings = _load(args, "spmdaq plot")
    if vf is None:
        return settings
    if vf.is_map:
        print(f"spmdaq plot: {vf.path.name} is a map: analyse it first (spmdaq analyze "
              f"{vf.path.name} --out map.h5), then plot map.h5", file=sys.stderr)
        return 1
    paths = plot_vendor(vf, settings, args.out)
    for path in paths:  # as for run and map records: the files written, one a line
        print(path)
    return 0 if paths else 1

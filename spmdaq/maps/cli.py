"""The map verbs of the command line: `spmdaq map`, and `spmdaq analyze` / `spmdaq plot` when
their record is a map record (`spmdaq.cli` dispatches here)."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any


class MapProgress:
    """Reporter of `run_map`: a rich progress bar with pixels/s and the ETA; steps as lines."""

    def __init__(self, console=None, quiet: bool = False):
        from rich.console import Console

        self.console = console or Console(stderr=True)
        self.quiet = quiet  # -q: no bar, no step lines (errors still go to stderr)
        self._progress = None
        self._task = None

    def __enter__(self) -> MapProgress:
        return self

    def __exit__(self, *exc) -> None:
        if self._progress is not None:
            self._progress.stop()

    def __call__(self, kind: str, payload: Any) -> None:
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        if self.quiet:
            return
        if kind == "map_start":
            self._start = payload
        elif kind == "pixel":
            if self._progress is None:
                start = getattr(self, "_start", {"n": 0, "done": 0})
                self._progress = Progress(
                    TextColumn("map"), BarColumn(), MofNCompleteColumn(),
                    TextColumn("[progress.data.speed]{task.fields[rate]}"),
                    TextColumn("ETA"), TimeRemainingColumn(), TimeElapsedColumn(),
                    console=self.console, transient=False)
                self._progress.start()
                self._task = self._progress.add_task("map", total=start["n"],
                                                     completed=start["done"], rate="")
            self._progress.advance(self._task)
            task = self._progress.tasks[0]
            speed = task.speed
            self._progress.update(self._task,
                                  rate=f"{speed:.2f} pixels/s" if speed else "")
        elif kind in ("step", "warning", "analysis"):
            text = payload if isinstance(payload, str) else str(payload)
            if self._progress is not None:
                self._progress.console.print(f"· {text}")
            else:
                self.console.print(f"· {text}")


def cmd_map(args: argparse.Namespace) -> int:
    from spmdaq.maps.acquire import MapOptions, run_map
    from spmdaq.maps.grid import parse_grid, parse_origin, parse_size

    try:
        grid = parse_grid(args.grid) if args.grid else None
        size = parse_size(args.size) if args.size else None
        origin = parse_origin(args.origin) if args.origin else (0.0, 0.0)
    except ValueError as exc:
        print(f"spmdaq map: {exc}", file=sys.stderr)
        return 2
    if not args.resume and (args.site is None or grid is None or size is None):
        print("spmdaq map: --site, --grid and --size are required (or --resume map.h5)",
              file=sys.stderr)
        return 2
    opts = MapOptions(site=args.site, grid=grid, size=size, origin=origin, period=args.period,
                      device=args.device, config=args.config, out=args.out, json=args.json,
                      resume=args.resume, overwrite=args.overwrite, seed=args.seed)
    with MapProgress(quiet=getattr(args, "quiet", False)) as view:
        out = run_map(opts, reporter=view)
    print(f"map {out['grid'][0]}x{out['grid'][1]}: {out['pixels_ok']}/{out['pixels']} pixels "
          f"ok, {out['time_per_pixel_s']:.3f} s experiment time per pixel, band "
          f"{out['band_hz'][0]:g}..{out['band_hz'][1]:g} Hz; record {out['record']}")
    return 0


def cmd_analyze_map(args: argparse.Namespace) -> int:
    import numpy as np

    from spmdaq.maps.analysis import analyze_map
    from spmdaq.measure.view import CountProgress

    with CountProgress("analysing pixels", quiet=getattr(args, "quiet", False)) as progress:
        out = analyze_map(args.record, scheduler=args.scheduler, workers=args.workers,
                          phases=args.phases, progress=progress)
    m = out["maps"]
    e0 = np.array(m["instantaneous_modulus"], dtype=float)
    e1 = np.array(m["relaxed_modulus"], dtype=float)
    print(f"map {out['grid'][0]}x{out['grid'][1]}: {out['pixels_ok']} pixels analysed, "
          f"{out['pixels_failed']} failed or lost; instantaneous modulus "
          f"{np.nanmin(e0) / 1e3:.1f}..{np.nanmax(e0) / 1e3:.1f} kPa, relaxed "
          f"{np.nanmin(e1) / 1e3:.1f}..{np.nanmax(e1) / 1e3:.1f} kPa; band "
          f"{out['band_hz'][0]:g}..{out['band_hz'][1]:g} Hz")
    if "phases" in out:
        labels = np.array(out["phases"]["labels"], dtype=float)
        counts = [int(np.sum(labels == i)) for i in range(out["phases"]["k"])]
        print(f"phases: {counts} pixels (0 = softest)")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=2)
    return 0


def cmd_plot_map(args: argparse.Namespace) -> int:
    """`spmdaq plot MAP.h5`: the written PNG paths on stdout, one a line (as for a run
    record)."""
    from spmdaq.maps.plots import plot_map

    for path in plot_map(args.record, args.out):
        print(path)
    return 0

"""Regenerate the figures the docs show (docs/figures.md) on the embedded emulator.

    python tools/figures.py [--out docs/figures] [--grid 8x8] [--keep DIR] [--vendor-only]

1. `spmdaq measure` with the default configuration (the seed's bench, seed 0) and
   `spmdaq plot` of its record: fig2_deflection, fig3_spectra, fig4_creep, compliance,
   miic_error;
2. `spmdaq map --config examples/maps/two_phase.toml --site blend --grid NXxNY --size
   16e-6`, `spmdaq analyze --phases 2` and `spmdaq plot` of the map record: one
   map_<quantity>.png per analysed map, map_phases and map_creep_pixels;
3. the vendor files of tests/data/vendor (issue 24, no emulator; `--vendor-only` draws only
   these): `spmdaq plot` of a JPK force curve (paraboloid R = 40 nm, JPK's reference), a
   creep-compliance and a stress-relaxation dwell (sphere R = 10 um), and `spmdaq analyze
   --phases 2` and `spmdaq plot` of the JPK force map, into OUT/vendor/.

Every step is the documented command line, run as a child process; the records are kept
in --keep DIR (default: a temporary directory, removed). Seeded: the same command gives
the same records.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def spmdaq(*args: str, cwd: Path, resume: str | None = None, retries: int = 0) -> None:
    """Run `spmdaq ARGS` in `cwd`, again up to `retries` times if it fails (a loaded machine
    can miss a stage deadline); then, if it left the record `resume` incomplete, continue
    that record once."""
    cmd = [sys.executable, "-m", "spmdaq", *args]
    for _ in range(retries + 1):
        print("$ spmdaq " + " ".join(args), flush=True)
        if subprocess.run(cmd, cwd=cwd).returncode == 0:
            return
    if resume is not None and (cwd / resume).exists():
        print(f"$ spmdaq {args[1]} --resume {resume}", flush=True)
        if subprocess.run([sys.executable, "-m", "spmdaq", "-q", args[1], "--resume", resume],
                          cwd=cwd).returncode == 0:
            return
    raise SystemExit(f"tools/figures.py: spmdaq {' '.join(args)} failed")


def vendor_figures(out: Path, work: Path) -> None:
    """Step 3: the figures of the vendor files the tests ship (docs/figures.md)."""
    data = REPO / "tests" / "data" / "vendor"
    for name, flags, sub in (
            ("fmt-jpk-fd_spot3-0192.jpk-force", ["--tip-radius", "40e-9"], "force_curve"),
            ("fmt-jpk-cc_pr14-polymergel-2021.06.30.jpk-force",
             ["--tip-shape", "sphere", "--tip-radius", "10e-6"], "creep"),
            ("fmt-jpk-sr_cell1-0008.jpk-force", ["--tip-shape", "sphere", "--tip-radius",
                                                 "10e-6"], "relaxation")):
        spmdaq("plot", str(data / name), *flags, "--out", str(out / sub), cwd=work)
    vmap = work / "vendor_map.h5"
    vmap.unlink(missing_ok=True)
    spmdaq("-q", "analyze", str(data / "fmt-jpk-fd_map2x2_extracted.jpk-force-map"),
           "--tip-radius", "10e-6", "--phases", "2", "--out", str(vmap), cwd=work)
    spmdaq("plot", str(vmap), "--out", str(out / "map"), cwd=work)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default=str(REPO / "docs" / "figures"),
                        help="where the PNG files go (default: docs/figures)")
    parser.add_argument("--grid", default="8x8", help="map pixels NXxNY (default 8x8)")
    parser.add_argument("--keep", metavar="DIR", help="keep the records in DIR")
    parser.add_argument("--vendor-only", action="store_true",
                        help="only the vendor files' figures (step 3; seconds, no emulator)")
    args = parser.parse_args(argv)
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    work = Path(args.keep).resolve() if args.keep else Path(tempfile.mkdtemp("-figures"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        vendor_figures(out / "vendor", work)
        if args.vendor_only:
            return 0
        # a resumed run's captures come from two sessions: a fresh run is taken again
        spmdaq("-q", "measure", "--out", "run.h5", "--overwrite", cwd=work, retries=2)
        spmdaq("plot", "run.h5", "--out", str(out), cwd=work)
        spmdaq("-q", "map", "--config", str(REPO / "examples/maps/two_phase.toml"), "--site",
               "blend", "--grid", args.grid, "--size", "16e-6", "--out", "map.h5",
               "--overwrite", cwd=work, resume="map.h5")
        spmdaq("-q", "analyze", "map.h5", "--phases", "2", cwd=work)
        spmdaq("plot", "map.h5", "--out", str(out / "blend"), cwd=work)
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""`spmdaq analyze RECORD` wall time: the current code against a baseline, in one run.

The baseline is the analysis as it was before issue 25 (git ref BASELINE_REF, the commit the
work started from; `--baseline-ref` for another): its `spmdaq/` tree is exported with
`git archive` into a temporary directory and run with that directory first on PYTHONPATH,
so both are the same command line (`python -m spmdaq analyze RECORD --json FILE`, a fresh
process each: imports, the record's read, the analysis). Runs alternate (baseline, current)
`--repeat` times; the best wall time of each is reported (the machine is shared), with the
process CPU time (user + sys, of the child) next to it, their ratio, the import floor (a
process that only imports what the command needs and compiles the receding contact's
kernel), and how far the current results lie from the baseline's (max relative difference
of J(t), J(t)'s std, the moduli, Prony J0; the acceptance is < 0.1 %).

    python tools/bench/analyze.py [RECORD] [--repeat 3] [--baseline-ref REF]
                                  [--results-ref REF]

The baseline predates the as-built twin's analysis (calibration chain, receding contact,
adhesion: issues 20 and 21), which changed the results of a default-bench record by several
%: --results-ref compares the results with another commit's instead (e.g. the commit before
a speed change; run once, untimed), the timing stays against the baseline.

Without RECORD a default-bench record is made first (`spmdaq measure --out run.h5`, ~3 min).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
#: The commit issue 25's analysis work started from (the slow analysis).
BASELINE_REF = "47fd111"


def export_baseline(ref: str, into: Path) -> Path:
    """The `spmdaq` package of git `ref`, extracted under `into` (returned: the directory
    to put first on PYTHONPATH)."""
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", ref, "spmdaq"],
                             check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    return into


def run_analyze(record: Path, out: Path, pythonpath: Path | None) -> tuple[float, float]:
    """(wall s, child CPU s) of one `python -m spmdaq analyze record --json out`."""
    env = dict(os.environ)
    if pythonpath is not None:
        env["PYTHONPATH"] = str(pythonpath) + os.pathsep + env.get("PYTHONPATH", "")
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    # cwd: out's directory (python -m puts the cwd first on sys.path, before PYTHONPATH)
    proc = subprocess.run([sys.executable, "-m", "spmdaq", "analyze", str(record.resolve()),
                           "--json", str(out.resolve())], env=env, capture_output=True,
                          text=True, cwd=out.parent)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise SystemExit(f"spmdaq analyze failed ({'baseline' if pythonpath else 'current'})"
                         f":\n{proc.stderr[-2000:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


#: What `spmdaq analyze RECORD` imports and loads before any analysis (the CLI, the
#: analysis and record modules, the receding contact's kernel: llvmlite's object code, loaded
#: from its cache). scipy is not among them since 2026-12-25 evening (spmdaq.optimize, numpy's
#: FFTs); scipy.optimize's import was 0.2-0.4 s of it before.
FLOOR = """
import numpy as np
import spmdaq.cli
from spmdaq.formats.readers import is_vendor_file
from spmdaq.maps.store import is_map_record
from rich.console import Console
from spmdaq.measure.offline import analyze_record
from spmdaq.analysis import receding as r
r._mdr_common(np.zeros(4), np.full(1, 0.5), np.ones(1), np.ones(1), 1.0)
"""


def import_floor() -> tuple[float, float]:
    """(wall s, child CPU s) of a process that only imports what the analysis needs."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", FLOOR], check=True, cwd=ROOT)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def differences(new: dict, old: dict) -> dict[str, float]:
    """Max relative differences of the compared results."""
    def rel(a, b):
        a, b = np.asarray(a, float), np.asarray(b, float)
        return float(np.max(np.abs(a / b - 1.0)))

    out = {"J(t)": rel(new["creep"]["J"], old["creep"]["J"]),
           "J(t) std": rel(new["creep"]["J_std"], old["creep"]["J_std"])}
    for k in ("instantaneous", "relaxed", "instantaneous_std", "relaxed_std"):
        out[k] = rel(new["moduli"][k], old["moduli"][k])
    if old["prony"]["J0"] is not None:
        out["prony J0"] = rel(new["prony"]["J0"], old["prony"]["J0"])
    return out


def make_record(into: Path) -> Path:
    record = into / "run.h5"
    print("making a default-bench record (spmdaq measure, ~3 min) ...", flush=True)
    subprocess.run([sys.executable, "-m", "spmdaq", "measure", "--out", str(record),
                    "--json", str(into / "out.json")], check=True, capture_output=True)
    return record


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("record", nargs="?", type=Path, help="run record (default: make one)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--baseline-ref", default=BASELINE_REF)
    ap.add_argument("--results-ref", help="commit whose results the current ones are compared "
                    "with (default: the baseline's)")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="bench_analyze_") as tmp:
        tmp = Path(tmp)
        record = args.record or make_record(tmp)
        (tmp / "baseline").mkdir()
        base = export_baseline(args.baseline_ref, tmp / "baseline")
        # one untimed run each: the on-disk caches of each tree (.pyc, numba), the OS file cache
        run_analyze(record, tmp / "old.json", base)
        run_analyze(record, tmp / "new.json", None)
        walls: dict[str, list[tuple[float, float]]] = {"baseline": [], "current": []}
        for _ in range(max(args.repeat, 1)):
            walls["baseline"].append(run_analyze(record, tmp / "old.json", base))
            walls["current"].append(run_analyze(record, tmp / "new.json", None))
            walls.setdefault("floor", []).append(import_floor())
        against = tmp / "old.json"
        if args.results_ref:
            (tmp / "results").mkdir()
            against = tmp / "ref.json"
            run_analyze(record, against, export_baseline(args.results_ref, tmp / "results"))
        diff = differences(json.loads((tmp / "new.json").read_text()),
                           json.loads(against.read_text()))
    best = {k: min(v) for k, v in walls.items()}
    print(f"spmdaq analyze {record}  (best of {args.repeat}; wall s, child CPU s)")
    print(f"  baseline ({args.baseline_ref}): {best['baseline'][0]:7.2f} s wall "
          f"{best['baseline'][1]:7.2f} s CPU")
    print(f"  current:            {best['current'][0]:7.2f} s wall "
          f"{best['current'][1]:7.2f} s CPU")
    print(f"  of which imports:   {best['floor'][0]:7.2f} s wall {best['floor'][1]:7.2f} s CPU"
          " (a process that only imports the CLI and the analysis, and compiles its kernel)")
    print(f"  ratio baseline / current: {best['baseline'][0] / best['current'][0]:.1f}x wall, "
          f"{best['baseline'][1] / best['current'][1]:.1f}x CPU")
    ref = args.results_ref or args.baseline_ref
    print(f"  max relative difference of the results from {ref}'s: "
          + ", ".join(f"{k} {v:.1e}" for k, v in diff.items()))
    ok = best["current"][0] <= 1.0 and max(diff.values()) < 1e-3
    print(f"  acceptance (<= 1.0 s wall, < 0.1 %): {'met' if ok else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

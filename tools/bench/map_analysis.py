"""Map acquisition and analysis on Dask: 1 worker against 2 workers, in the same run.

    python tools/bench/map_analysis.py [--record map.h5] [--grid 32x32] [--size 16e-6]
                                       [--config examples/maps/two_phase.toml] [--check]
                                       [--threads] [--baseline-pixels 64]

Without --record it first acquires the map (`spmdaq map` on the embedded emulator, freerun)
and reports its wall time and experiment time per pixel. Then:

- CPU per pixel, in this process (no Dask; time.process_time, all threads), of the batched kernel
  (`spmdaq.maps.kernel.analyze_chunk`, the chunk a Dask task gets) and of the per-pixel
  baseline (`analyze_pixel`, the single-point analysis pixel by pixel), both on the same
  --baseline-pixels pixels spread over the map (0: all), their ratio, and whether they gave
  the same numbers (max relative difference);
- the whole map's analysis on a dask.distributed LocalCluster (127.0.0.1, processes, one
  thread each, the workers' statistical profiler off) of 1 and of 2 workers (with
  --threads also on the in-process threaded scheduler, 1 and 2 threads): wall times, the
  workers' CPU per pixel, the speed-up ratio 2 workers / 1 worker measured in this run on
  this machine, and whether every run gave the same maps. The machine's load (`uptime`)
  is printed before and after: on a shared machine the 2-worker ratio is only as good as
  the second core is free.

With --check it also scores the acceptance figures of docs/maps.md against the
configuration's own tables: the share of pixels more than one pixel from a phase boundary
labelled right, and each phase's median J(t) against its Prony table on [1/4500 s, 1/(2 pi f_lo)].
"""

from __future__ import annotations

import argparse
import sys
import time
import tomllib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from spmdaq.maps.acquire import MapOptions, run_map  # noqa: E402
from spmdaq.maps.analysis import analyze_map  # noqa: E402
from spmdaq.maps.grid import Grid, parse_grid, parse_size  # noqa: E402
from spmdaq.maps.store import MapReader  # noqa: E402


def site_creep(config: dict, name: str, t: np.ndarray) -> np.ndarray:
    """Truth J(t) (1/Pa) of the emulator's [samples.<name>] table (the file's tables over the
    emulator defaults, so a default table such as `pdms` or a KWW model works too): emulator
    truth, for scoring only."""
    from firmware_sim.config import parse_config
    from firmware_sim.plant.params import site_material
    from spmdaq.measure.config import parse_measure_config

    m = site_material(parse_config(parse_measure_config(config)[1]), name)
    t = np.asarray(t, dtype=float)[:, None]
    return m.J0 + np.sum(np.asarray(m.Ji)[None, :] * np.exp(-t / np.asarray(m.tau_i)[None, :]),
                         axis=1)


def truth_inside(grid: Grid, inclusions: list) -> tuple[np.ndarray, np.ndarray]:
    """(inside, interior): inclusion mask at pixel centres and the pixels more than one
    pixel from any phase boundary (all 8 neighbours in the same phase)."""
    x, y = grid.centres()
    inside = np.zeros(x.shape, dtype=bool)
    for cx, cy, r in inclusions:
        inside |= (x - cx) ** 2 + (y - cy) ** 2 <= r**2
    pad = np.pad(inside, 1, mode="edge")
    same = np.ones_like(inside)
    for dj in (-1, 0, 1):
        for di in (-1, 0, 1):
            same &= pad[1 + dj:1 + dj + inside.shape[0], 1 + di:1 + di + inside.shape[1]] == inside
    return inside, same


def score(out: dict, config: dict, site: str, grid: Grid) -> dict:
    """Acceptance figures of a --phases 2 analysis against the config's tables."""
    s = config["samples"][site]
    inside, interior = truth_inside(grid, s["inclusions"])
    labels = np.array(out["phases"]["labels"], dtype=float)
    right = (labels == inside.astype(float)) & interior
    t = np.array(out["phases"]["t"])
    errs = []
    for i, name in enumerate((s["matrix"], s["inclusion"])):
        truth = site_creep(config, name, t)
        errs.append(float(np.max(np.abs(np.array(out["phases"]["J"][i]) / truth - 1))))
    return {"labels_right": float(right.sum() / interior.sum()),
            "interior_pixels": int(interior.sum()), "phase_J_max_rel_err": errs}


def load() -> str:
    """The machine's load averages (`uptime`): the 2-worker ratio needs a free second core."""
    import os

    one, five, fifteen = os.getloadavg()
    return f"{one:.2f} {five:.2f} {fifteen:.2f} (1, 5, 15 min) on {os.cpu_count()} cores"


def _warm(record: str) -> None:
    """One pixel on a worker before it is timed: its imports, its compiled kernels."""
    from spmdaq.maps.analysis import analyze_stored_pixels, map_context

    with MapReader(record) as r:
        ok = np.flatnonzero(r.done_mask())
        analyze_stored_pixels(r, [int(ok[0])] if ok.size else [], map_context(r))


def cpu_per_pixel(record: str, n: int) -> tuple[int, float, float, float]:
    """(pixels, CPU s per pixel of the batched kernel, of the per-pixel baseline, max
    relative difference of their numbers) on n pixels spread over the map (0: all), in this
    process (time.process_time: every thread of it); the kernel gets them in chunks of a
    row, as a Dask task does."""
    from spmdaq.maps.analysis import (
        MAP_NAMES,
        STD_NAMES,
        analyze_stored_pixels,
        map_context,
    )

    with MapReader(record) as r:
        ctx = map_context(r)
        ok = np.flatnonzero(r.done_mask())
        ks = ok if not n or n >= ok.size else ok[np.linspace(0, ok.size - 1, n).astype(int)]
        ks = [int(k) for k in ks]
        analyze_stored_pixels(r, ks[:1], ctx)  # imports, the compiled kernels
        analyze_stored_pixels(r, ks[:1], ctx, batched=False)
        t0 = time.process_time()
        kernel = [x for i in range(0, len(ks), r.grid.nx)
                  for x in analyze_stored_pixels(r, ks[i:i + r.grid.nx], ctx)]
        t1 = time.process_time()
        single = analyze_stored_pixels(r, ks, ctx, batched=False)
        t2 = time.process_time()
    worst = 0.0
    for a, b in zip(single, kernel, strict=True):
        if a["status"] != b["status"]:
            worst = np.inf
            continue
        for name in (*MAP_NAMES, *(f"{q}_std" for q in STD_NAMES)):
            x, y = float(a[name]), float(b[name])
            if np.isfinite(x) or np.isfinite(y):
                worst = max(worst, abs(x - y) / abs(x) if x else abs(y))
        if np.all(np.isfinite(a["creep_J"])):
            worst = max(worst, float(np.max(np.abs(b["creep_J"] / a["creep_J"] - 1))))
    return len(ks), (t1 - t0) / len(ks), (t2 - t1) / len(ks), worst


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--record")
    ap.add_argument("--grid", default="32x32")
    ap.add_argument("--size", default="16e-6")
    ap.add_argument("--site", default="blend")
    ap.add_argument("--config", default=str(ROOT / "examples/maps/two_phase.toml"))
    ap.add_argument("--out", default="bench_map.h5")
    ap.add_argument("--check", action="store_true")
    ap.add_argument("--threads", action="store_true",
                    help="also time the in-process threaded scheduler (1 and 2 threads)")
    ap.add_argument("--baseline-pixels", type=int, default=64,
                    help="pixels the per-pixel baseline and the kernel are timed on (0: all)")
    args = ap.parse_args()
    print(f"load: {load()}")
    if args.record is None:
        nx, ny = parse_grid(args.grid)
        t0 = time.perf_counter()
        acq = run_map(MapOptions(site=args.site, grid=(nx, ny), size=parse_size(args.size),
                                 config=args.config, out=args.out, overwrite=True))
        wall = time.perf_counter() - t0
        print(f"acquisition {nx}x{ny}: {wall:.1f} s wall, {acq['time_per_pixel_s']:.3f} s "
              f"experiment time per pixel ({acq['pixels_ok']}/{acq['pixels']} ok)")
        args.record = args.out
    with MapReader(args.record) as r:
        grid = r.grid
    cpu_kernel = cpu_per_pixel(args.record, args.baseline_pixels)
    from distributed import Client, LocalCluster

    runs: dict[str, tuple[float, dict]] = {}
    worker_cpu: dict[int, float] = {}
    import dask

    for workers in (1, 2):
        # the workers' statistical profiler (every 10 ms) costs ~30 ms of CPU per pixel of
        # this Python-heavy analysis: off, as a production map cluster would have it
        with dask.config.set({"distributed.worker.profile.enabled": False}), \
                LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                             host="127.0.0.1", dashboard_address="127.0.0.1:0") as cluster, \
                Client(cluster.scheduler_address) as client:
            client.run(_warm, str(Path(args.record).absolute()))
            c0 = client.run(time.process_time)
            t0 = time.perf_counter()
            out = analyze_map(args.record, scheduler=cluster.scheduler_address, phases=2,
                              write=False)
            runs[f"LocalCluster {workers} worker(s)"] = (time.perf_counter() - t0, out)
            c1 = client.run(time.process_time)
            worker_cpu[workers] = sum(c1[w] - c0[w] for w in c1) / grid.n
    for threads in (1, 2) if args.threads else ():
        t0 = time.perf_counter()
        out = analyze_map(args.record, workers=threads, phases=2, write=False)
        runs[f"threads {threads}"] = (time.perf_counter() - t0, out)
    base = None
    n_cmp, t_kernel, t_pixel, worst = cpu_kernel
    print(f"CPU per pixel, in this process (no Dask; all its threads), the same {n_cmp} pixels:")
    print(f"  batched kernel (chunks of a row)  {1e3 * t_kernel:8.1f} ms")
    print(f"  per-pixel baseline (analyze_pixel) {1e3 * t_pixel:7.1f} ms")
    print(f"  ratio baseline / kernel: {t_pixel / t_kernel:.2f}x   (target: <= 30 ms per pixel)")
    print(f"  max relative difference kernel vs baseline: {worst:.3g}")
    print(f"analysis of {grid.nx}x{grid.ny} = {grid.n} pixels:")
    for name, (wall, _) in runs.items():
        print(f"  {name:28s} {wall:8.1f} s   {grid.n / wall:6.2f} pixels/s")
    for workers, cpu in worker_cpu.items():
        print(f"  LocalCluster {workers} worker(s): {1e3 * cpu:.1f} ms worker CPU per pixel "
              "(after one warm-up pixel per worker; worker profiler off)")
    w1 = runs["LocalCluster 1 worker(s)"][0]
    w2 = runs["LocalCluster 2 worker(s)"][0]
    print(f"  speed-up 2 vs 1 workers (LocalCluster): {w1 / w2:.2f}x   (target >= 1.7 on 2 "
          "free cores)")
    if args.threads:
        t1, t2 = runs["threads 1"][0], runs["threads 2"][0]
        print(f"  speed-up 2 vs 1 threads (in process): {t1 / t2:.2f}x")
    maps = [o["maps"] for _, o in runs.values()]
    same = all(m == maps[0] for m in maps)
    print(f"  same maps on every scheduler: {same}")
    print(f"load: {load()}")
    base = runs["LocalCluster 2 worker(s)"][1]
    if args.check:
        config = tomllib.loads(Path(args.config).read_text())
        s = score(base, config, args.site, grid)
        print(f"  labels right (pixels > 1 pixel from a boundary): {s['labels_right']:.2%} of "
              f"{s['interior_pixels']}; per-phase median J(t) max rel. error "
              f"{', '.join(f'{e:.2%}' for e in s['phase_J_max_rel_err'])}")
    return 0 if same and worst <= 1e-9 else 1


if __name__ == "__main__":
    raise SystemExit(main())

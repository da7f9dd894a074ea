"""Emulator throughput and realtime pacing.

Prints, in one run:
- simulated samples per second of the full plant (freerun, one core) next to the pure-Python
  form of the very same per-sample step (`step_block.py_func`), and their ratio;
- a realtime run at 100 kS/s in the target process: overruns and task execution time (TET).

    python tools/bench/emulator.py [--realtime-seconds 30] [--rate 100e3]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import firmware_sim as fs  # noqa: E402
from firmware_sim.plant import Plant  # noqa: E402
from firmware_sim.plant import kernel as K  # noqa: E402
from firmware_sim.target import TargetProcess  # noqa: E402


def broadband_drive(n: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    return 1.5 + 0.04 * np.convolve(rng.standard_normal(n), np.ones(4) / 4, mode="same")


def samples_per_second(config, n: int, block: int, pure: bool = False) -> float:
    plant = Plant(config, site="pdms", stage_z=-config["samples.pdms.surface_height"])
    ao = broadband_drive(n)
    original = K.step_block
    if pure:
        K.step_block = original.py_func
    try:
        plant.run(ao[:block])  # compile / warm up
        t = time.perf_counter()
        for i in range(0, n, block):
            plant.run(ao[i:i + block])
        return n / (time.perf_counter() - t)
    finally:
        K.step_block = original


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--realtime-seconds", type=float, default=30.0)
    ap.add_argument("--rate", type=float, default=100e3)
    args = ap.parse_args()
    config = fs.load_config()
    block = config["engine.block_size"]
    compiled = samples_per_second(config, 4_000_000, block)
    pure = samples_per_second(config, 20_000, block, pure=True)
    fs_rate = config["daq.sample_rate"]
    print("| plant step (full plant, PDMS contact, broadband drive) | samples/s | ratio |")
    print("|---|---:|---:|")
    print(f"| pure-Python reference (same step, interpreted) | {pure:,.0f} | 1 |")
    print(f"| compiled (numba), freerun, one core | {compiled:,.0f} | {compiled / pure:,.0f}x |")
    print(f"\ncompiled plant = {compiled / fs_rate:.0f}x real time at {fs_rate / 1e3:g} kS/s")

    rt = config.replace(**{"daq.sample_rate": args.rate})
    n = int(args.realtime_seconds * args.rate)
    with TargetProcess(rt, clock="realtime", timeout=args.realtime_seconds + 60) as target:
        target.call("hold", block)
        t = time.perf_counter()
        out = target.call("hold", n)
        wall = time.perf_counter() - t
    tm = out["timing"]
    print(f"\nrealtime {args.rate / 1e3:g} kS/s for {args.realtime_seconds:g} s "
          f"({tm['blocks']} blocks of {block} samples, period {tm['block_period'] * 1e3:.2f} ms):")
    print("| overruns | TET min | TET mean | TET max | TET max / period | wall / sample time |")
    print("|---:|---:|---:|---:|---:|---:|")
    print(f"| {tm['overruns']} | {tm['tet_min'] * 1e6:.0f} us | {tm['tet_mean'] * 1e6:.0f} us | "
          f"{tm['tet_max'] * 1e6:.0f} us | {tm['tet_max'] / tm['block_period']:.3f} | "
          f"{wall / (n / args.rate):.4f} |")


if __name__ == "__main__":
    main()

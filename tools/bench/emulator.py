"""Emulator throughput and realtime pacing.

Prints, in one run:
- simulated samples per second of the full plant (freerun, one core), default (the as-built
  bench, every physics feature on; in contact, and out of contact) and the seed's idealisation
  (configs/seed_ideal.toml), next to the pure-Python form of the very same per-sample step
  (`step_block` and every helper it calls interpreted: `.py_func`), and their ratio;
- the default bench with the other lever integrator (`cantilever.integrator`: "bdf2", the
  BDF2 sub-steps, against "exact", the precomputed matrix exponentials) in the same run, in
  contact: MS/s of each and their ratio;
- a realtime run at 100 kS/s in the target process: overruns and task execution time (TET);
- the realtime check at the default 50 kS/s: zero overruns over 2 s, free and in contact with
  the PDMS surface under broadband drive (exit status 1 if not).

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


def samples_per_second(config, n: int, block: int, pure: bool = False,
                       offset: float = 1.5) -> tuple[float, float]:
    """Plant samples per second, on the wall clock and per second of this process's CPU time
    (the latter is what the plant costs; the former also counts what other processes on a
    loaded machine take from it); `pure`: every compiled function of the kernel module
    (step_block and all the helpers it calls) swapped for its interpreted Python form."""
    plant = Plant(config, site="pdms", stage_z=-config["samples.pdms.surface_height"])
    ao = broadband_drive(n) - 1.5 + offset
    compiled = {name: f for name, f in vars(K).items() if hasattr(f, "py_func")}
    if pure:
        for name, f in compiled.items():
            setattr(K, name, f.py_func)
    try:
        plant.run(ao[:block])  # compile / warm up
        t, c = time.perf_counter(), time.process_time()
        for i in range(0, n, block):
            plant.run(ao[i:i + block])
        return n / (time.perf_counter() - t), n / (time.process_time() - c)
    finally:
        for name, f in compiled.items():
            setattr(K, name, f)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--realtime-seconds", type=float, default=30.0)
    ap.add_argument("--rate", type=float, default=100e3)
    args = ap.parse_args()
    config = fs.load_config()
    block = config["engine.block_size"]
    compiled, compiled_cpu = samples_per_second(config, 1_000_000, block)
    pure, pure_cpu = samples_per_second(config, 5_000, block, pure=True)
    fs_rate = config["daq.sample_rate"]
    print("| plant step (full plant, PDMS contact, broadband drive) | samples/s (wall) | ratio "
          "| samples/s (CPU) | ratio |")
    print("|---|---:|---:|---:|---:|")
    print(f"| pure-Python reference (same step, interpreted) | {pure:,.0f} | 1 | "
          f"{pure_cpu:,.0f} | 1 |")
    print(f"| compiled (numba), freerun, one core | {compiled:,.0f} | {compiled / pure:,.0f}x | "
          f"{compiled_cpu:,.0f} | {compiled_cpu / pure_cpu:,.0f}x |")
    other = "exact" if config["cantilever.integrator"] == "bdf2" else "bdf2"
    alt, alt_cpu = samples_per_second(config.replace(**{"cantilever.integrator": other}),
                                      1_000_000, block)
    print(f"| compiled, cantilever.integrator = {other!r}, freerun, one core | {alt:,.0f} | "
          f"{alt / pure:,.0f}x | {alt_cpu:,.0f} | {alt_cpu / pure_cpu:,.0f}x |")
    ex, ex_cpu, bd, bd_cpu = ((alt, alt_cpu, compiled, compiled_cpu) if other == "exact" else
                              (compiled, compiled_cpu, alt, alt_cpu))
    print(f"\nin contact, every physics feature of the default bench on: exact integrator "
          f"{ex_cpu / 1e6:.3f} MS/s, BDF2 {bd_cpu / 1e6:.3f} MS/s per CPU second; exact / BDF2 "
          f"{ex / bd:.2f}x (wall), {ex_cpu / bd_cpu:.2f}x (CPU)")
    print(f"compiled plant = {compiled / fs_rate:.1f}x real time at {fs_rate / 1e3:g} kS/s "
          f"(wall), {compiled_cpu / fs_rate:.1f}x per CPU second")
    # out of contact (force curves, approach, lift between map pixels): the solver-free path
    free, free_cpu = samples_per_second(config, 1_000_000, block, offset=-2.0)
    print(f"compiled plant out of contact (AO -2 V): {free:,.0f} samples/s (wall), "
          f"{free_cpu:,.0f} (CPU)")

    # the seed's idealisation (quasi-static, paraboloid: the lean _step_ideal loop), same
    # comparison; the default above is the realistic bench (oscillator sub-steps, sphere, DMT)
    from spmdaq.measure.config import load_measure_config

    ideal = fs.config.parse_config(load_measure_config(
        Path(fs.__file__).parent / "configs" / "seed_ideal.toml")[1])
    r_compiled, r_compiled_cpu = samples_per_second(ideal, 4_000_000, block)
    r_pure, r_pure_cpu = samples_per_second(ideal, 20_000, block, pure=True)
    print("\n| seed-ideal plant (configs/seed_ideal.toml, PDMS contact) | samples/s (wall) | ratio "
          "| samples/s (CPU) | ratio |")
    print("|---|---:|---:|---:|---:|")
    print(f"| pure-Python reference (same step, interpreted) | {r_pure:,.0f} | 1 | "
          f"{r_pure_cpu:,.0f} | 1 |")
    print(f"| compiled (numba), freerun, one core | {r_compiled:,.0f} | "
          f"{r_compiled / r_pure:,.0f}x | {r_compiled_cpu:,.0f} | "
          f"{r_compiled_cpu / r_pure_cpu:,.0f}x |")
    print(f"compiled seed-ideal plant = {r_compiled / fs_rate:.1f}x real time at "
          f"{fs_rate / 1e3:g} kS/s (wall), {r_compiled_cpu / fs_rate:.1f}x per CPU second")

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

    # the realtime check moved here from tests/test_engine.py (no wall-clock asserts in CI):
    # 2 s of sample time at the default 50 kS/s must run with zero overruns
    with TargetProcess(config, clock="realtime", timeout=60) as target:
        target.call("hold", block)  # compile outside the timed run
        t = time.perf_counter()
        out = target.call("hold", int(2 * fs_rate))
        wall = time.perf_counter() - t
    tm = out["timing"]
    ok = tm["overruns"] == 0 and tm["tet_max"] < tm["block_period"]
    print(f"\nrealtime check at {fs_rate / 1e3:g} kS/s, 2 s: {tm['overruns']} overruns, TET max "
          f"{tm['tet_max'] / tm['block_period']:.3f} of the period, wall / sample time "
          f"{wall / 2:.4f}: {'PASS' if ok else 'FAIL'}")

    # the same in contact (the costly path): approach the PDMS surface in real time, then 2 s
    # of broadband drive pressing on it; the stats are the engine's, approach included
    with TargetProcess(config, clock="realtime", timeout=120) as target:
        target.call("move_stage_z", -config["samples.pdms.surface_height"] + 1e-6,
                    stop_volts=0.05)
        out = target.call("run_finite", broadband_drive(int(2 * fs_rate)) - 1.5 + 0.3)
    tm = out["timing"]
    contact = float(np.mean(out["indentation"] > 0))
    ok_c = tm["overruns"] == 0 and tm["tet_max"] < tm["block_period"]
    print(f"realtime check in contact at {fs_rate / 1e3:g} kS/s, 2 s ({contact:.0%} of samples "
          f"in contact): {tm['overruns']} overruns, TET mean {tm['tet_mean'] * 1e6:.0f} us, "
          f"max {tm['tet_max'] / tm['block_period']:.3f} of the period: "
          f"{'PASS' if ok_c else 'FAIL'}")
    if not (ok and ok_c):
        sys.exit(1)


if __name__ == "__main__":
    main()

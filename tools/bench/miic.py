"""MIIC against the plain DC-gain feedforward on the same plant, in one run.

On the embedded emulator (PDMS, approached to the normal load) it measures the scanner with a
broadband probe, then plays
- the DC-gain feedforward u = z_d / G(0) (affine: the probe's DC relation), and
- the MIIC iterations of the seed's Eq. 1,
and prints the in-band relative RMS tracking error of each, and their ratio.

    python tools/bench/miic.py [--config plant.toml] [--duration 6] [--seed 0]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import spmdaq  # noqa: E402
from spmdaq.measure_config import load_measure_config  # noqa: E402
from spmdaq.miic import (  # noqa: E402
    MiicLearner,
    choose_alpha,
    estimate_frequency_response,
    tracking_metrics,
)
from spmdaq.plans.broadband import TAIL, copies_of, trial_waveform  # noqa: E402
from spmdaq.signals import band_limited_white_noise, design_excitation  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", help="TOML with emulator (and measurement) tables")
    ap.add_argument("--duration", type=float, default=6.0, help="s per copy")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    cfg, emulator = load_measure_config(args.config)
    from firmware_sim import parse_config

    emu = parse_config(emulator).replace(**{"noise.seed": args.seed})
    fs, copies = cfg["measure"]["sample_rate"], cfg["excitation"]["copies"]
    preroll = int(cfg["excitation"]["preroll"] * fs)
    cutoff = cfg["excitation"]["cutoff_hz"]
    invols = emu["cantilever.invols_nm_per_volt"] * 1e-9  # true values: a bench of control
    exc = design_excitation(sample_rate=fs, duration=args.duration, cutoff_hz=cutoff,
                            rms=cfg["excitation"]["rms"],
                            normal_load=cfg["measure"]["normal_load"], copies=copies,
                            seed=args.seed)
    zd = exc.copy
    L = len(zd)
    with spmdaq.open("emu://", config=emu) as dev:
        dev.reset(args.seed)
        latency = dev.info.latency_samples
        assert dev.stage.approach(cfg["measure"]["normal_load"], 25e-6, timeout=60)
        hold = [0.0]

        def play(u: np.ndarray) -> np.ndarray:
            cap = dev.acquire(trial_waveform(u, copies, hold[0], preroll), sample_rate=fs)
            hold[0] = u[TAIL - 1]
            return copies_of(cap.volts["deflection"], preroll=preroll, copy_length=L,
                             copies=copies, latency=latency) * invols

        def error(z: np.ndarray) -> float:
            steady = z[L:].reshape(copies - 1, L).mean(0)
            return tracking_metrics(steady, zd, fs, cutoff).in_band

        probe = band_limited_white_noise(L, fs, cutoff, cfg["miic"]["probe_rms"], args.seed + 1)
        response = estimate_frequency_response(probe, play(probe), copies=copies,
                                               sample_rate=fs, cutoff_hz=cutoff)
        choice = choose_alpha(response, zd)
        u_ff = choice.dc_input + (zd - zd.mean()) / response.dc_gain
        e_ff = error(play(u_ff))
        learner = MiicLearner(zd, sample_rate=fs, cutoff_hz=cutoff, alpha=choice.alpha,
                              dc_input=choice.dc_input, dc_gain=choice.dc_gain,
                              ao_limits=(-10.0, 10.0), copies=copies,
                              target_error=cfg["miic"]["target_error"] / 4,
                              max_iterations=cfg["miic"]["max_iterations"])
        u = learner.first_input()
        history = []
        while True:
            step = learner.update(play(u))
            history.append(step.metrics.in_band)
            if step.done:
                break
            u = step.next_input
        e_miic = min(history)
    print(f"plant: resonance {emu['piezo.resonance_hz']:g} Hz, damping "
          f"{emu['piezo.damping_ratio']:g}, hysteresis {emu['piezo.hysteresis_width']:g}; "
          f"record {copies} x {args.duration:g} s at {fs / 1e3:g} kS/s, cutoff {cutoff:g} Hz")
    print("| drive | in-band RMS tracking error |")
    print("|---|---:|")
    print(f"| DC-gain feedforward u = z_d / G(0) | {e_ff:.2%} |")
    for k, e in enumerate(history):
        print(f"| MIIC iteration {k} | {e:.2%} |")
    print(f"\nMIIC best {e_miic:.3%} vs feedforward {e_ff:.1%}: {e_ff / e_miic:.0f}x lower")


if __name__ == "__main__":
    main()

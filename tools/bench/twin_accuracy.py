"""Issue 10 accuracy bench: `spmdaq measure` on the realistic bench and on other plants,
cantilevers, tips and materials (embedded emulator), J(t) and moduli against the emulator's
configured material, the +/- 2 sigma band coverage, and the seed's way (quasi_static,
paraboloid) on the realistic record: error per frequency of J*(w), on J(t) and the moduli.

    python tools/bench/twin_accuracy.py [--out DIR] [--cases realistic,kww_sphere,...]

Writes DIR/twin_accuracy.json, DIR/twin_seed_way_error.png and prints markdown tables
(docs/reproduction.md, "Issue 10"). Minutes per case on 2 cores.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT))

from test_twin_analysis_e2e import (  # noqa: E402
    REALISTIC,
    SEED,
    SOAK_CASES,
    errors,
    measure,
    merge_toml,
    prony_truth,
)

from spmdaq.analysis.pipeline import inputs_from_record  # noqa: E402
from spmdaq.analysis.point import AnalysisSettings, analyze_point  # noqa: E402
from spmdaq.analysis.prony import PronySeries  # noqa: E402
from spmdaq.record import open_record  # noqa: E402

SEED_SERIES = PronySeries(SEED["J0"], np.array(SEED["Ji"]), np.array(SEED["tau_i"]))
WAYS = {
    "realistic analysis (oscillator, tip-actuated, sphere, DMT)": {},
    "seed's way: quasi_static + paraboloid": {"cantilever_model": "quasi_static",
                                              "tip_shape": "paraboloid"},
    "quasi_static only (sphere, DMT)": {"cantilever_model": "quasi_static"},
    "paraboloid only (oscillator)": {"tip_shape": "paraboloid"},
}


def ways_on_record(rec: Path) -> dict:
    out = {}
    with open_record(rec) as reader:
        base = reader.config["measurement"]
        for name, over in WAYS.items():
            cfg = copy.deepcopy(base)
            cfg["analysis"].update(over)
            cfg["analysis"].update({"model": "prony", "prony_terms": 4})
            inp = inputs_from_record(reader, cfg)
            res = analyze_point(inp.sample, inp.reference, layout=inp.layout,
                                calibration=inp.calibration,
                                settings=AnalysisSettings.from_config(cfg))
            truth_w = SEED_SERIES.complex_compliance(2 * np.pi * res.freq_hz)
            t = res.creep_t
            jt = SEED_SERIES.creep_compliance(t)
            out[name] = {
                "freq": res.freq_hz, "J_err": np.abs(res.J / truth_w) - 1,
                "phase_err_deg": np.degrees(np.angle(res.J / truth_w)),
                "J_t_max": float(np.max(np.abs(res.creep_J / jt - 1))),
                "inst": float(res.instantaneous / SEED_SERIES.instantaneous_modulus() - 1),
                "relaxed": float(res.relaxed / SEED_SERIES.relaxed_modulus() - 1)}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "docs" / "figures"))
    ap.add_argument("--cases", default="realistic," + ",".join(sorted(SOAK_CASES)))
    args = ap.parse_args()
    outdir = Path(args.out)
    outdir.mkdir(parents=True, exist_ok=True)
    summary = {}
    seed_ways = None
    for name in args.cases.split(","):
        with tempfile.TemporaryDirectory() as tmp:
            if name == "realistic":
                text, truth = REALISTIC.read_text(), (lambda t: prony_truth(t, **SEED))
            else:
                extra, truth, _ = SOAK_CASES[name]
                text = merge_toml(REALISTIC.read_text(), extra)
            result, rec = measure(Path(tmp), text)
            e = errors(result, truth)
            summary[name] = {"J_max": e["J_max"], "instantaneous": e["inst"],
                             "relaxed": e["relaxed"], "coverage_2sigma": e["coverage"],
                             "model": result["model"]["kind"],
                             "J_rel_std_min": float(np.nanmin(np.array(result["creep"]["J_std"],
                                                                       float) /
                                                              np.array(result["creep"]["J"]))),
                             "adhesion_force": result["adhesion_force"]}
            print(name, json.dumps(summary[name]), flush=True)
            if name == "realistic":
                seed_ways = ways_on_record(rec)
    print("\n| case | model | max J(t) error | 1/J(0) error | 1/J(inf) error | "
          "+/-2 sigma coverage |\n|---|---|---|---|---|---|")
    for name, s in summary.items():
        print(f"| {name} | {s['model']} | {s['J_max']:.2%} | {s['instantaneous']:+.2%} | "
              f"{s['relaxed']:+.2%} | {s['coverage_2sigma']:.0%} |")
    if seed_ways:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 7), sharex=True)
        print("\n| analysis of the realistic record | max J(t) error | 1/J(0) error | "
              "1/J(inf) error | abs J* error at 10 Hz / 1 kHz / 4.5 kHz |\n"
              "|---|---|---|---|---|")
        for name, w in seed_ways.items():
            f = w["freq"]
            at = [w["J_err"][np.argmin(np.abs(f - x))] for x in (10.0, 1000.0, 4400.0)]
            print(f"| {name} | {w['J_t_max']:.1%} | {w['inst']:+.1%} | {w['relaxed']:+.1%} | "
                  + " / ".join(f"{x:+.1%}" for x in at) + " |")
            a1.semilogx(f, 100 * w["J_err"], lw=0.6, label=name)
            a2.semilogx(f, w["phase_err_deg"], lw=0.6, label=name)
        a1.set_ylabel("|J*| error (%)")
        a2.set_ylabel("phase error (deg)")
        a2.set_xlabel("frequency (Hz)")
        a1.legend(fontsize=7)
        a1.set_title("Realistic bench record: J*(w) error against the emulator's material")
        fig.tight_layout()
        fig.savefig(outdir / "twin_seed_way_error.png", dpi=110)
        summary["seed_ways"] = {k: {kk: vv for kk, vv in v.items()
                                    if not isinstance(vv, np.ndarray)}
                                for k, v in seed_ways.items()}
    (outdir / "twin_accuracy.json").write_text(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

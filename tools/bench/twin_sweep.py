"""Issue 10 acceptance from outside: other plants, cantilevers, tips and materials served by
`spmdaq emulate --config FILE --tcp`, measured by `spmdaq measure --device tcp://...` with a
host file that holds only what an operator knows (tip shape and radius / half-angle, Poisson
ratio, z-sensor scale, room temperature, which side the piezo moves; the DAQ's anti-alias
filter comes from the device's IDENTIFY). J(t) on [1/4500 s, 6 s]
and both moduli against the emulator's configured material, and the +/- 2 sigma coverage.

    python tools/bench/twin_sweep.py [--out DIR] [--cases a,b,...] [--jobs 2]

Each case writes DIR/<case>/{emulator.toml, host.toml, out.json, run.h5, *.log}; the table
(markdown, docs/reproduction.md "Issue 10, from outside") is printed and written to
DIR/twin_sweep.json. Minutes of CPU per case; at most --jobs cases at once.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
import tomllib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
REALISTIC = ROOT / "firmware_sim" / "configs" / "realistic.toml"
SEED_PRONY = {"J0": 9.11e-6, "Ji": [-2.08e-6, -1.53e-6, -1.51e-6, -2.37e-6],
              "tau_i": [25.28e-3, 2.90e-3, 0.47e-3, 0.05e-3]}

#: name -> emulator tables merged over firmware_sim/configs/realistic.toml. The host file is
#: derived from these by `operator_facts` (only what an operator knows).
CASES: dict[str, dict] = {
    "realistic": {},
    "stiff_cone": {"cantilever": {"spring_constant": 0.2, "free_resonance_hz": 15000.0,
                                  "quality_factor": 30.0, "tip_shape": "cone",
                                  "tip_half_angle_deg": 35.0}},
    "sample_scanner_paraboloid": {"piezo": {"actuates": "sample"},
                                  "cantilever": {"tip_shape": "paraboloid",
                                                 "free_resonance_hz": 8000.0,
                                                 "quality_factor": 10.0}},
    "kww_sphere": {"samples": {"pdms": {"model": "kww", "Jg": 1.62e-6, "Je": 9.11e-6,
                                        "tau": 5e-3, "beta": 0.5}}},
    "fast_lever_22k": {"cantilever": {"spring_constant": 0.2, "free_resonance_hz": 22000.0,
                                      "quality_factor": 50.0, "tip_radius": 30e-9,
                                      "invols_nm_per_volt": 60.0}},
    "low_q_stiff_pdms": {"cantilever": {"free_resonance_hz": 7000.0, "quality_factor": 5.0,
                                        "tip_radius": 100e-9},
                         "samples": {"pdms": {"J0": 1.8e-6,
                                              "Ji": [-0.4e-6, -0.3e-6, -0.3e-6, -0.48e-6],
                                              "adhesion_force": 0.5e-9}}},
    "high_q_no_adhesion_3term": {"cantilever": {"quality_factor": 100.0},
                                 "piezo": {"resonance_hz": 2500.0},
                                 "samples": {"pdms": {"J0": 6e-6,
                                                      "Ji": [-2e-6, -1.5e-6, -1.2e-6],
                                                      "tau_i": [10e-3, 1e-3, 0.1e-3],
                                                      "adhesion_force": 0.0}}},
    "sticky_kww_cone": {"cantilever": {"tip_shape": "cone", "tip_half_angle_deg": 25.0,
                                       "invols_nm_per_volt": 120.0},
                        "samples": {"pdms": {"model": "kww", "Jg": 2e-6, "Je": 8e-6,
                                             "tau": 1e-3, "beta": 0.7,
                                             "adhesion_force": 0.5e-9}}},
}


def merge(base: dict, extra: dict) -> dict:
    out = {k: (merge(v, {}) if isinstance(v, dict) else v) for k, v in base.items()}
    for k, v in extra.items():
        out[k] = merge(out.get(k, {}), v) if isinstance(v, dict) else v
    return out


def to_toml(tables: dict, prefix: str = "") -> str:
    lines = []
    scalars = {k: v for k, v in tables.items() if not isinstance(v, dict)}
    if scalars and prefix:
        lines.append(f"[{prefix}]")
    lines += [f"{k} = {json.dumps(v)}" for k, v in scalars.items()]
    for k, v in tables.items():
        if isinstance(v, dict):
            lines.append(to_toml(v, f"{prefix}.{k}" if prefix else k))
    return "\n".join(lines)


def operator_facts(emu_path: Path) -> dict:
    """The host file: only what an operator of that bench knows (read here from the full
    emulator configuration, defaults included)."""
    import firmware_sim as fs

    c = fs.load_config(emu_path)
    return {"analysis": {"tip_shape": c["cantilever.tip_shape"],
                         "tip_radius": c["cantilever.tip_radius"],
                         "tip_half_angle_deg": c["cantilever.tip_half_angle_deg"],
                         "poisson": c["samples.pdms.poisson"],
                         "piezo_actuates": c["piezo.actuates"]},
            "calibration": {"z_sensor_nm_per_volt": c["piezo.z_sensor_nm_per_volt"],
                            "temperature": c["cantilever.temperature"]}}


def truth_of(emu_path: Path):
    """J(t) (1/Pa) of the emulator's PDMS: the configured Prony series or the KWW formula."""
    import firmware_sim as fs
    from spmdaq.contact.materials import kww_creep, prony_creep

    cfg = fs.load_config(emu_path)
    p = "samples.pdms."
    if cfg.get(p + "model", "prony") == "kww":
        return lambda t: kww_creep(t, Jg=cfg[p + "Jg"], Je=cfg[p + "Je"], tau=cfg[p + "tau"],
                                   beta=cfg[p + "beta"])
    return lambda t: prony_creep(t, J0=cfg[p + "J0"], Ji=cfg[p + "Ji"], tau_i=cfg[p + "tau_i"])


def run_case(name: str, outdir: Path) -> dict:
    d = outdir / name
    d.mkdir(parents=True, exist_ok=True)
    emu = merge(merge(tomllib.loads(REALISTIC.read_text()), CASES[name]),
                {"engine": {"clock": "freerun"}})
    (d / "emulator.toml").write_text(to_toml(emu) + "\n")
    (d / "host.toml").write_text(to_toml(operator_facts(d / "emulator.toml")) + "\n")
    log = open(d / "emulate.log", "w")
    srv = subprocess.Popen([sys.executable, "-m", "spmdaq", "emulate", "--config",
                            str(d / "emulator.toml"), "--tcp", "127.0.0.1:0"],
                           stdout=subprocess.PIPE, stderr=log, text=True, cwd=ROOT)
    t0 = time.monotonic()
    try:
        url = ""
        while not url.startswith("tcp://"):
            line = srv.stdout.readline()
            if not line:
                raise RuntimeError(f"{name}: the emulator exited: "
                                   f"{(d / 'emulate.log').read_text()}")
            url = line.split()[-1] if line.startswith("listening") else ""
        proc = subprocess.run([sys.executable, "-m", "spmdaq", "measure", "--device", url,
                               "--config", str(d / "host.toml"), "--out", str(d / "run.h5"),
                               "--json", str(d / "out.json"), "--overwrite"],
                              capture_output=True, text=True, timeout=3600, cwd=ROOT)
        (d / "measure.log").write_text(proc.stdout + proc.stderr)
        if proc.returncode != 0:
            return {"case": name, "error": proc.stderr.strip().splitlines()[-1:]}
    finally:
        srv.terminate()
        try:
            srv.wait(timeout=20)
        except subprocess.TimeoutExpired:
            srv.kill()
            srv.wait()
        log.close()
    res = json.loads((d / "out.json").read_text())
    truth = truth_of(d / "emulator.toml")
    t = np.array(res["creep"]["t"], float)
    j = np.array(res["creep"]["J"], float)
    sd = np.array(res["creep"]["J_std"], float)
    jt = truth(t)
    m = res["moduli"]
    j0, jinf = float(truth(np.array([0.0]))[0]), float(truth(np.array([1e6]))[0])
    return {"case": name, "J_max": float(np.max(np.abs(j / jt - 1))),
            "instantaneous": m["instantaneous"] * j0 - 1, "relaxed": m["relaxed"] * jinf - 1,
            "coverage_2sigma": float(np.mean(np.abs(j - jt) <= 2 * sd)),
            "J_rel_std_median": float(np.median(sd / j)), "model": res["model"]["kind"],
            "adhesion_force": res.get("adhesion_force"), "wall_s": time.monotonic() - t0}


def _guarded(name: str, outdir: Path) -> dict:
    try:
        return run_case(name, outdir)
    except Exception as exc:  # one failed case is a row of the table, not the end of the sweep
        return {"case": name, "error": f"{type(exc).__name__}: {exc}"}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None, help="directory (default: a temporary one)")
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args()
    outdir = Path(args.out or tempfile.mkdtemp(prefix="twin_sweep_"))
    names = args.cases.split(",")
    unknown = [n for n in names if n not in CASES]
    if unknown:
        print(f"twin_sweep: unknown case(s) {unknown}; known: {list(CASES)}", file=sys.stderr)
        return 2
    with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        rows = []
        for row in pool.map(lambda n: _guarded(n, outdir), names):
            print(json.dumps(row), flush=True)
            rows.append(row)
    print("\n| case | model | max J(t) error | 1/J(0) error | 1/J(inf) error | "
          "+/-2 sigma coverage | median rel. std |\n|---|---|---|---|---|---|---|")
    for r in rows:
        if "error" in r:
            print(f"| {r['case']} | failed: {r['error']} | | | | | |")
            continue
        print(f"| {r['case']} | {r['model']} | {r['J_max']:.2%} | {r['instantaneous']:+.2%} | "
              f"{r['relaxed']:+.2%} | {r['coverage_2sigma']:.0%} | {r['J_rel_std_median']:.1%} |")
    (outdir / "twin_sweep.json").write_text(json.dumps(rows, indent=2))
    print(f"\nwritten {outdir}", flush=True)
    ok = [r for r in rows if "error" not in r]
    passed = (len(ok) == len(rows)
              and all(r["J_max"] < 0.03 and abs(r["instantaneous"]) < 0.05
                      and abs(r["relaxed"]) < 0.05 for r in ok)
              and sum(r["coverage_2sigma"] < 0.9 for r in ok) <= 1)
    print("acceptance (J < 3 %, moduli < 5 %, coverage >= 90 % in all but one):",
          "met" if passed else "NOT met")
    return 0 if passed else 1


if __name__ == "__main__":
    raise SystemExit(main())

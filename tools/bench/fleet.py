"""Issue 21 fleet bench: as-built instruments (`variation.seed` 1..n), each measured end to end
by `spmdaq measure` on the embedded emulator with all calibrations and the host told only the
nominal configuration; truth from `firmware_sim.variation.truth` (this bench's eyes only).

Per instrument: truth, result, standard uncertainty and z = (result - truth) / std for
J(1 ms), 1/J(0) and 1/J(inf), and the max J(t) error on [1/4.5 kHz, 6 s]; over the fleet
the max errors and the rms of z. The same records are re-analysed (a) with the tip
calibration switched off (nominal radius and half angle with their priors, the rest of the
chain as calibrated) and (b) the seed's way (massless lever, paraboloid, nominal z scale and
radius, no calibration beyond k and invols), for docs/reproduction.md.

    python tools/bench/fleet.py [--n 24] [--first 1] [--jobs 2] [--out DIR] [--keep DIR]
                                [--unit-toml FILE]
    python tools/bench/fleet.py --reanalyse --keep DIR   # the kept records, current analysis
    python tools/bench/fleet.py --collect --keep DIR     # the tables from the kept rows

Writes DIR/fleet.json and prints markdown tables (docs/analysis.md quotes them). About
2-3 minutes of one core per instrument for the measurement and ~1 minute for the
re-analyses; --jobs processes in parallel (BLAS pinned to one thread each).

The default fleet is 24 units (seeds 1..24), the issue's twelve and twelve more: the rms of
z over N honest units scatters by about 1/sqrt(2 N) (0.20 for 12, 0.14 for 24), and the tip
prior's z are not normal (the contact law is nonlinear in R), so one -3 sigma radius among
twelve moves the tip-off rms by ~0.4 on its own. Every table also prints the first 12 units'
summary line, so `--n 12` and the default can be compared on the same rows.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

QUANTITIES = (("J_1ms", "J(1 ms)", "1/Pa"), ("instantaneous_modulus", "1/J(0)", "Pa"),
              ("relaxed_modulus", "1/J(inf)", "Pa"))
T_MIN, T_MAX = 1 / 4500.0, 6.0
#: re-analysis with the tip calibration off: the chain attributes the tip calibration wrote
TIP_KEYS = ("tip_radius_fit_rel_std", "tip_half_angle_fit_rel_std",
            "tip_reference_modulus_rel_std", "tip_fit_correlation")
#: Failures of a loaded machine (the embedded target's start-up, a slow freerun stage), not of
#: the measurement: the unit is measured again, up to MEASURE_ATTEMPTS times.
TRANSIENT = ("no reply to Hello", "did not complete", "within 30 s")
MEASURE_ATTEMPTS = 3
WAYS = ("calibrated", "tip_off", "seed_way")
#: the issue's fleet (`variation.seed` 1..12): its summary is printed on its own too
ISSUE_SEEDS = 12
#: the operator's choice for the fleet: tip curves reaching the PDMS working depth (~80 nm; the
#: default 1 V stops at the cap: docs/analysis.md, "The fleet")
HOST_TOML = "[calibration]\ntip_overshoot_volts = 6.0\n"
SINGLE_THREAD = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def truth_of(rec: Path) -> dict:
    """This unit's true PDMS J(t) (Prony; the nominal retardation times, the drawn scale),
    from the emulator configuration the record keeps (the one the unit really ran)."""
    from firmware_sim import variation
    from spmdaq.record import open_record

    with open_record(rec) as reader:
        cfg = dict(reader.config["emulator"])
    full = variation.truth(cfg)
    tr = full["samples"]["pdms"]
    return {"J0": float(tr["J0"]), "Ji": [float(x) for x in tr["Ji"]],
            "tau_i": [float(x) for x in cfg["samples.pdms.tau_i"]],
            "tip_radius": float(full["cantilever"]["tip_radius"]),
            "tip_half_angle_deg": float(full["cantilever"]["tip_half_angle_deg"])}


def creep(t, tr) -> np.ndarray:
    t = np.atleast_1d(np.asarray(t, float))
    return tr["J0"] + (np.asarray(tr["Ji"]) * np.exp(-t[:, None] / np.asarray(tr["tau_i"]))
                       ).sum(1)


def score(res: dict, tr: dict) -> dict:
    """truth / result / std / z per quantity and the max J(t) error of one result JSON."""
    t = np.array(res["creep"]["t"], float)
    j = np.array(res["creep"]["J"], float)
    truth_t = creep(t, tr)
    keep = (t >= T_MIN * (1 - 1e-9)) & (t <= T_MAX * (1 + 1e-9))
    out = {"J_max_error": float(np.max(np.abs(j[keep] / truth_t[keep] - 1)))}
    j1 = float(np.exp(np.interp(np.log(1e-3), np.log(t), np.log(j))))
    b = res["uncertainty_budget"]
    m = res["moduli"]
    vals = {"J_1ms": (float(creep(1e-3, tr)[0]), j1, b["J_1ms"]["relative_std"] * j1),
            "instantaneous_modulus": (1 / float(creep(0.0, tr)[0]), m["instantaneous"],
                                      m["instantaneous_std"]),
            "relaxed_modulus": (1 / tr["J0"], m["relaxed"], m["relaxed_std"])}
    for q, (true, got, std) in vals.items():
        out[q] = {"truth": true, "result": got, "std": std, "z": (got - true) / std,
                  "error": got / true - 1}
    out["shares"] = {q: {k: v for k, v in b[q]["shares"].items() if v and v > 0.02}
                     for q in b}
    out["static_indentation"] = float(res["static_indentation"])
    return out


def prior_floor(row: dict, shape: str = "sphero_cone", radius: float = 57e-9,
                angle: float = 35.0) -> dict:
    """z = (result - truth) / std that an analysis exact in everything but the tip, which it
    takes at its nominal (radius, angle), would reach with the tip-off row's stated relative
    std: the small-signal law is f'(h) at the static indentation h0, so J reads
    f'_nominal(h0) / f'_true(h0) times the truth and the moduli its inverse. What the fleet's
    own tip draws allow the tip-off rms z to be, whatever the rest of the chain does."""
    from spmdaq.contact.geometry import geometry_function

    s, tr = row["tip_off"], row["truth"]
    h0 = s["static_indentation"]
    hh = h0 * np.array([1 - 1e-4, 1 + 1e-4])

    def slope(r, a):
        return float(np.diff(geometry_function(shape, tip_radius=r, tip_half_angle_deg=a)(hh))
                     [0])

    ratio = slope(radius, angle) / slope(tr["tip_radius"], tr["tip_half_angle_deg"])
    out = {}
    for q, _, _ in QUANTITIES:
        m = ratio if q == "J_1ms" else 1 / ratio
        out[q] = (m - 1) / (s[q]["std"] / s[q]["result"]) / m
    return out


def reanalyse(rec: Path, calibrated: bool = False) -> dict:
    """(tip calibration off, the seed's way; and with `calibrated` the record's own analysis
    as `spmdaq analyze` does it) of one record, as result JSONs."""
    from spmdaq.analysis.pipeline import analyze, inputs_from_record
    from spmdaq.analysis.point import AnalysisSettings, SiteData, analyze_point
    from spmdaq.record import open_record

    out = {}
    with open_record(rec) as reader:
        if calibrated:
            out["calibrated"] = analyze(inputs_from_record(reader)).as_json()
        nominal = reader.config["measurement"]
        inp = inputs_from_record(reader, nominal)  # calibrated z scale and tip, as measured
        attrs = dict(reader["calibration"].attrs)
    cal = inp.calibration
    # (a) the tip calibration off: nominal tip with its prior, the chain without the tip fit
    chain = tuple((k, v) for k, v in cal.chain if k not in TIP_KEYS and "_sens_" not in k)
    st_nom = AnalysisSettings.from_config(nominal)
    res = analyze_point(inp.sample, inp.reference, layout=inp.layout,
                        calibration=replace(cal, chain=chain), settings=st_nom)
    out["tip_off"] = res.as_json() if res.ok else {"status": res.status}
    # (b) the seed's way: massless lever, paraboloid, nominal radius and z scale
    z_nom = float(nominal["calibration"]["z_sensor_nm_per_volt"])
    z_cal = float(attrs.get("z_sensor_nm_per_volt", z_nom))
    f = z_nom / z_cal

    def nominal_z(s: SiteData) -> SiteData:
        # invols was measured against the z sensor: every length follows its scale; the
        # seed took one force curve (no drift interpolation)
        return replace(s, zsensor=s.zsensor * f, curve_z=s.curve_z * f,
                       deflection=s.deflection * f, curve_deflection=s.curve_deflection * f,
                       after_curve=None)

    st_seed = replace(st_nom, cantilever_model="quasi_static", tip_shape="paraboloid",
                      model="prony", prony_terms=4)
    seed_chain = tuple((k, v) for k, v in chain if not k.startswith("z_sensor_")) + (
        ("z_sensor_prior_rel_std", float(nominal["calibration"].get("z_sensor_uncertainty",
                                                                    0.01))),)
    seed_cal = replace(cal, chain=seed_chain, invols=cal.invols * f,
                       spring_constant=cal.spring_constant / f**2 if cal.thermal
                       else cal.spring_constant)  # thermal k ~ 1/invols^2
    res = analyze_point(nominal_z(inp.sample), nominal_z(inp.reference), layout=inp.layout,
                        calibration=seed_cal, settings=st_seed)
    out["seed_way"] = res.as_json() if res.ok else {"status": res.status}
    return out


def run_instrument(seed: int, work: str, measure: bool = True, emulator_toml: str = "") -> dict:
    """Measure unit `seed` (unless its record is kept in `work` already) and analyse it; the
    row is also written to work/unitNN/row.json (`--collect` reads them back).
    `emulator_toml`: more tables for every unit's configuration (not [variation])."""
    row = _run_instrument(seed, work, measure, emulator_toml)
    (Path(work) / f"unit{seed:02d}" / "row.json").write_text(json.dumps(row, default=float))
    return row


def _run_instrument(seed: int, work: str, measure: bool, emulator_toml: str = "") -> dict:
    for k, v in SINGLE_THREAD.items():
        os.environ[k] = v
    d = Path(work) / f"unit{seed:02d}"
    d.mkdir(parents=True, exist_ok=True)
    cfg = d / "plant.toml"
    rec, js = d / "run.h5", d / "out.json"
    row: dict = {"seed": seed}
    if measure and js.exists() and rec.exists() and cfg.exists():
        measure = False  # measured before (a kept record): re-analysed below
    if measure:
        cfg.write_text(f"[variation]\nseed = {seed}\n\n{HOST_TOML}\n{emulator_toml}")
        for attempt in range(1, MEASURE_ATTEMPTS + 1):
            proc = subprocess.run([sys.executable, "-m", "spmdaq", "measure", "--config",
                                   str(cfg), "--out", str(rec), "--json", str(js),
                                   "--overwrite", "-q"], capture_output=True, text=True,
                                  timeout=3600, env=dict(os.environ))
            if proc.returncode == 0:
                break
            lines = [ln for ln in proc.stderr.strip().splitlines()
                     if ln.strip() and "warn" not in ln.lower()]
            row["error"] = " | ".join(lines[-3:]) or f"exit status {proc.returncode}"
            if not any(t in row["error"] for t in TRANSIENT) or attempt == MEASURE_ATTEMPTS:
                return row
            row.setdefault("retried", []).append(row.pop("error"))
    elif not rec.exists():
        row["error"] = f"no record {rec}"
        return row
    tr = truth_of(rec)
    row["truth"] = tr
    res = json.loads(js.read_text()) if js.exists() else {}
    if measure:
        if res.get("status") != "ok":
            row["error"] = res.get("status")
            return row
        row["calibrated"] = score(res, tr)
    try:
        # a kept record is re-analysed with this code (its JSON may be an older analysis's)
        for name, r in reanalyse(rec, calibrated=not measure).items():
            row[name] = score(r, tr) if r.get("status") == "ok" else {"error": r["status"]}
    except Exception as exc:  # the bench reports what failed instead of stopping
        row["reanalysis_error"] = f"{type(exc).__name__}: {exc}"
    return row


def summary(rows: list[dict], way: str) -> dict:
    ok = [r[way] for r in rows if way in r and "error" not in r[way]]
    if not ok:
        return {"n": 0}
    out = {"n": len(ok), "J_max_error": max(r["J_max_error"] for r in ok)}
    for q, _, _ in QUANTITIES:
        z = np.array([r[q]["z"] for r in ok])
        out[q] = {"max_abs_error": float(max(abs(r[q]["error"]) for r in ok)),
                  "rms_z": float(np.sqrt(np.mean(z**2)))}
    return out


def summary_line(m: dict, label: str) -> str:
    return (f"{label}: max J(t) error {m['J_max_error']:.2%}; "
            + "; ".join(f"{lab}: max |error| {m[q]['max_abs_error']:.2%}, rms z "
                        f"{m[q]['rms_z']:.2f}" for q, lab, _ in QUANTITIES))


def print_tables(rows: list[dict], summaries: dict) -> None:
    for way, title in (("calibrated", "all calibrations"),
                       ("tip_off", "tip calibration off (nominal radius, 15 % prior)"),
                       ("seed_way", "the seed's way (massless lever, paraboloid, nominal z "
                                    "and radius)")):
        print(f"\n### {title}\n")
        print("| unit | J(1 ms) truth / result +/- std (z) | 1/J(0) truth / result +/- std "
              "(z) | 1/J(inf) truth / result +/- std (z) | max J(t) error |")
        print("|---|---|---|---|---|")
        for r in rows:
            s = r.get(way)
            if s is None or "error" in s:
                err = (s or {}).get("error") or r.get("error") or r.get("reanalysis_error")
                print(f"| {r['seed']} | failed: {err} | | | |")
                continue
            cells = []
            for q, _, unit in QUANTITIES:
                v = s[q]
                sc = 1e6 if unit == "1/Pa" else 1e-3
                u = "1/MPa" if unit == "1/Pa" else "kPa"
                cells.append(f"{v['truth'] * sc:.4g} / {v['result'] * sc:.4g} +/- "
                             f"{v['std'] * sc:.2g} {u} ({v['z']:+.2f})")
            print(f"| {r['seed']} | " + " | ".join(cells) + f" | {s['J_max_error']:.2%} |")
        m = summaries[way]
        if m.get("n"):
            print("\n" + summary_line(m, f"{m['n']} units"))
        f12 = summaries.get("first_12", {}).get(way, {})
        if f12.get("n"):
            print("\n" + summary_line(f12, f"The first {f12['n']} of them (seeds 1..12)"))
        if way == "tip_off" and m.get("n"):
            f = summaries["tip_prior_floor"]
            print("\nThe tip draws' own floor (`prior_floor`: an analysis exact but for the "
                  "nominal tip, with these stds): per unit z "
                  + ", ".join(f"{lab} [" + " ".join(f"{z:+.1f}" for z in f[q]["z"]) + "]"
                              for q, lab, _ in QUANTITIES)
                  + "; rms z " + ", ".join(f"{lab} {f[q]['rms_z']:.2f}"
                                           for q, lab, _ in QUANTITIES))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=24, help="instruments (default 24)")
    ap.add_argument("--first", type=int, default=1, help="first variation.seed")
    ap.add_argument("--jobs", type=int, default=2, help="parallel processes")
    ap.add_argument("--out", default=str(ROOT / "docs" / "figures"))
    ap.add_argument("--keep", default=None, help="keep the records in this directory")
    ap.add_argument("--reanalyse", action="store_true",
                    help="no measurement: re-analyse the records kept in --keep")
    ap.add_argument("--collect", action="store_true",
                    help="no runs: the tables from the rows kept in --keep")
    ap.add_argument("--unit-toml", default=None,
                    help="TOML file of more tables for every unit's configuration (e.g. a "
                         "plant option, a longer [approach] timeout on a loaded machine); not "
                         "[variation], which the bench sets")
    args = ap.parse_args()
    extra = Path(args.unit_toml).read_text() if args.unit_toml else ""
    if (args.reanalyse or args.collect) and not args.keep:
        ap.error("--reanalyse and --collect need --keep DIR (where the records are)")
    seeds = list(range(args.first, args.first + args.n))
    if args.collect:
        rows = [json.loads(p.read_text()) for n in seeds
                if (p := Path(args.keep) / f"unit{n:02d}" / "row.json").exists()]
        return report(rows, Path(args.out))
    with tempfile.TemporaryDirectory() as tmp:
        work = args.keep or tmp
        # units still to measure first, kept records after
        order = sorted(seeds, key=lambda n: (Path(work) / f"unit{n:02d}" / "out.json").exists())
        with ProcessPoolExecutor(max_workers=args.jobs) as pool:
            rows = list(pool.map(run_instrument, order, [work] * len(order),
                                 [not args.reanalyse] * len(order), [extra] * len(order)))
        rows.sort(key=lambda r: r["seed"])
    return report(rows, Path(args.out))


def report(rows: list[dict], out: Path) -> int:
    for r in rows:
        if "error" in r:
            print(f"unit {r['seed']}: {r['error']}", file=sys.stderr)
    summaries = {w: summary(rows, w) for w in WAYS}
    first = [r for r in rows if r["seed"] <= ISSUE_SEEDS]
    if ISSUE_SEEDS < len(rows) and first:
        summaries["first_12"] = {w: summary(first, w) for w in WAYS}
    floors = [prior_floor(r) for r in rows if "error" not in r.get("tip_off", {"error": 1})
              and "tip_radius" in r.get("truth", {})]
    if floors:
        summaries["tip_prior_floor"] = {
            q: {"z": [f[q] for f in floors],
                "rms_z": float(np.sqrt(np.mean([f[q] ** 2 for f in floors])))}
            for q, _, _ in QUANTITIES}
    print_tables(rows, summaries)
    out.mkdir(parents=True, exist_ok=True)
    (out / "fleet.json").write_text(json.dumps({"rows": rows, "summary": summaries},
                                               indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

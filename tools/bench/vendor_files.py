"""Vendor force-distance files: spmdaq's fit against JPK's published numbers and against
nanite's fit of the same curve (same model, same range), with the time per curve of both.

Prints, in one run:
- JPK Data Processing's results on `fmt-jpk-fd_spot3-0192.jpk-force` (paraboloid R = 40 nm,
  cone 30 deg, sphere R = 10 um, three-sided pyramid 20 deg; nu = 0.5; as quoted in nanite's
  test suite) next to spmdaq's, with the relative difference (acceptance: paraboloid 1 % and
  contact point 0.05 um, the others 3 %);
- every force-distance curve of tests/data/vendor fitted by spmdaq (paraboloid, R = 10 um,
  the JPK-default range) and by nanite (`hertz_para`, baseline fixed at 0 after its offset
  correction, unweighted, the same tip-position range, started at spmdaq's contact point),
  the relative difference of E (acceptance 2 %), and the time per curve of each, with
  their ratio measured in the same run (spmdaq's includes its preprocessing and its
  uncertainty propagation; nanite's the fit step alone, after its preprocessing);
- the creep-compliance files: the dwell's indentation residual (acceptance 2 % rms).

Exit status 1 if an acceptance fails.

    python tools/bench/vendor_files.py [--repeat 3] [--data DIR]

--data DIR adds every force-distance file of DIR (e.g. afmformats' whole tests/data, of
which tests/data/vendor ships a part) to the nanite comparison.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from spmdaq.formats.analyze import fit_force_curve  # noqa: E402
from spmdaq.formats.dwells import analyze_dwell_curve  # noqa: E402
from spmdaq.formats.readers import read_vendor_file  # noqa: E402
from spmdaq.formats.settings import settings_from  # noqa: E402

DATA = ROOT / "tests" / "data" / "vendor"
OPERATOR = {"spring_constant": "0.05", "invols": "50"}  # AFM Workshop / NT-MDT: none stored


def jpk_table() -> bool:
    curve = read_vendor_file(DATA / "fmt-jpk-fd_spot3-0192.jpk-force").curves[0]
    rows = [("paraboloid", {"tip_radius": "40e-9"}, 233.1e3, 0.01),
            ("cone", {"tip_half_angle": "30"}, 348.6e3, 0.03),
            ("sphere", {"tip_radius": "10e-6"}, 14.94e3, 0.03),
            ("pyramid3", {"tip_half_angle": "20"}, 396.1e3, 0.03)]
    ok = True
    print("JPK Data Processing on fmt-jpk-fd_spot3-0192.jpk-force (nu = 0.5)")
    print(f"{'tip':<11}{'JPK E (kPa)':>12}{'spmdaq E':>12}{'+/-':>8}{'diff':>9}"
          f"{'cp (um)':>10}  verdict")
    for shape, kw, e_jpk, tol in rows:
        fit = fit_force_curve(curve, settings_from(None, tip_shape=shape, poisson="0.5", **kw))
        d = fit.youngs_modulus / e_jpk - 1
        good = abs(d) <= tol
        if shape == "paraboloid":
            good = good and abs(fit.contact_point - 18.03e-6) <= 0.05e-6
        ok &= good
        print(f"{shape:<11}{e_jpk / 1e3:>12.2f}{fit.youngs_modulus / 1e3:>12.2f}"
              f"{fit.youngs_modulus_std / 1e3:>8.2f}{d:>+9.2%}{fit.contact_point * 1e6:>10.3f}"
              f"  {'ok' if good else 'FAIL'} (tol {tol:.0%})")
    return ok


def nanite_fit(d, window, cp0):
    import nanite

    idnt = nanite.Indentation(d._raw_data, d.metadata)
    idnt.apply_preprocessing(["compute_tip_position", "correct_force_offset"])
    x = np.asarray(idnt["tip position"][idnt["segment"] == 0])[window[0]:window[1]]
    p = idnt.get_initial_fit_parameters(model_key="hertz_para")
    p["baseline"].set(value=0, vary=False)
    p["R"].set(value=10e-6)
    p["nu"].set(value=0.5)
    p["contact_point"].set(value=float(cp0))
    t0 = time.perf_counter()
    idnt.fit_model(model_key="hertz_para", params_initial=p,
                   range_x=(float(x.min()), float(x.max())), range_type="absolute",
                   weight_cp=False, segment="approach")
    return idnt.fit_properties["params_fitted"]["E"].value, time.perf_counter() - t0


def nanite_table(repeat: int, extra: Path | None = None) -> bool:
    import afmformats

    ok = True
    st_file = settings_from(None, tip_shape="paraboloid", tip_radius="10e-6", poisson="0.5")
    print("\nforce-distance files: spmdaq vs nanite (paraboloid R = 10 um, same range)")
    print(f"{'file':<48}{'#':>3}{'spmdaq E (Pa)':>15}{'nanite E':>12}{'diff':>9}"
          f"{'spmdaq ms':>11}{'nanite ms':>11}{'ratio':>7}")
    t_s, t_n = [], []
    from spmdaq.formats.readers import SUFFIXES, meta_override

    paths = sorted(DATA.iterdir())
    if extra is not None:
        have = {p.name for p in paths}
        paths += sorted(p for p in extra.iterdir() if p.name not in have)
    for path in paths:
        if path.suffix not in SUFFIXES or "-fd_" not in path.name or "modified" in path.name:
            continue
        needs = path.suffix in (".csv", ".txt")
        st = settings_from(None, tip_shape="paraboloid", tip_radius="10e-6", poisson="0.5",
                           **OPERATOR) if needs else st_file
        vf = read_vendor_file(path, spring_constant=st.spring_constant, sensitivity=st.invols)
        override = (meta_override(path.suffix, st.spring_constant, st.invols)
                    if needs else None)
        logging.disable(logging.CRITICAL)
        group = afmformats.load_data(path, meta_override=override)
        for curve, d in zip(vf.curves, group, strict=True):
            times = []
            for _ in range(repeat):
                t0 = time.perf_counter()
                fit = fit_force_curve(curve, st)
                times.append(time.perf_counter() - t0)
            if fit.status != "ok":
                # a curve without indentation is no comparison (nanite's fit of it runs
                # away); any other refusal is a failure
                print(f"{path.name[:47]:<48}{curve.index:>3}  spmdaq: {fit.status} "
                      "(not compared)")
                ok &= fit.status.startswith(("no indentation", "no contact"))
                continue
            tn = []
            for _ in range(repeat):
                e_n, dt = nanite_fit(d, fit.window, fit.contact_point)
                tn.append(dt)
            diff = fit.youngs_modulus / e_n - 1
            ok &= abs(diff) <= 0.02
            ts, tnn = min(times), min(tn)
            t_s.append(ts)
            t_n.append(tnn)
            print(f"{path.name[:47]:<48}{curve.index:>3}{fit.youngs_modulus:>15.5g}"
                  f"{e_n:>12.5g}{diff:>+9.3%}{ts * 1e3:>11.1f}{tnn * 1e3:>11.1f}"
                  f"{ts / tnn:>7.2f}")
    print(f"median time per curve: spmdaq {np.median(t_s) * 1e3:.1f} ms, nanite "
          f"{np.median(t_n) * 1e3:.1f} ms (ratio {np.median(t_s) / np.median(t_n):.2f}, "
          f"same run; min of {repeat})")
    return ok


def creep_table() -> bool:
    ok = True
    print("\ncreep-compliance dwells (paraboloid R = 10 um, nu = 0.5)")
    print(f"{'file':<50}{'model':>8}{'E0 (Pa)':>10}{'Einf (Pa)':>11}{'indent. rms':>13}"
          f"{'of creep':>10}{'s':>7}")
    for path in sorted(DATA.glob("fmt-jpk-cc_*.jpk-force")):
        curve = read_vendor_file(path).curves[0]
        t0 = time.perf_counter()
        out = analyze_dwell_curve(curve, settings_from(None, tip_radius="10e-6"))
        dt = time.perf_counter() - t0
        if out["status"] != "ok":
            print(f"{path.name:<50} {out['status']}")
            ok = False
            continue
        m = out["moduli"]
        ok &= out["indentation_residual"] <= 0.02
        print(f"{path.name:<50}{out['model']['kind']:>8}{m['instantaneous']:>10.4g}"
              f"{m['relaxed']:>11.4g}{out['indentation_residual']:>13.3%}"
              f"{out['creep_residual']:>10.2%}{dt:>7.2f}")
    return ok


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="timing repeats (min is kept)")
    ap.add_argument("--data", type=Path, help="more vendor files (a directory)")
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    ok = jpk_table()
    try:
        import nanite  # noqa: F401
    except ImportError:
        print("\nnanite is not installed (pip install -e '.[test]'): comparison skipped")
        ok = False
    else:
        ok &= nanite_table(args.repeat, args.data)
    ok &= creep_table()
    print("\nall acceptances met" if ok else "\nan acceptance FAILED")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())

"""The calibration chain on the as-built twin (issue 21): each calibration against the unit's
truth (firmware_sim.variation), each failing when bypassed (the nominal value is off by more
than the tolerance the calibrated one meets), the optical-lever factor on the beam lever, the
chain's correlations, and the `spmdaq calibrate` verb's record rules."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

import spmdaq
from firmware_sim import parse_config
from firmware_sim.variation import _normal, truth
from spmdaq.calibration import BUTT_JASCHKE_OPTICAL_LEVER
from spmdaq.calibration.chain import budget, calibrated_config
from spmdaq.calibration.zsensor import z_sensor_scale
from spmdaq.measure.config import parse_measure_config
from spmdaq.plans.broadband import calibrate, thermal_step
from spmdaq.plans.runner import PlanRunner
from spmdaq.record import open_record

#: Wide tolerances of the units drawn here (relative std), so that every nominal value is
#: clearly wrong: the calibrations must find the true ones.
WIDTHS = {"z_sensor_scale": 0.05, "invols": 0.10, "spring_constant": 0.15, "tip_radius": 0.25}


def _unit_seed() -> int:
    """The first variation seed whose unit is >= 1.2 sigma off nominal in each widened
    quantity and within 1 sigma of its standards' certificates."""
    for seed in range(500):
        far = all(abs(_normal(seed, n)) >= 1.2 for n in WIDTHS)
        near = all(abs(_normal(seed, n)) < 1.0 for n in ("step_height:step_standard",
                                                         "youngs_modulus:ref_elastomer"))
        if far and near:
            return seed
    raise AssertionError("no such seed")


SEED = _unit_seed()
EMU = {"variation": {"seed": SEED, **WIDTHS}}


def _run(dev, plan):
    # generous stage timeout: a loaded 2-core CI machine runs the freerun plant slowly
    return PlanRunner(dev, None, sample_rate=50e3, stage_timeout=600.0).run(plan)


@pytest.fixture(scope="module")
def chain():
    """The whole chain once on this unit: (attrs, truth, nominal host config)."""
    cfg, _ = parse_measure_config({"calibration": {"thermal_duration": 10.0,
                                                   "tip_overshoot_volts": 6.0}})
    emu = parse_config(EMU)
    with spmdaq.open("emu://", config=emu, clock="freerun") as dev:
        dev.reset(0)
        result = _run(dev, calibrate(cfg, dev.info.latency_samples))
    return result.record_attrs(), truth(emu), cfg


def _check(cal: float, nominal: float, true: float, tol: float, what: str) -> None:
    """The calibrated value meets `tol` (relative) against the truth; the nominal one, which
    a bypassed calibration would report, does not."""
    assert abs(cal / true - 1) <= tol, f"{what}: calibrated {cal:.5g}, true {true:.5g}"
    assert abs(nominal / true - 1) > tol, f"{what}: the test cannot see a bypass"


def test_zsensor_scale_from_the_step_standard(chain):
    attrs, t, cfg = chain
    assert attrs["z_sensor_source"] == "step_standard"
    true = t["piezo"]["z_sensor_nm_per_volt"]
    # the true step is the certificate's draw: the calibration is right within it
    step = t["samples"]["step_standard"]["step_height"]
    assert attrs["z_sensor_nm_per_volt"] * step / 100e-9 == pytest.approx(true, rel=2e-3)
    _check(attrs["z_sensor_nm_per_volt"], cfg["calibration"]["z_sensor_nm_per_volt"], true,
           3 * attrs["z_sensor_rel_std"], "z sensor")
    # the certificate 100.0 +/- 0.5 nm (expanded, k = 2): u = 0.25 nm
    assert attrs["z_sensor_certificate_rel_std"] == pytest.approx(0.25e-9 / 100e-9)


def test_deflection_sensitivity_follows_the_calibrated_z(chain):
    attrs, t, cfg = chain
    _check(attrs["invols_nm_per_volt"], cfg["calibration"]["invols_nm_per_volt"],
           t["cantilever"]["invols_nm_per_volt"], 3 * attrs["invols_rel_std"], "invols")


def test_thermal_spring_constant(chain):
    attrs, t, cfg = chain
    _check(attrs["spring_constant"], cfg["calibration"]["spring_constant"],
           t["cantilever"]["spring_constant"], 3 * attrs["spring_constant_rel_std"], "k")


def test_tip_radius_on_the_reference_elastomer(chain):
    attrs, t, cfg = chain
    assert attrs["tip_source"] == "ref_elastomer" and "certified modulus" in attrs["tip_note"]
    _check(attrs["tip_radius"], cfg["analysis"]["tip_radius"], t["cantilever"]["tip_radius"],
           3 * attrs["tip_radius_rel_std"], "tip radius")
    # the curves reach the working depth on the default PDMS (55-75 nm), not just past the
    # cap (R cos^2 alpha ~ 38 nm; the former 1 V overshoot stopped at 42-45 nm): there the
    # geometry function the analysis uses is measured
    assert attrs["tip_max_indentation"] > 65e-9
    assert -1.0 <= attrs["tip_fit_correlation"] <= 1.0
    # the calibrated values are what the analysis gets
    used = calibrated_config(cfg, attrs)
    assert used["analysis"]["tip_radius"] == attrs["tip_radius"]
    assert used["calibration"]["z_sensor_nm_per_volt"] == attrs["z_sensor_nm_per_volt"]


def test_chain_correlations_follow_the_model(chain):
    """invols inherits the z scale's certificate (corr ~ 1 when that dominates); k goes as
    1/invols^2 (its covariance with invols is -2 var(invols))."""
    attrs, _, _ = chain
    b = budget(attrs)
    cov = b.covariance()
    q = {n: i for i, n in enumerate(b.quantities)}
    assert np.all(np.linalg.eigvalsh(cov) > -1e-15)
    zi, ii, ki = q["z_sensor"], q["invols"], q["spring_constant"]
    assert cov[zi, ii] == pytest.approx(attrs["z_sensor_rel_std"] ** 2, rel=1e-9)
    assert cov[ki, ii] == pytest.approx(-2 * cov[ii, ii], rel=1e-9)
    assert b.correlation()[zi, ii] > 0.99
    shares = b.shares("spring_constant")
    assert sum(shares.values()) == pytest.approx(1.0)
    assert shares["lever_model"] > 0.3  # the lever model's 2 % dominates k with a 10 s fit


def test_tip_fit_correlation_enters_the_chain():
    """The tip fit's radius and angle errors are correlated (they trade off along the curves):
    the chain carries the fit's covariance, so the geometry function's variance at a depth
    with d ln f = g_R d ln R + g_a d ln alpha is g^T C g, not the sum of the two variances."""
    fit = {"tip_radius_fit_rel_std": 0.03, "tip_half_angle_fit_rel_std": 0.04}
    attrs = {"source": "calibrated", "z_sensor_certificate_rel_std": 0.005,
             "invols_fit_rel_std": 0.001, "spring_constant_fit_rel_std": 0.004,
             "lever_model_rel_std": 0.02, **fit}
    q = budget(attrs).quantities
    r, a = q.index("tip_radius"), q.index("tip_half_angle")
    for rho in (-0.95, 0.0, 0.6):
        cov = budget({**attrs, "tip_fit_correlation": rho}).covariance()
        assert cov[r, r] == pytest.approx(0.03**2, rel=1e-12)
        assert cov[a, a] == pytest.approx(0.04**2, rel=1e-12)
        assert cov[r, a] == pytest.approx(rho * 0.03 * 0.04, abs=1e-15)
    g = np.array([1.2, 0.9])  # d ln f'(h) / d ln (R, alpha): both > 0, the fit trades them
    var = g @ budget({**attrs, "tip_fit_correlation": -0.95}).covariance()[
        np.ix_([r, a], [r, a])] @ g
    independent = (1.2 * 0.03) ** 2 + (0.9 * 0.04) ** 2
    assert var < 0.1 * independent  # ignoring the correlation would overstate it 10x


def test_optical_lever_factor_on_the_beam_lever():
    """k from the free beam lever's thermal noise read with the true static sensitivity:
    within 3 % of the true k with Butt & Jaschke's 0.817; with factor 1, 1/0.817 = 22 % high."""
    emu = parse_config({"variation": {"seed": 3}})
    t = truth(emu)
    assert emu["cantilever.model"] == "beam"
    results = {}
    with spmdaq.open("emu://", config=emu, clock="freerun") as dev:
        for factor in (BUTT_JASCHKE_OPTICAL_LEVER, 1.0):
            dev.reset(5)
            cfg, _ = parse_measure_config({"calibration": {
                "thermal_duration": 30.0, "thermal_correction": factor,
                "ai_filter_hz": dev.info.channel("ai", "deflection").filter_hz}})
            thermal, _ = _run(dev, thermal_step(cfg, t["cantilever"]["invols_nm_per_volt"]))
            results[factor] = thermal.spring_constant
    k = t["cantilever"]["spring_constant"]
    assert results[BUTT_JASCHKE_OPTICAL_LEVER] == pytest.approx(k, rel=0.03)
    assert results[1.0] / k - 1 == pytest.approx(1 / 0.817 - 1, abs=0.04)


def test_zsensor_numerics_on_two_synthetic_terraces():
    """Two hard-contact curves, d = b (v - v_i): the step in volts is v_lower - v_upper and
    the scale certified height / step; swapping the terraces is refused."""
    v = np.linspace(0.0, 3.0, 3000)
    b, v_up, v_lo = 0.6, 0.8, 1.8  # deflection V per sensor V; contact readings (V)
    rng = np.random.default_rng(0)
    d_up = b * np.clip(v - v_up, 0, None) + 1e-5 * rng.standard_normal(v.size)
    d_lo = b * np.clip(v - v_lo, 0, None) + 1e-5 * rng.standard_normal(v.size)
    fit = z_sensor_scale(v, d_lo, v, d_up, step_height=101e-9, step_height_std=0.5e-9)
    assert fit.step_volts == pytest.approx(1.0, rel=1e-4)
    assert fit.z_sensor_nm_per_volt == pytest.approx(101.0, rel=1e-4)
    assert fit.rel_std == pytest.approx(np.hypot(0.5 / 101, fit.fit_rel_std))
    with pytest.raises(ValueError, match="swapped"):
        z_sensor_scale(v, d_up, v, d_lo, step_height=101e-9, step_height_std=0.5e-9)


def _calibrate(*args: str, cwd) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "spmdaq", "calibrate", *args],
                          capture_output=True, text=True, cwd=cwd, timeout=600)


def test_calibrate_verb_json_record_truth_and_no_clobbering(tmp_path):
    cfg = tmp_path / "unit.toml"
    cfg.write_text(f"[variation]\nseed = {SEED}\nz_sensor_scale = 0.05\n")
    out = _calibrate("zsensor", "--config", str(cfg), "--out", "z.h5", "--json", "z.json",
                     cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    result = json.loads((tmp_path / "z.json").read_text())["result"]
    with open_record(tmp_path / "z.h5") as rec:
        assert rec.complete
        attrs = dict(rec["calibration"].attrs)
        t = rec.json("emulator_truth", "as_built")
    assert attrs["z_sensor_nm_per_volt"] == pytest.approx(result["z_sensor_nm_per_volt"])
    assert t == truth(parse_config({"variation": {"seed": SEED, "z_sensor_scale": 0.05}}))
    true = t["piezo"]["z_sensor_nm_per_volt"]
    _check(result["z_sensor_nm_per_volt"], 100.0, true, 3 * result["z_sensor_rel_std"],
           "z sensor (verb)")
    before = (tmp_path / "z.h5").read_bytes()
    again = _calibrate("zsensor", "--config", str(cfg), "--out", "z.h5", cwd=tmp_path)
    assert again.returncode != 0
    assert len(again.stderr.strip().splitlines()) == 1 and "--overwrite" in again.stderr
    assert (tmp_path / "z.h5").read_bytes() == before


def test_calibrate_verb_without_the_site_is_a_one_line_error(tmp_path):
    cfg = tmp_path / "nosite.toml"
    cfg.write_text('[calibration]\ntip_site = "no_such_site"\n')
    out = _calibrate("tip", "--config", str(cfg), "--out", "t.h5", cwd=tmp_path)
    assert out.returncode == 1
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "no reference elastomer 'no_such_site'" in lines[0]
    assert not (tmp_path / "t.h5").exists()
    bad = _calibrate("zsensor", "--config", str(cfg), "--seed", "-3", cwd=tmp_path)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1

"""The instrument as built (issue 20, item 1): nominal configuration, true values drawn from
[variation] reproducibly, the plant running the true values, captures bit-identical per seed
over every transport, and the calibration sites of the default stage."""

from __future__ import annotations

import subprocess
import sys
import tomllib

import numpy as np
import pytest

import spmdaq
from firmware_sim import parse_config, simulate
from firmware_sim.engine import Engine
from firmware_sim.sites import surface_at
from firmware_sim.variation import VARIED, as_built, truth


def test_default_bench_is_varied_and_seed_minus_one_is_nominal():
    cfg = parse_config()
    assert cfg["variation.seed"] >= 0
    assert (cfg["variation.tip_radius"], cfg["variation.spring_constant"],
            cfg["variation.z_sensor_scale"]) == (0.15, 0.10, 0.01)
    t = truth(cfg)
    assert t["cantilever"]["tip_radius"] != cfg["cantilever.tip_radius"]
    off = parse_config({"variation": {"seed": -1}})
    assert as_built(off) is off
    t_off = truth(off)
    assert t_off["cantilever"]["spring_constant"] == off["cantilever.spring_constant"]
    assert t_off["samples"]["step_standard"]["step_height"] == 100.0e-9
    assert t_off["samples"]["ref_elastomer"]["youngs_modulus"] == 2.5e6


def test_two_seeds_differ_same_seed_repeats_and_drawing_twice_is_a_no_op():
    a, b = (parse_config({"variation": {"seed": s}}) for s in (3, 4))
    assert truth(a) == truth(parse_config({"variation": {"seed": 3}}))
    assert truth(a) != truth(b)
    built = as_built(a)
    assert as_built(built) is built  # the as-built unit is not drawn again
    for name, key in VARIED.items():
        table, leaf = key.split(".")
        assert built[key] == truth(a)[table][leaf], name


def test_draws_have_the_configured_relative_widths():
    """Over 300 units the sample std of each factor matches its width (chi-square: the
    relative std of a sample std of n normal draws is 1/sqrt(2 (n - 1)) ~ 4 %; 4 sigma)."""
    n = 300
    cfg0 = parse_config({"variation": {"seed": -1}})
    factors: dict[str, list[float]] = {k: [] for k in ("tip_radius", "spring_constant",
                                                        "z_sensor_scale")}
    steps, moduli = [], []
    for seed in range(n):
        t = truth(parse_config({"variation": {"seed": seed}}))
        for name in factors:
            table, leaf = VARIED[name].split(".")
            factors[name].append(t[table][leaf] / cfg0[VARIED[name]])
        steps.append(t["samples"]["step_standard"]["step_height"])
        moduli.append(t["samples"]["ref_elastomer"]["youngs_modulus"])
    tol = 4 / np.sqrt(2 * (n - 1))
    for name, width in (("tip_radius", 0.15), ("spring_constant", 0.10),
                        ("z_sensor_scale", 0.01)):
        f = np.array(factors[name])
        assert np.std(f, ddof=1) == pytest.approx(width, rel=tol), name
        assert abs(np.mean(f) - 1) < 4 * width / np.sqrt(n), name
    # the certificates 100.0 +/- 0.5 nm and 2.5 MPa +/- 2 % are expanded (k = 2): the
    # standards scatter by half of that
    assert np.std(steps, ddof=1) == pytest.approx(0.25e-9, rel=tol)
    assert abs(np.mean(steps) - 100e-9) < 4 * 0.25e-9 / np.sqrt(n)
    assert np.std(np.array(moduli) / 2.5e6, ddof=1) == pytest.approx(0.01, rel=tol)
    # independent streams: the tip radius and k draws are uncorrelated
    r = np.corrcoef(factors["tip_radius"], factors["spring_constant"])[0, 1]
    assert abs(r) < 4 / np.sqrt(n)


def test_the_plant_reads_out_with_the_true_sensitivities():
    """On the hard sapphire, deflection = tip travel: the AI reads z / invols_true and the
    z sensor z / S_true (the truth table, not the nominal 85 nm/V and 100 nm/V)."""
    cfg = parse_config({"variation": {"seed": 7}, "noise": {"deflection_rms": 0.0,
                        "drift_rate_rms": 0.0, "z_sensor_rms": 0.0},
                        "cantilever": {"temperature": 0.0}})
    t = truth(cfg)
    ao = np.linspace(0.0, 2.0, 20000)
    sim = simulate(as_built(cfg), ao, site="sapphire")  # the unit the target runs
    sl = slice(5000, 20000)  # in contact, quasi-static ramp
    defl_slope = np.polyfit(sim.z_piezo[sl], sim.deflection[sl], 1)[0]  # V/m
    z_slope = np.polyfit(sim.z_piezo[sl], sim.z_sensor[sl], 1)[0]
    k, e = cfg["cantilever.spring_constant"], t["cantilever"]["spring_constant"]
    assert k != e
    # the hard contact takes a little of the travel: deflection = z k_c / (k_c + k)
    assert 1 / defl_slope == pytest.approx(t["cantilever"]["invols_nm_per_volt"] * 1e-9,
                                           rel=2e-3)
    assert 1 / z_slope == pytest.approx(t["piezo"]["z_sensor_nm_per_volt"] * 1e-9, rel=1e-3)
    assert abs(1 / z_slope / (cfg["piezo.z_sensor_nm_per_volt"] * 1e-9) - 1) > 2e-3


def test_engine_runs_the_as_built_unit_and_keeps_the_datasheet():
    cfg = parse_config({"variation": {"seed": 2}})
    eng = Engine(cfg, clock="freerun")
    assert eng.nominal_config is cfg
    assert eng.config["cantilever.tip_radius"] == truth(cfg)["cantilever"]["tip_radius"]
    assert eng.plant.config["cantilever.invols_nm_per_volt"] == truth(cfg)["cantilever"][
        "invols_nm_per_volt"]
    eng.reset(5)  # a power cycle is the same unit
    assert eng.config["cantilever.tip_radius"] == truth(cfg)["cantilever"]["tip_radius"]


def test_step_standard_has_two_terraces_and_the_stage_offers_the_calibration_sites():
    cfg = parse_config({"variation": {"seed": -1}})
    lo = surface_at(cfg, "step_standard", -1e-6, 0.0)
    hi = surface_at(cfg, "step_standard", 1e-6, 0.0)
    assert lo == ("step_standard", pytest.approx(0.5e-6))
    assert hi[1] - lo[1] == pytest.approx(100.0e-9)
    with spmdaq.open("emu://", config=cfg, clock="freerun") as dev:
        sites = dev.stage.sites()
    assert {"pdms", "sapphire", "step_standard", "ref_elastomer"} <= set(sites)


def _capture(url: str, ao: np.ndarray, **open_kw) -> np.ndarray:
    with spmdaq.open(url, **open_kw) as dev:
        dev.reset(11)
        cap = dev.acquire(ao, sample_rate=50e3, ai_channels=("deflection", "zsensor"))
        assert cap.complete and len(cap) == len(ao)
        return cap.codes


def test_same_variation_seed_gives_identical_captures_over_every_transport(emulated,
                                                                          tmp_path):
    rng = np.random.default_rng(3)
    ao = 0.3 + 0.05 * np.convolve(rng.standard_normal(20_000), np.ones(8) / 8, mode="same")
    path = tmp_path / "unit.toml"
    path.write_text("[variation]\nseed = 9\n")
    cfg = parse_config(tomllib.loads(path.read_text()))
    emu = _capture("emu://", ao, config=cfg, clock="freerun")
    with emulated("--tcp", "127.0.0.1:0", "--clock", "freerun", "--config", str(path)) as (
            url, _):
        tcp = _capture(url, ao)
    with emulated("--serial", "--clock", "freerun", "--config", str(path)) as (url, _):
        serial = _capture(url, ao)
    np.testing.assert_array_equal(emu, tcp)
    np.testing.assert_array_equal(emu, serial)
    other = _capture("emu://", ao, config=parse_config({"variation": {"seed": 10}}),
                     clock="freerun")
    assert not np.array_equal(emu, other)  # another unit, same noise seed


def test_print_truth_prints_the_drawn_values_as_toml(tmp_path):
    path = tmp_path / "unit.toml"
    path.write_text("[variation]\nseed = 4\n")
    out = subprocess.run([sys.executable, "-m", "spmdaq", "emulate", "--print-truth",
                          "--config", str(path)], capture_output=True, text=True, check=True)
    printed = tomllib.loads(out.stdout)
    assert printed == truth(parse_config({"variation": {"seed": 4}}))
    assert "# N/m" in out.stdout


def test_material_scale_scales_each_uncertified_site_once():
    """With variation.material_scale, each uncertified site's compliances divide by one
    factor s of its own (moduli multiply); certified standards keep their certificates."""
    scales, seeds = [], range(200)
    for seed in seeds:
        cfg = parse_config({"variation": {"seed": seed, "material_scale": 0.05}})
        t = truth(cfg)["samples"]
        s = t["pdms"]["material_scale"]
        np.testing.assert_allclose(np.array(t["pdms"]["Ji"]) * s, cfg["samples.pdms.Ji"],
                                   rtol=1e-12)
        assert t["pdms"]["J0"] * s == pytest.approx(cfg["samples.pdms.J0"], rel=1e-12)
        assert t["sapphire"]["youngs_modulus"] == pytest.approx(
            345e9 * t["sapphire"]["material_scale"], rel=1e-12)
        assert "material_scale" not in t["ref_elastomer"]
        built = as_built(cfg)
        assert built["samples.pdms.J0"] == t["pdms"]["J0"]
        scales.append(s)
    assert np.std(scales, ddof=1) == pytest.approx(0.05, rel=4 / np.sqrt(2 * 199))
    assert truth(parse_config())["samples"]["pdms"]["material_scale"] == 1.0  # default: off

"""Engine determinism and pacing: sample index is the only time base."""

from __future__ import annotations

import time

import numpy as np
import pytest

import firmware_sim as fs
from firmware_sim.plant import Plant
from firmware_sim.target import TargetError, TargetProcess


@pytest.fixture(scope="module")
def config():
    return fs.load_config()


def drive(n=20_000, seed=5):
    rng = np.random.default_rng(seed)
    return 1.2 + 0.05 * np.convolve(rng.standard_normal(n), np.ones(5) / 5, mode="same")


def test_block_size_does_not_change_a_capture(config):
    ao = drive()
    a = fs.simulate(config, ao, site="pdms")
    b = fs.simulate(config.replace(**{"engine.block_size": 37}), ao, site="pdms")
    np.testing.assert_array_equal(a.ai_codes, b.ai_codes)
    np.testing.assert_array_equal(a.force, b.force)


def test_seed_changes_noise_only(config):
    ao = drive()
    a = fs.simulate(config, ao, site="pdms", seed=1)
    b = fs.simulate(config, ao, site="pdms", seed=2)
    assert not np.array_equal(a.ai_codes, b.ai_codes)
    np.testing.assert_allclose(a.deflection[100:], b.deflection[100:], atol=2e-3)  # 0.17 nm


def test_compiled_kernel_equals_its_pure_python_form(config):
    from firmware_sim.plant import kernel as K

    ao = drive(3000)
    plants = [Plant(config, site="pdms", stage_z=-config["samples.pdms.surface_height"])
              for _ in range(2)]
    compiled = plants[0].run(ao)
    original = K.step_block
    try:
        K.step_block = original.py_func
        pure = plants[1].run(ao)
    finally:
        K.step_block = original
    np.testing.assert_array_equal(compiled.ai_codes, pure.ai_codes)
    np.testing.assert_array_equal(compiled.indentation, pure.indentation)


def approach_and_run(clock, config, ao):
    with TargetProcess(config, clock=clock) as target:
        approach = target.call("move_stage_z", -1.9e-6, stop_deflection=5e-9)
        assert approach["stage_stop"] >= 0
        run = target.run_finite(ao)
        return approach, run


def test_freerun_and_realtime_give_identical_captures(config):
    ao = drive(25_000)
    a_free, r_free = approach_and_run("freerun", config, ao)
    t = time.perf_counter()
    a_rt, r_rt = approach_and_run("realtime", config, ao)
    wall = time.perf_counter() - t
    np.testing.assert_array_equal(a_free["ai_codes"], a_rt["ai_codes"])
    np.testing.assert_array_equal(r_free["ai_codes"], r_rt["ai_codes"])
    assert r_free["sample_counter"] == r_rt["sample_counter"]
    # realtime is paced: it cannot be faster than the sample time it stepped
    stepped = r_rt["sample_counter"] / config["daq.sample_rate"]
    lead = config["engine.max_lead_blocks"] * config["engine.block_size"] / 50e3
    assert wall > stepped - 2 * lead


def test_realtime_holds_50ksps(config):
    with TargetProcess(config, clock="realtime") as target:
        target.call("hold", 1000)  # compile outside the timed run
        t = time.perf_counter()
        out = target.call("hold", 100_000)  # 2 s of sample time
        wall = time.perf_counter() - t
    timing = out["timing"]
    assert timing["overruns"] == 0
    assert timing["blocks"] == 100_000 // config["engine.block_size"]
    assert timing["tet_max"] < timing["block_period"]
    # the last block may start max_lead_blocks periods before its own period
    lead = config["engine.max_lead_blocks"]
    earliest_end = (timing["blocks"] - 1 - lead) * timing["block_period"]
    assert wall >= earliest_end


def test_target_errors_surface_in_the_caller(config):
    with TargetProcess(config, clock="freerun") as target:
        with pytest.raises(TargetError, match="unknown site"):
            target.call("move_to_site", "granite")
        assert target.call("status")["site"] == "pdms"  # and it keeps serving

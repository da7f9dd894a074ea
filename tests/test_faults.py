"""Injected target faults: the caller gets a typed error in time, nothing recorded is lost."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import SEED_IDEAL_TOML

import spmdaq
from spmdaq.driver.stage import StageFault
from spmdaq.protocol import ProtocolError
from spmdaq.record import open_record


def config(tmp_path, text: str):
    path = tmp_path / "faults.toml"
    path.write_text(text)
    return str(path)


def ramp_run(dev, n=200_000):
    ao = 0.2 * np.sin(np.arange(n) * 2 * np.pi / 5000)
    task = dev.task(sample_rate=50e3, n_samples=n)
    task.write(ao)
    task.start()
    return task


def test_target_dying_mid_measurement_leaves_an_incomplete_record(tmp_path):
    # dies in MIIC's probe on PDMS (on the seed's idealisation, the bench this plumbing needs
    # and ~10x cheaper to step: the probe runs from sample 1.67e6 to 2.57e6, after the
    # calibration and the PDMS approach; tests/test_resume.py dies on the default bench)
    cfg = config(tmp_path, "[faults]\ndie_at_sample = 2000000\n" + SEED_IDEAL_TOML)
    out = tmp_path / "run.h5"
    proc = subprocess.run([sys.executable, "-m", "spmdaq", "measure", "--config", cfg,
                           "--out", str(out), "--json", str(tmp_path / "out.json")],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 1
    assert "emulated target died" in proc.stderr and "incomplete" in proc.stderr
    assert "TargetLost" not in proc.stderr  # the error in words, not a class name
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "out.json").exists()
    rec = open_record(out)
    assert not rec.complete and rec.error and "emulated target died" in rec.error
    assert "calibration" in rec.steps and "approach_pdms" in rec.steps
    # every step the log lists is fully readable
    thermal = rec["calibration/thermal"]
    assert len(thermal["deflection"]) == 30 * 50_000
    curve = rec["approach/pdms/force_curve"]
    assert len(curve["z"]) == len(curve["deflection"]) > 0


def test_stall_gives_a_timeout_and_the_target_serves_again(emulated, tmp_path):
    cfg = config(tmp_path, "[faults]\nstall_at_sample = 20000\nstall_seconds = 12.0\n")
    with emulated("--tcp", "127.0.0.1:0", "--clock", "freerun", "--config", cfg) as (url, _):
        dev = spmdaq.open(url)
        try:
            task = ramp_run(dev)
            t = time.monotonic()
            with pytest.raises(spmdaq.TargetTimeout):
                task.wait(timeout=60)
            assert time.monotonic() - t < 11  # the 5 s request timeout, not the 12 s stall
        finally:
            dev.close()
        time.sleep(7)
        with spmdaq.open(url) as dev2:  # a reconnect re-arms cleanly
            dev2.reset(1)
            cap = dev2.acquire(np.zeros(5000), sample_rate=50e3)
            assert cap.complete and cap.first_counter == 0


def test_disconnect_gives_target_lost_and_a_reconnect_works(emulated, tmp_path):
    cfg = config(tmp_path, "[faults]\ndisconnect_at_sample = 30000\n")
    with emulated("--tcp", "127.0.0.1:0", "--clock", "freerun", "--config", cfg) as (url, _):
        dev = spmdaq.open(url)
        try:
            task = ramp_run(dev)
            with pytest.raises(spmdaq.TargetLost):
                task.wait(timeout=60)
        finally:
            dev.close()
        with spmdaq.open(url) as dev2:  # reconnect while the run goes on
            st = dev2.status()
            while st.state.name == "RUNNING":
                time.sleep(0.05)
                st = dev2.status()
            assert st.samples_captured == 200_000  # the run itself went on to its end
            dev2.reset(2)
            assert dev2.acquire(np.zeros(3000), sample_rate=50e3).complete


def reference_capture(seed: int) -> np.ndarray:
    with spmdaq.open("emu://") as dev:
        dev.reset(seed)
        return dev.acquire(0.1 * np.sin(np.arange(40_000) / 50), sample_rate=50e3).codes


@pytest.mark.parametrize("fault", ["corrupt_rate = 2e-5", "drop_rate = 2e-5"])
def test_damaged_bytes_never_give_wrong_data(emulated, tmp_path, fault):
    reference = reference_capture(5)
    cfg = config(tmp_path, f"[faults]\n{fault}\n")
    outcomes = []
    with emulated("--tcp", "127.0.0.1:0", "--clock", "freerun", "--config", cfg) as (url, _):
        for _ in range(4):
            try:
                with spmdaq.open(url) as dev:
                    dev.reset(5)
                    cap = dev.acquire(0.1 * np.sin(np.arange(40_000) / 50), sample_rate=50e3)
                np.testing.assert_array_equal(cap.codes, reference)  # CRC: right or nothing
                outcomes.append("ok")
            except (spmdaq.TargetTimeout, ProtocolError, spmdaq.SampleGapError) as exc:
                outcomes.append(type(exc).__name__)
    assert len(outcomes) == 4
    assert any(o != "ok" for o in outcomes) or fault.startswith("drop")


def test_stage_fault_is_typed_and_clears(tmp_path):
    from firmware_sim import parse_config

    emu = parse_config({"faults": {"stage_fault_at_motion": 1}})
    with spmdaq.open("emu://", config=emu) as dev:
        with pytest.raises(StageFault) as err:
            dev.stage.approach(0.12, max_travel=25e-6, timeout=30)
        assert err.value.code == 0x20 and err.value.latched
        with pytest.raises(StageFault):
            dev.stage.move_to("sapphire", timeout=10)  # latched until cleared
        dev.stage.clear_fault()
        assert dev.stage.approach(0.12, max_travel=25e-6, timeout=30)


def test_fault_config_is_checked():
    from firmware_sim import ConfigError, parse_config

    with pytest.raises(ConfigError, match="faults.corrupt_rate"):
        parse_config({"faults": {"corrupt_rate": 1.5}})
    json.dumps(dict(parse_config({})))  # the config stays plain data

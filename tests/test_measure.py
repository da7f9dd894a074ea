"""`spmdaq measure` end to end on the embedded emulator: MIIC, calibration, analysis."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from spmdaq.record import open_record


def run_measure(tmp_path, config_text: str = "", *args: str) -> dict:
    cfg = tmp_path / "plant.toml"
    cfg.write_text(config_text)
    out = tmp_path / "out.json"
    proc = subprocess.run([sys.executable, "-m", "spmdaq", "measure", "--config", str(cfg),
                           "--out", str(tmp_path / "run.h5"), "--json", str(out), *args],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(out.read_text())


def unit_truth(result: dict) -> dict:
    """The as-built unit's true values the run record keeps (firmware_sim.variation.truth;
    the host never read them)."""
    with open_record(result["record"]) as rec:
        return rec.json("emulator_truth", "as_built")


def true_pdms(result: dict, tau: list) -> tuple[float, list]:
    """(J0, Ji) of this unit's PDMS (its batch's material scale applied), 1/Pa."""
    pdms = unit_truth(result)["samples"]["pdms"]
    assert len(pdms["Ji"]) == len(tau)
    return pdms["J0"], pdms["Ji"]


def creep(j0, ji, tau, t):
    return j0 + (np.asarray(ji) * np.exp(-np.asarray(t)[:, None] / np.asarray(tau))).sum(1)


def check_material(result: dict, j0: float, ji: list, tau: list, tol: float) -> None:
    t = np.array(result["creep"]["t"])
    assert t[0] == pytest.approx(1 / 4500) and t[-1] == pytest.approx(6.0)
    err = np.abs(np.array(result["creep"]["J"]) / creep(j0, ji, tau, t) - 1)
    assert err.max() < tol, f"creep compliance off by {err.max():.2%}"
    assert result["moduli"]["instantaneous"] == pytest.approx(1 / (j0 + sum(ji)), rel=tol)
    assert result["moduli"]["relaxed"] == pytest.approx(1 / j0, rel=tol)


@pytest.mark.xfail(strict=True, reason=(
    "issue 21 (open): on the as-built default bench of issue 20 (beam lever, sphero-cone, "
    "receding contact, JKR-DMT, creep, drift, a drawn unit) MIIC ends at its iteration limit, "
    "levelled off at 1.4-1.7x its noise floor (measured 2026-12-25: 1.47 % against a 1.02 % "
    "floor; J(t) itself 1.8 % off, within the 3 %); strict: this fails the suite once the "
    "chain meets the seed again"))
def test_default_measurement_meets_the_seed(tmp_path):
    r = run_measure(tmp_path)
    miic = r["miic"]
    errors = miic["rms_error"]
    # the twin's thermal force in contact puts MIIC's noise floor (~1.1 %) above its 1 % target:
    # it must stop there (verdict noise_floor), within 1.5x the floor, not iterate past it
    floor = miic["noise_floor"]
    assert 0.002 < floor < 0.03
    assert miic["verdict"] in ("converged", "noise_floor"), miic["verdict"]
    assert errors[-1] <= max(0.01, 1.5 * floor) and miic["iterations"] <= 11
    if miic["verdict"] == "noise_floor":
        assert floor > 0.01
    assert min(errors[:6]) <= 0.04  # 4 % within 5 iterations (trials u_0..u_5)
    assert len(miic["rms_error_full_band"]) == len(miic["max_error"]) == len(errors)
    t = unit_truth(r)["cantilever"]  # the as-built unit, not the datasheet's 0.065, 85
    assert r["calibration"]["spring_constant"] == pytest.approx(t["spring_constant"], rel=0.05)
    assert r["calibration"]["invols_nm_per_volt"] == pytest.approx(t["invols_nm_per_volt"],
                                                                   rel=0.02)
    tau = [25.28e-3, 2.90e-3, 0.47e-3, 0.05e-3]
    check_material(r, *true_pdms(r, tau), tau, 0.03)
    assert r["band_hz"] == [1.0, 4500.0]
    rec = open_record(r["record"])
    assert rec.complete
    assert "capture_pdms" in rec.steps and "capture_sapphire" in rec.steps
    cap = rec["capture/pdms"]
    assert len(cap["deflection"]) == len(rec["capture/sapphire"]["deflection"])
    # offline re-analysis of the stored record gives the same answer
    again = tmp_path / "again.json"
    proc = subprocess.run([sys.executable, "-m", "spmdaq", "analyze", r["record"], "--json",
                           str(again)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "J0" in proc.stdout and "instantaneous modulus" in proc.stdout
    offline = json.loads(again.read_text())
    for key in ("J0", "Ji", "tau_i"):
        np.testing.assert_allclose(offline["prony"][key], r["prony"][key], rtol=1e-9)


OTHER = """
[piezo]
resonance_hz = 2600.0
damping_ratio = 0.05
hysteresis_width = 0.15
[samples.pdms]
J0 = 5.0e-6
Ji = [-1.5e-6, -2.0e-6]
tau_i = [10.0e-3, 0.3e-3]
[excitation]
duration = 2.0
"""


def test_other_scanner_and_material(tmp_path):
    r = run_measure(tmp_path, OTHER, "--seed", "4")
    assert r["miic"]["converged"] and r["miic"]["rms_error"][-1] <= 0.01
    check_material(r, *true_pdms(r, [10.0e-3, 0.3e-3]), [10.0e-3, 0.3e-3], 0.03)


def test_three_times_the_sensor_noise(tmp_path):
    r = run_measure(tmp_path, "[noise]\ndeflection_rms = 6e-11\n", "--seed", "2")
    assert r["miic"]["rms_error"][-1] <= 0.02
    tau = [25.28e-3, 2.90e-3, 0.47e-3, 0.05e-3]
    check_material(r, *true_pdms(r, tau), tau, 0.08)

"""`spmdaq measure --resume run.h5` continues a run interrupted between steps."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
from conftest import SEED_IDEAL_TOML

from spmdaq.record import open_record

SEED_TABLE = (9.11e-6, [-2.08e-6, -1.53e-6, -1.51e-6, -2.37e-6],
              [25.28e-3, 2.90e-3, 0.47e-3, 0.05e-3])


def measure(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "spmdaq", "measure", *args],
                          capture_output=True, text=True, timeout=600)


def check_result(out: dict) -> None:
    j0, ji, tau = SEED_TABLE
    t = np.array(out["creep"]["t"])
    truth = j0 + (np.array(ji) * np.exp(-t[:, None] / np.array(tau))).sum(1)
    assert np.max(np.abs(np.array(out["creep"]["J"]) / truth - 1)) < 0.03
    assert out["moduli"]["relaxed"] == pytest.approx(1 / j0, rel=0.03)


# sample counters (the target's, `timing/first_counter`) with MIIC held to 2 trials
# (max_iterations = 1, below) on a nominal unit (variation off):
# - the default bench with the full calibration chain: the PDMS capture starts at 4.61e6, the
#   sapphire capture at 5.59e6 (it ends near 6.5e6). Dying there, in the sapphire capture,
#   the resume has the whole chain's calibrations to carry over.
# - the seed's idealisation (firmware_sim/configs/seed_ideal.toml: quasi-static lever, no
#   creep, drift or adhesion, k and invols calibrated only; its plant ~10x faster): MIIC's
#   trials at 2.57e6 and 3.47e6, the PDMS capture at 4.38e6. Dying in the second trial, the
#   redone PDMS approach is followed at once by the capture; this case checks the resume,
#   not the twin, so it runs on the cheap bench (the analysis does not yet follow the
#   realistic piezo's log creep after such a re-approach, issue 21).
BENCHES = {"default": "[variation]\nseed = -1\n", "seed_ideal": SEED_IDEAL_TOML}


@pytest.mark.parametrize(("die_at", "redone", "bench"),
                         [(5_900_000, "approach_sapphire_2", "default"),
                          (4_250_000, "approach_pdms_2", "seed_ideal")])
def test_resume_after_the_target_died(tmp_path, die_at, redone, bench):
    cfg = tmp_path / "faults.toml"
    cfg.write_text(f"[faults]\ndie_at_sample = {die_at}\n[miic]\nmax_iterations = 1\n"
                   + BENCHES[bench])
    rec = tmp_path / "run.h5"
    first = measure("--config", str(cfg), "--out", str(rec))
    assert first.returncode == 1, first.stderr[-2000:]
    before = open_record(rec)
    assert not before.complete
    done_before = before.steps
    cal = dict(before["calibration"].attrs)
    arrays_before = {g: before[g] for g in before.groups() if g.startswith("miic/iteration")}

    second = measure("--resume", str(rec), "--json", str(tmp_path / "out.json"))
    assert second.returncode == 0, second.stderr[-3000:]
    after = open_record(rec)
    assert after.complete
    assert after.steps[:len(done_before)] == done_before  # nothing recorded was redone
    assert redone in after.steps
    for group, data in arrays_before.items():  # nor changed
        np.testing.assert_array_equal(after[group]["drive"], data["drive"])
    out = json.loads((tmp_path / "out.json").read_text())
    check_result(out)
    if redone == "approach_pdms_2":  # died while learning: the resumed learner goes on from
        # the recorded trials (replayed), so its next trial improves on them as the
        # interrupted session's would have (MIIC's first update takes ~20 % to ~2 %)
        errors = out["miic"]["rms_error"]
        assert len(errors) == 2 and errors[1] < 0.25 * errors[0]
    # the thermal fit's resonance and Q travel through the resume (issue 10)
    assert out["calibration"]["resonance_hz"] == pytest.approx(float(cal["resonance_hz"]))
    assert out["calibration"]["quality_factor"] == pytest.approx(float(cal["quality_factor"]))
    assert out["calibration"]["resonance_hz"] == pytest.approx(10e3, rel=0.03)


def test_resume_refuses_a_complete_record(two_measures, tmp_path):
    # the complete record of a short `spmdaq measure` run (conftest's SHORT, shared with
    # tests/test_cli_errors.py): a copy, as a refused resume must not change it either
    root, _ = two_measures
    rec = tmp_path / "run.h5"
    shutil.copy(root / "run.h5", rec)
    with open_record(rec) as before:
        assert before.complete
    raw = rec.read_bytes()
    again = measure("--resume", str(rec))
    assert again.returncode == 1 and "complete run record" in again.stderr
    assert rec.read_bytes() == raw

"""Run record (spmdaq.record): round trip, refusals, atomic commits under SIGKILL, full disk."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from spmdaq.record.store import (
    FORMAT_NAME,
    RESERVE_BASE,
    RecordError,
    RecordExistsError,
    RunRecord,
    open_record,
)

REPO = Path(__file__).resolve().parents[1]
CONFIG = {"measure": {"sample_rate": 50e3, "normal_load": 10e-9, "seed": 7},
          "excitation": {"cutoff_hz": 4500.0, "copies": 3, "duration": 6.0},
          "sites": ["pdms", "sapphire"], "miic": {"max_iterations": 12}}
TOML = '[measure]\nsample_rate = 50e3\nnormal_load = 10e-9\nseed = 7\n'
SEEDS = {"measure": 7, "probe": 8, "entropy": 2**100 + 3}
DEVICE = {"serial": "EMU-0001", "firmware": "1.2.3", "latency_samples": 3,
          "limits": {"ao_min_v": -10.0, "ao_max_v": 10.0}}


def make(path: Path, **kw) -> RunRecord:
    return RunRecord.create(path, config=CONFIG, seeds=SEEDS, device=DEVICE,
                            software_version="0.1.0", **kw)


def tmp_leftovers(path: Path) -> list[str]:
    return [p.name for p in path.parent.iterdir() if p.name.startswith(f".{path.name}.")]


def run_python(code: str, *args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True,
                          env=env, timeout=timeout)


# ------------------------------------------------------------------------ round trip


def test_round_trip_of_every_kind_of_field(tmp_path):
    path = tmp_path / "run.h5"
    rng = np.random.default_rng(1)
    drive = rng.standard_normal(60_000)  # 480 kB: chunked + compressed
    codes = rng.integers(-32768, 32767, size=(1000, 2), dtype=np.int16)
    compliance = (rng.standard_normal(50) + 1j * rng.standard_normal(50)) * 1e-6
    mask = rng.random(100) > 0.5
    labels = np.array(["pdms", "sapphire", "é"])
    with make(path, config_toml=TOML) as rec:
        rec.write_arrays("miic/iteration_000", {"drive": drive, "codes": codes},
                         {"rms_error": 0.125, "verdict": "continue", "updated_bins": 27001,
                          "converged": False, "bins": [1, 2, 3], "names": ("a", "b")},
                         units={"drive": "V", "codes": "counts"},
                         dataset_attrs={"drive": {"sample_rate": 50e3}})
        rec.complete_step("miic_000", {"rms_error": 0.125, "alpha": np.float64(0.5)})
        with rec.transaction():
            rec.write_arrays("analysis", {"compliance": compliance, "mask": mask,
                                          "labels": labels, "scalar": np.float64(2.5),
                                          "empty": np.zeros(0)},
                             units={"compliance": "1/Pa"})
            rec.write_json("analysis", "prony", {"J0": 9.11e-6, "Ji": np.array([-2.08e-6]),
                                                 "tau": [0.02528], "r2": float("nan")})
            rec.write_attrs("analysis", {"method": "lee-radok"})
            rec.complete_step("analysis")
        rec.finalize()

    r = open_record(path)
    assert r.complete and r.status == "complete" and r.error is None
    assert r.config == CONFIG and r.config_toml == TOML
    assert r.seeds == SEEDS
    assert r.device == DEVICE
    assert r.software_version == "0.1.0"
    assert r.created.tzinfo is not None and r.created <= r.finalized <= r.updated
    assert r.steps == ["miic_000", "analysis"]
    log = r.step_log
    assert log[0]["info"] == {"rms_error": 0.125, "alpha": 0.5}
    assert log[0]["groups"] == ["miic/iteration_000"] and log[1]["groups"] == ["analysis"]
    assert log[0]["time"].endswith("Z")

    it = r["miic/iteration_000"]
    np.testing.assert_array_equal(it["drive"], drive)
    np.testing.assert_array_equal(it["codes"], codes)
    assert it["codes"].dtype == np.int16
    assert it.units == {"drive": "V", "codes": "counts"}
    assert it.dataset_attrs["drive"]["sample_rate"] == 50e3
    assert it.attrs["rms_error"] == 0.125 and it.attrs["verdict"] == "continue"
    assert it.attrs["updated_bins"] == 27001 and it.attrs["converged"] is False
    np.testing.assert_array_equal(it.attrs["bins"], [1, 2, 3])
    assert list(it.attrs["names"]) == ["a", "b"]

    an = r["analysis"]
    np.testing.assert_array_equal(an["compliance"], compliance)
    np.testing.assert_array_equal(an["mask"], mask)
    np.testing.assert_array_equal(an["labels"], labels)
    assert an["scalar"] == 2.5 and an["empty"].shape == (0,)
    assert an.units == {"compliance": "1/Pa"} and an.attrs == {"method": "lee-radok"}
    prony = r.json("analysis", "prony")
    assert prony["J0"] == 9.11e-6 and prony["Ji"] == [-2.08e-6] and np.isnan(prony["r2"])
    assert an.json["prony"]["tau"] == [0.02528]

    assert r.groups("miic/") == ["miic/iteration_000"]
    assert {"analysis", "config", "steps", "miic"} <= set(r.groups())
    with pytest.raises(KeyError):
        r["capture/pdms"]
    with h5py.File(path, "r") as f:  # storage choices
        big, small = f["miic/iteration_000/drive"], f["analysis/compliance"]
        assert big.compression == "gzip" and big.shuffle and big.fletcher32 and big.chunks
        assert small.compression is None and small.chunks is None
        assert f.attrs["format"] == FORMAT_NAME
    assert tmp_leftovers(path) == []


def test_reader_is_read_only_and_works_as_context_manager(tmp_path):
    path = tmp_path / "run.h5"
    rec = make(path)
    rec.write_arrays("capture/pdms", {"ao": np.arange(10.0)}, units={"ao": "V"})
    rec.complete_step("capture_pdms")
    rec.close()
    before = path.read_bytes()
    with open_record(path) as r:
        assert not r.complete and r.status == "incomplete"
        np.testing.assert_array_equal(r["capture/pdms"]["ao"], np.arange(10.0))
        assert "capture/pdms" in r and "capture/sapphire" not in r
    r = open_record(path)
    r.steps, r.config, r["capture/pdms"]  # noqa: B018 - each access opens and closes
    assert path.read_bytes() == before
    assert path.stat().st_size < RESERVE_BASE  # HDF5 gave the unused reservation back
    with pytest.raises(RecordError, match="closed"):
        rec.write_attrs("capture/pdms", {"x": 1})


def test_group_attributes_alone_match_the_full_read(tmp_path):
    path = tmp_path / "run.h5"
    rec = make(path)
    rec.write_arrays("calibration/thermal", {"deflection": np.arange(50_000.0)},
                     units={"deflection": "V"})
    rec.write_attrs("calibration/thermal", {"resonance_hz": 9876.5, "quality_factor": 19.5,
                                            "model": "beam"})
    rec.complete_step("thermal")
    rec.close()
    with open_record(path) as r:
        full = r["calibration/thermal"]
        assert r.attrs("calibration/thermal") == full.attrs
        assert r.attrs("calibration/thermal")["resonance_hz"] == 9876.5
        assert "deflection" in full
        with pytest.raises(KeyError, match="calibration/tip"):
            r.attrs("calibration/tip")
        with pytest.raises(KeyError):
            r.attrs("calibration/thermal/deflection")  # a dataset, not a group


def test_doc_example_reads_a_record_with_plain_h5py(tmp_path):
    path = tmp_path / "run.h5"
    with make(path) as rec:
        rec.write_arrays("miic/iteration_000", {"drive": np.ones(5), "response": np.zeros(5)},
                         units={"drive": "V", "response": "m"})
        rec.complete_step("miic_000")
    doc = (REPO / "docs" / "record-format.md").read_text()
    block = re.search(r"<!-- example -->\s*```python\n(.*?)```", doc, re.S)
    assert block, "docs/record-format.md lost its plain-h5py example"
    code = block.group(1).replace('"run.h5"', repr(str(path)))
    out = run_python(code)
    assert out.returncode == 0, out.stderr
    assert "incomplete" in out.stdout and "miic_000" in out.stdout and "V" in out.stdout


# ------------------------------------------------------------------------ refusals, errors


def test_refuses_to_overwrite_unless_asked(tmp_path):
    path = tmp_path / "run.h5"
    rec = make(path)
    rec.complete_step("calibration")
    rec.close()
    with pytest.raises(RecordExistsError, match="already exists"):
        make(path)
    with pytest.raises(FileExistsError):
        make(path)
    assert open_record(path).steps == ["calibration"]
    make(path, overwrite=True).close()
    assert open_record(path).steps == []
    assert tmp_leftovers(path) == []


def test_invalid_writes_are_refused_before_touching_the_file(tmp_path):
    path = tmp_path / "run.h5"
    rec = make(path)
    rec.write_arrays("calibration/thermal", {"psd": np.ones(4)}, units={"psd": "m^2/Hz"})
    rec.complete_step("calibration")
    before = path.read_bytes()
    with pytest.raises(RecordError, match="belongs to the completed step 'calibration'"):
        rec.write_arrays("calibration/thermal", {"psd": np.zeros(4)})
    with pytest.raises(RecordError, match="already complete"):
        rec.complete_step("calibration")
    with pytest.raises(RecordError, match="reserved"):
        rec.write_attrs("steps", {"x": 1})
    with pytest.raises(RecordError, match="invalid group"):
        rec.write_arrays("/abs", {"x": np.ones(2)})
    with pytest.raises(RecordError, match="not among the arrays"):
        rec.write_arrays("capture/pdms", {"ao": np.ones(2)}, units={"a0": "V"})
    with pytest.raises(RecordError, match="unsupported type"):
        rec.write_attrs("capture/pdms", {"x": {"nested": 1}})
    with pytest.raises(RecordError, match="unsupported dtype"):
        rec.write_arrays("capture/pdms", {"x": np.array([object()])})
    with pytest.raises(RecordError, match="not JSON serialisable"):
        rec.write_json("analysis", "fit", {"c": 1j})
    assert path.read_bytes() == before
    with pytest.raises(RecordError, match="not a spmdaq run record"):
        with h5py.File(tmp_path / "other.h5", "w") as f:
            f["x"] = 1
        open_record(tmp_path / "other.h5")


def test_unclaimed_group_of_an_interrupted_step_is_rewritten(tmp_path):
    path = tmp_path / "run.h5"
    rec = make(path)
    rec.write_arrays("miic/iteration_001", {"drive": np.ones(3)})  # step never completed
    rec.close()
    rec = RunRecord.resume(path)
    rec.write_arrays("miic/iteration_001", {"drive": np.full(3, 2.0)})
    rec.complete_step("miic_001")
    rec.finalize()
    np.testing.assert_array_equal(open_record(path)["miic/iteration_001"]["drive"], [2, 2, 2])


def test_failed_transaction_leaves_the_file_unchanged(tmp_path):
    path = tmp_path / "run.h5"
    rec = make(path)
    rec.complete_step("calibration")
    before = path.read_bytes()
    with pytest.raises(ZeroDivisionError):
        with rec.transaction():
            rec.write_arrays("capture/pdms", {"ao": np.ones(100)})
            rec.complete_step("capture_pdms")
            1 / 0  # noqa: B018
    assert path.read_bytes() == before
    assert rec.steps == ["calibration"]
    rec.complete_step("capture_pdms")  # the in-memory state was rolled back as well
    assert open_record(path).steps == ["calibration", "capture_pdms"]
    assert tmp_leftovers(path) == []


def test_exception_in_context_marks_incomplete_and_keeps_the_error(tmp_path):
    path = tmp_path / "run.h5"
    with pytest.raises(RuntimeError, match="target lost"):
        with make(path) as rec:
            rec.write_arrays("calibration/thermal", {"deflection": np.ones(8)})
            rec.complete_step("calibration")
            raise RuntimeError("target lost during MIIC iteration 3")
    r = open_record(path)
    assert not r.complete and r.status == "incomplete"
    assert r.error == "RuntimeError: target lost during MIIC iteration 3"
    assert r.steps == ["calibration"]
    np.testing.assert_array_equal(r["calibration/thermal"]["deflection"], np.ones(8))
    assert rec.closed


def test_resume_appends_then_finalizes_and_refuses_a_complete_record(tmp_path):
    path = tmp_path / "run.h5"
    with pytest.raises(KeyboardInterrupt):
        with make(path) as rec:
            rec.write_arrays("calibration", {}, {"spring_constant": 0.065})
            rec.complete_step("calibration", {"spring_constant": 0.065})
            raise KeyboardInterrupt
    assert open_record(path).error == "KeyboardInterrupt"
    stale = path.with_name(f".{path.name}.999999999.deadbeef.tmp")  # a killed writer's copy
    stale.write_bytes(b"partial")
    rec = RunRecord.resume(path, software_version="0.2.0")
    assert rec.steps == ["calibration"] and not stale.exists()
    with pytest.raises(RecordError, match="completed step"):
        rec.write_attrs("calibration", {"spring_constant": 1.0})
    rec.write_arrays("approach/pdms/force_curve", {"z": np.linspace(0, 1e-6, 5)},
                     units={"z": "m"})
    rec.complete_step("approach_pdms")
    rec.finalize()
    r = open_record(path)
    assert r.complete and r.error is None
    assert r.steps == ["calibration", "approach_pdms"]
    assert r.step_log[0]["info"] == {"spring_constant": 0.065}
    sessions = r.sessions
    assert [s["mode"] for s in sessions] == ["create", "resume"]
    assert sessions[1]["software_version"] == "0.2.0"
    assert sessions[1]["resumed_after"]["error"] == "KeyboardInterrupt"
    assert r.software_version == "0.1.0"  # the version that created the run
    with pytest.raises(RecordError, match="is complete"):
        RunRecord.resume(path)


# ------------------------------------------------------------------------ SIGKILL

WRITER = textwrap.dedent("""
    import sys, numpy as np
    from spmdaq.record import RunRecord
    path = sys.argv[1]
    rec = RunRecord.create(path, config={"n": 1}, seeds={"s": 1}, device={},
                           software_version="test")
    print("ready", flush=True)
    for i in range(100_000):
        rng = np.random.default_rng(i)
        drive = rng.standard_normal(20_000)
        response = np.round(drive * 1000).astype(np.int16)
        group = f"miic/iteration_{i:03d}"
        if i % 2:
            rec.write_arrays(group, {"drive": drive, "response": response},
                             {"i": i}, units={"drive": "V", "response": "m"})
            rec.complete_step(f"miic_{i:03d}", {"i": i})
        else:
            with rec.transaction():
                rec.write_arrays(group, {"drive": drive, "response": response},
                                 {"i": i}, units={"drive": "V", "response": "m"})
                rec.write_json(group, "metrics", {"i": i, "sum": float(drive.sum())})
                rec.complete_step(f"miic_{i:03d}", {"i": i})
""")


def check_killed_record(path: Path) -> int:
    r = open_record(path)
    assert not r.complete and r.status == "incomplete"
    log = r.step_log
    assert [e["name"] for e in log] == [f"miic_{i:03d}" for i in range(len(log))]
    with r:
        for i, entry in enumerate(log):
            assert entry["groups"] == [f"miic/iteration_{i:03d}"]
            g = r[entry["groups"][0]]
            drive = np.random.default_rng(i).standard_normal(20_000)
            np.testing.assert_array_equal(g["drive"], drive)
            np.testing.assert_array_equal(g["response"], np.round(drive * 1000))
            assert g.attrs["i"] == i and g.units == {"drive": "V", "response": "m"}
            if i % 2 == 0:
                assert g.json["metrics"] == {"i": i, "sum": float(drive.sum())}
    with h5py.File(path, "r") as f:  # plain h5py opens it as well
        assert f.attrs["status"] == "incomplete"
    return len(log)


def test_sigkill_at_random_moments_leaves_a_readable_incomplete_record(tmp_path):
    rng = np.random.default_rng(2024)
    delays = np.concatenate([[0.0, 0.003], rng.uniform(0.01, 0.9, size=7)])
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    counts, mid_commit = [], 0
    for trial, delay in enumerate(delays):
        path = tmp_path / f"run{trial}.h5"
        w = subprocess.Popen([sys.executable, "-c", WRITER, str(path)], env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            assert w.stdout.readline().strip() == "ready", w.stderr.read()
            time.sleep(delay)
            w.send_signal(signal.SIGKILL)
            w.wait(timeout=10)
        finally:
            if w.poll() is None:
                w.kill()
                w.wait()
        assert w.returncode == -signal.SIGKILL
        n = check_killed_record(path)
        counts.append(n)
        mid_commit += bool(tmp_leftovers(path))
        # the interrupted run resumes: stale copies go, steps continue, the run completes
        rec = RunRecord.resume(path)
        assert tmp_leftovers(path) == []
        rec.write_arrays(f"miic/iteration_{n:03d}", {"drive": np.ones(3)})
        rec.complete_step(f"miic_{n:03d}")
        rec.finalize()
        r = open_record(path)
        assert r.complete and len(r.steps) == n + 1
    assert max(counts) >= 3, counts  # the kills did land in the middle of the run
    assert len(set(counts)) >= 3, counts  # ... at different moments
    assert mid_commit >= 1, counts  # some kills hit a commit (a stale copy was left)


# ------------------------------------------------------------------------ full disk

FULL_DISK = textwrap.dedent("""
    import json, os, resource, signal, sys
    import numpy as np
    from spmdaq.record import RecordError, RunRecord
    path, mode = sys.argv[1], sys.argv[2]
    rec = RunRecord.create(path, config={"n": 1}, seeds={"s": 1}, device={},
                           software_version="test")
    for i in range(3):
        rec.write_arrays(f"miic/iteration_{i:03d}", {"drive": np.full(20_000, float(i))},
                         units={"drive": "V"})
        rec.complete_step(f"miic_{i:03d}")
    size = os.path.getsize(path)
    limit = size + 1024 * 1024 if mode == "markable" else size // 2
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    out = {}
    try:
        rng = np.random.default_rng(0)
        rec.write_arrays("capture/pdms", {"deflection": rng.standard_normal(1_000_000)},
                         units={"deflection": "V"})
        out["write"] = "succeeded"
    except RecordError as exc:
        out["write_error"] = str(exc)
    try:
        rec.fail("disk full while writing capture/pdms")
        out["marked"] = True
    except RecordError as exc:
        out["marked"] = False
        out["fail_error"] = str(exc)
    print(json.dumps(out))
""")


@pytest.mark.parametrize("mode", ["markable", "nothing_writable"])
def test_full_disk_raises_record_error_and_keeps_what_was_written(tmp_path, mode):
    path = tmp_path / "run.h5"
    proc = run_python(FULL_DISK, str(path), mode)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    msg = out.get("write_error", "")
    assert str(path) in msg and "capture/pdms" in msg, out
    assert "File too large" in msg and "disk full" in msg, msg
    r = open_record(path)
    assert not r.complete and r.status == "incomplete"
    assert r.steps == ["miic_000", "miic_001", "miic_002"]
    for i in range(3):
        np.testing.assert_array_equal(r[f"miic/iteration_{i:03d}"]["drive"],
                                      np.full(20_000, float(i)))
    assert "capture/pdms" not in r
    assert tmp_leftovers(path) == []
    if mode == "markable":
        assert out["marked"] and r.error == "disk full while writing capture/pdms"
    else:
        assert not out["marked"] and str(path) in out["fail_error"]
        assert r.error is None  # the error could not be written, the status still says so


def _revision(path: Path) -> int:
    with h5py.File(path, "r", locking=False) as f:
        return int(f.attrs["revision"])


def test_the_plan_runner_commits_a_step_with_its_checkpoint_and_keeps_it_when_the_plan_fails(
        tmp_path):
    """The runner commits the record writes between two messages to the hardware as one
    transaction (one new revision of the file), and commits them too when the plan raises:
    what a plan recorded before failing is in the file."""
    from spmdaq.plans.msg import msg
    from spmdaq.plans.runner import PlanRunner

    def plan(fail: bool):
        yield msg("record", "a", {"x": np.arange(3.0)})
        yield msg("progress", "note", "between a step's data and its checkpoint")
        yield msg("checkpoint", "step_a")
        seen.append(_revision(path))  # nothing committed yet: still the batch
        yield msg("sensitivity", 85.0)  # not a record message: the batch commits first
        seen.append(_revision(path))
        yield msg("record", "b", {"y": np.ones(2)})
        if fail:
            raise RuntimeError("the plan failed")
        yield msg("checkpoint", "step_b")

    for fail in (False, True):
        path = tmp_path / f"run_{fail}.h5"
        rec = make(path)
        start, seen = _revision(path), []
        runner = PlanRunner(None, rec)
        if fail:
            with pytest.raises(RuntimeError, match="the plan failed"):
                runner.run(plan(fail))
        else:
            runner.run(plan(fail))
        assert seen == [start, start + 1]
        assert _revision(path) == start + 2
        rec.close()
        with open_record(path) as r:
            assert r.steps == (["step_a"] if fail else ["step_a", "step_b"])
            np.testing.assert_array_equal(r["a"]["x"], np.arange(3.0))
            np.testing.assert_array_equal(r["b"]["y"], np.ones(2))  # kept though it failed

"""One error root (issue 23, part 4): `except spmdaq.SpmdaqError` catches every error the
public calls raise in the fault scenarios of tests/test_faults.py, tests/test_cli_errors.py
and tests/test_record_safety.py, each error names what it is about (`request` / `value`),
and the host refuses a run that `dev.info` rules out before sending it, naming the range.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

import spmdaq
from firmware_sim import parse_config


def caught(call, *args, **kwargs) -> spmdaq.SpmdaqError:
    """Run `call`; it must raise, and `except spmdaq.SpmdaqError` must be what catches it."""
    try:
        call(*args, **kwargs)
    except spmdaq.SpmdaqError as exc:
        return exc
    except BaseException as exc:  # noqa: BLE001 - the point: nothing else may escape
        pytest.fail(f"{type(exc).__name__} escaped except spmdaq.SpmdaqError: {exc}")
    pytest.fail(f"{call} raised nothing")


def test_builtin_bases_stay_where_code_relies_on_them():
    from spmdaq.measure.config import MeasureConfigError
    from spmdaq.protocol import OutOfRangeError, ProtocolError
    from spmdaq.record import RecordError, RecordExistsError

    assert issubclass(spmdaq.TargetTimeout, TimeoutError)
    assert issubclass(spmdaq.TargetLost, ConnectionError)
    assert issubclass(RecordExistsError, FileExistsError) and issubclass(RecordExistsError,
                                                                         RecordError)
    assert issubclass(MeasureConfigError, ValueError)
    assert issubclass(spmdaq.LimitError, ValueError)
    # a rate the target refuses is a range error like the host's own check, and still the
    # wire's OUT_OF_RANGE
    assert issubclass(OutOfRangeError, spmdaq.RangeError)
    assert issubclass(OutOfRangeError, ProtocolError)
    assert not issubclass(spmdaq.RangeError, ProtocolError)


@pytest.fixture(scope="module")
def dev():
    with spmdaq.open("emu://") as device:
        yield device


def test_the_host_checks_a_run_against_dev_info_and_names_the_range(dev):
    lo, hi = dev.info.sample_rate_range
    err = caught(dev.task, sample_rate=lo / 2, n_samples=100)
    assert isinstance(err, spmdaq.RangeError) and not isinstance(err, spmdaq.ProtocolError)
    assert (err.request, err.value, err.allowed) == ("sample_rate", lo / 2, (lo, hi))
    assert f"{lo:g}..{hi:g}" in str(err)
    err = caught(dev.task, sample_rate=50e3, n_samples=dev.info.max_capture_samples + 1)
    assert err.allowed == (1, dev.info.max_capture_samples) and err.request == "n_samples"
    err = caught(dev.task, sample_rate=50e3, n_samples=100, ai_channels=("deflection", "z"))
    assert isinstance(err, spmdaq.RangeError) and err.value == "z"
    assert err.allowed == ("deflection", "zsensor")
    err = caught(dev.task, sample_rate=50e3, n_samples=100, trigger="digital_edge",
                 trigger_line=dev.info.n_trigger_lines)
    assert err.request == "trigger_line" and err.allowed == (0, dev.info.n_trigger_lines - 1)
    with dev.task(sample_rate=50e3, n_samples=100) as task:
        err = caught(task.write, np.zeros(dev.info.max_waveform_samples + 1))
        assert err.request == "waveform" and err.value == dev.info.max_waveform_samples + 1
        err = caught(task.write, np.r_[np.zeros(10), 11.0])  # outside the +/-10 V limits
        assert isinstance(err, spmdaq.LimitError) and err.value == 10
        assert err.request == dev.limits
        err = caught(dev.task, sample_rate=50e3, n_samples=100)
        assert isinstance(err, spmdaq.StateError)
    # the target refuses the same rate when the host's check is bypassed: the request rides
    # along, and it is a RangeError too
    from spmdaq.protocol import Configure, OutOfRangeError

    err = caught(dev.backend.configure, lo / 2, [0], 1000)
    assert isinstance(err, OutOfRangeError) and isinstance(err, spmdaq.RangeError)
    assert isinstance(err.request, Configure) and err.request.sample_rate_hz == lo / 2


def test_url_and_connection_errors():
    err = caught(spmdaq.open, "garbage")
    assert isinstance(err, spmdaq.ConfigurationError) and err.value == "garbage"
    err = caught(spmdaq.open, "nosuchscheme://x")
    assert err.value == "nosuchscheme" and "emu" in err.allowed
    err = caught(spmdaq.open, "tcp://127.0.0.1:1")  # nothing listens on port 1
    assert isinstance(err, spmdaq.TargetLost) and err.request == "tcp://127.0.0.1:1"
    err = caught(spmdaq.open, "tcp://127.0.0.1:1", bogus=1)  # refused before connecting
    assert isinstance(err, spmdaq.ConfigurationError) and isinstance(err, TypeError)
    assert "bogus" in str(err) and err.value == ["bogus"]


def _ramp(dev, n=200_000):
    task = dev.task(sample_rate=50e3, n_samples=n)
    task.write(0.2 * np.sin(np.arange(n) * 2 * np.pi / 5000))
    task.start()
    return task


def test_target_faults_are_spmdaq_errors(emulated, tmp_path):
    # a target that dies mid-run (test_faults: die_at_sample)
    with spmdaq.open("emu://", config=parse_config({"faults": {"die_at_sample": 30000}})) as d:
        err = caught(_ramp(d).wait, timeout=60)
        assert isinstance(err, spmdaq.TargetLost)
    # a dropped link (disconnect_at_sample) and a stall longer than the request timeout
    for fault, kind in (("disconnect_at_sample = 30000", spmdaq.TargetLost),
                        ("stall_at_sample = 20000\nstall_seconds = 6.5", spmdaq.TargetTimeout)):
        cfg = tmp_path / "faults.toml"
        cfg.write_text(f"[faults]\n{fault}\n")
        with emulated("--tcp", "127.0.0.1:0", "--clock", "freerun", "--config",
                      str(cfg)) as (url, _):
            d = spmdaq.open(url)
            try:
                err = caught(_ramp(d).wait, timeout=60)
                assert isinstance(err, kind), err
                assert err.request is not None
            finally:
                d.close()
            if kind is spmdaq.TargetTimeout:
                time.sleep(2.0)  # let the stall end before the target is stopped
    # a stage motor fault (stage_fault_at_motion)
    from spmdaq.driver.stage import StageFault

    with spmdaq.open("emu://", config=parse_config({"faults": {"stage_fault_at_motion": 1}})
                     ) as d:
        err = caught(d.stage.approach, 0.12, max_travel=25e-6, timeout=30)
        assert isinstance(err, StageFault) and err.value == err.code == 0x20
    # the emulator's own configuration check
    err = caught(parse_config, {"faults": {"corrupt_rate": 1.5}})
    assert isinstance(err, ValueError)


def test_a_run_fault_is_an_spmdaq_error():
    """An AO underrun on the realtime clock (the FIFO runs dry): RunFault from read()."""
    with spmdaq.open("emu://?clock=realtime") as d:
        with d.task(sample_rate=50e3, mode="continuous") as task:
            task.write(np.zeros(3000))
            task.start()
            deadline = time.monotonic() + 30
            err = None
            while err is None and time.monotonic() < deadline:
                try:
                    task.read(1000, timeout=1)
                except spmdaq.SpmdaqError as exc:
                    err = exc
            assert isinstance(err, spmdaq.RunFault)
            assert err.value is err.status and err.status.state.name == "FAULT"


def test_record_and_config_errors_are_spmdaq_errors(tmp_path):
    from spmdaq.measure.config import MeasureConfigError, load_measure_config
    from spmdaq.record import RecordExistsError, RecordLock, RecordLockedError, check_output

    err = caught(check_output, tmp_path, overwrite=False)  # a directory
    assert err.request == Path(tmp_path).absolute()
    foreign = tmp_path / "foreign.h5"
    foreign.write_bytes(b"not hdf5")
    err = caught(check_output, foreign, overwrite=False)
    assert isinstance(err, RecordExistsError) and isinstance(err, FileExistsError)
    assert err.request == foreign.absolute()
    lock = RecordLock(tmp_path / "run.h5").acquire()
    try:
        err = caught(RecordLock(tmp_path / "run.h5").acquire)
        assert isinstance(err, RecordLockedError) and err.value == err.holder
    finally:
        lock.release()
    bad = tmp_path / "bad.toml"
    bad.write_text("[excitation]\ncutoff_hz = -3.0\n")
    err = caught(load_measure_config, bad)
    assert isinstance(err, MeasureConfigError)
    assert (err.request, err.value) == ("excitation.cutoff_hz", -3.0)
    bad.write_text("[excitation]\nno_such_key = 1\n")
    assert caught(load_measure_config, bad).request == "excitation.no_such_key"


def _exception_classes(*packages):
    """(class, module name) of every exception class the packages' modules define."""
    import importlib
    import inspect
    import pkgutil

    found = set()
    for pkg in packages:
        for mod_info in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."):
            if mod_info.name.endswith("__main__"):
                continue
            try:
                mod = importlib.import_module(mod_info.name)
            except ModuleNotFoundError as exc:  # an optional dependency (grpc, nidaqmx)
                if (exc.name or "").split(".")[0] in ("spmdaq", "firmware_sim"):
                    raise
                continue
            for _, cls in inspect.getmembers(mod, inspect.isclass):
                if issubclass(cls, BaseException) and cls.__module__ == mod.__name__:
                    found.add(cls)
    return found


def test_docs_errors_md_lists_the_hierarchy():
    """docs/errors.md names every error under the root (a protocol error may be named
    without its "Error" suffix), and every spmdaq exception outside it is one that page
    explains."""
    import re
    import warnings

    import firmware_sim

    doc = (Path(__file__).resolve().parents[1] / "docs" / "errors.md").read_text()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        classes = _exception_classes(spmdaq, firmware_sim)
    rooted = {c for c in classes if issubclass(c, spmdaq.SpmdaqError)
              and not c.__name__.startswith("_")}
    assert len(rooted) > 40
    unnamed = sorted(c.__name__ for c in rooted if not re.search(
        rf"\b({c.__name__}|{c.__name__.removesuffix('Error')})\b", doc))
    assert unnamed == []
    outside = sorted(c.__name__ for c in classes - rooted
                     if c.__module__.startswith("spmdaq.") and not c.__name__.startswith("_"))
    explained = doc[doc.index("## Outside the root"):]
    assert outside and all(re.search(rf"`{name}`", explained) for name in outside), outside

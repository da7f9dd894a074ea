"""Acquisition time is wall time under the realtime clock (issue 23, part 1).

The engine may compute AO blocks ahead (`engine.max_lead_blocks`), but no AI sample reaches
anyone before the end of the block period in which it is acquired, and a T-second run ends
no earlier than T after its start trigger, over every transport (emu, TCP, pty, NI gRPC).
These are lower bounds, a correctness property (a card cannot deliver a sample before its
clock edge); how close to T a run returns is a number for `tools/bench/transport.py
--finite`, not a test.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

import firmware_sim as fs
import spmdaq


class FakeTime:
    """A wall clock the test owns: `sleep` advances it; plant blocks take a set time."""

    def __init__(self):
        self.now = 50.0

    def perf_counter(self) -> float:
        return self.now

    def sleep(self, d: float) -> None:
        assert d > 0
        self.now += d


@pytest.fixture
def fake_engine(monkeypatch):
    from firmware_sim import engine as E

    fake = FakeTime()
    monkeypatch.setattr(E, "time", fake)
    cfg = fs.load_config().replace(**{"engine.block_size": 100, "engine.max_lead_blocks": 3})
    eng = E.Engine(cfg, clock="realtime")
    return E, eng, fake, 100 / cfg["daq.sample_rate"]


def _timed_plant(monkeypatch, eng, fake, tets):
    real_run = eng.plant.run
    it = iter(tets)
    ends = []

    def timed_run(ao, **kw):
        out = real_run(ao, **kw)
        fake.now += next(it)
        ends.append(fake.now)
        return out

    monkeypatch.setattr(eng.plant, "run", timed_run)
    return ends


def test_blocks_computed_ahead_are_delivered_at_their_period_end(fake_engine, monkeypatch):
    """With fast blocks the engine runs 3 blocks ahead, yet block k is handed out at exactly
    t0 + (k + 1) periods, and finish() returns at the end of the last period."""
    E, eng, fake, period = fake_engine
    n_blocks = 9
    compute_ends = _timed_plant(monkeypatch, eng, fake, [0.05 * period] * n_blocks)
    task = E.EngineTask(eng)
    t0 = fake.now
    released: list[tuple[int, float, int]] = []
    for k in range(n_blocks):
        task.wait_turn()
        task.step(np.full(100, 0.2))
        task.deliver(lambda k=k: released.append((k, fake.now, eng.acquired_counter)))
    # the engine did compute ahead: block 3 was computed before block 0 was acquired
    assert compute_ends[3] < t0 + period
    task.finish()
    assert [k for k, _, _ in released] == list(range(n_blocks))
    want = t0 + (np.arange(n_blocks) + 1) * period  # end of each block's period
    np.testing.assert_allclose([t for _, t, _ in released], want, rtol=0, atol=1e-12)
    # the counter a card reports is the acquired one: 100 samples per acquired block
    assert [c for _, _, c in released] == [100 * (k + 1) for k in range(n_blocks)]
    assert fake.now == pytest.approx(t0 + n_blocks * period, abs=1e-12)
    assert eng.acquired_counter == eng.sample_counter == 100 * n_blocks


def test_a_late_block_is_delivered_when_computed_never_before(fake_engine, monkeypatch):
    """An overrun (a block computed after its period) is delivered once it exists; no block
    is delivered before its period ends nor before it was computed; order is kept."""
    E, eng, fake, period = fake_engine
    tets = [0.1 * period] * 4 + [5.5 * period] + [0.1 * period] * 5
    compute_ends = _timed_plant(monkeypatch, eng, fake, tets)
    task = E.EngineTask(eng)
    t0 = fake.now
    released = []
    for k in range(len(tets)):
        task.wait_turn()
        task.step(np.full(100, 0.2))
        task.deliver(lambda k=k: released.append((k, fake.now)))
    task.finish()
    times = np.array([t for _, t in released])
    assert [k for k, _ in released] == list(range(len(tets)))
    assert np.all(times >= t0 + (np.arange(len(tets)) + 1) * period - 1e-12)
    assert np.all(times >= np.array(compute_ends) - 1e-12)
    assert np.all(np.diff(times) >= 0)
    assert eng.timing.overruns >= 1  # the stall is still reported


def test_a_stage_motion_lasts_its_samples(fake_engine):
    """Engine.hold(n) (the stepping every stage motion uses) returns no earlier than n samples
    of wall time after it began, though its blocks may be computed ahead."""
    _, eng, fake, _ = fake_engine
    t0 = fake.now
    eng.hold(2550)
    assert fake.now - t0 >= 2550 / eng.sample_rate - 1e-12


def test_freerun_delivers_at_once(monkeypatch):
    from firmware_sim import engine as E

    fake = FakeTime()
    monkeypatch.setattr(E, "time", fake)
    eng = E.Engine(fs.load_config(), clock="freerun")
    task = E.EngineTask(eng)
    t0, got = fake.now, []
    for _ in range(5):
        task.wait_turn()
        task.step(np.zeros(1000))
        task.deliver(lambda: got.append(eng.acquired_counter))
        assert got[-1] == eng.sample_counter  # handed out before deliver returned
    task.finish()
    assert fake.now == t0  # freerun never waits: faster than real time


# ------------------------------------------------------------ over the transports

RATE = 50e3


def _finite_run(url: str, seconds: float) -> tuple[float, list[tuple[float, int, int]], int]:
    """(seconds from just before START to the end of wait(), STATUS polls during the run as
    (seconds since before START at the reply, counter - first counter, captured), samples)."""
    n = int(round(seconds * RATE))
    with spmdaq.open(url) as dev:
        with dev.task(sample_rate=RATE, n_samples=n) as task:
            task.write(0.01 * np.sin(np.arange(n) * 2 * np.pi * 50 / RATE))
            c0 = task.arm()
            t0 = time.perf_counter()
            task.start()
            polls = []
            while (st := dev.status()).state.name == "RUNNING":
                polls.append((time.perf_counter() - t0, st.sample_counter - c0,
                              st.samples_captured))
                time.sleep(0.03)
            task.wait(poll=0.002)
            elapsed = time.perf_counter() - t0
            captured = len(task.read().volts["deflection"])
    return elapsed, polls, captured


@pytest.mark.parametrize("transport", ["emu", "tcp", "serial"])
def test_finite_run_returns_no_earlier_than_its_duration(transport, emulated):
    def check(url: str) -> None:
        for seconds in (0.5, 1.0):
            elapsed, polls, captured = _finite_run(url, seconds)
            assert captured == int(round(seconds * RATE))
            assert elapsed >= seconds  # the last sample is acquired T after the trigger
            assert polls, "the run was never seen RUNNING"
            for t, counter, got in polls:  # counters never run ahead of the wall clock
                assert got / RATE <= t and counter / RATE <= t

    if transport == "emu":
        check("emu://?clock=realtime")
        return
    args = ("--tcp", "127.0.0.1:0") if transport == "tcp" else ("--serial",)
    with emulated(*args, "--clock", "realtime") as (url, _):
        check(url)


def test_stream_samples_arrive_no_earlier_than_acquired(emulated):
    """A continuous AO+AI stream: after N samples have been read, at least N sample periods
    of wall time have passed since the start trigger."""
    with emulated("--tcp", "127.0.0.1:0", "--clock", "realtime") as (url, _), \
            spmdaq.open(url) as dev:
        with dev.task(sample_rate=RATE, mode="continuous", n_samples=40_000) as task:
            task.write(np.zeros(40_000))
            t0 = time.perf_counter()
            task.start()
            got, seen = 0, []
            while got < 40_000:
                r = task.read(1, timeout=5)
                got += len(r.volts["deflection"])
                seen.append((time.perf_counter() - t0, got))
    assert got == 40_000
    for t, n in seen:
        assert n / RATE <= t


def test_finite_runs_over_the_emulated_ni_card_return_no_earlier_than_their_duration(emulated):
    """The NI gRPC transport: a plain nidaqmx-python finite AI task (`wait_until_done`, the
    case that used to return after 0.11 s of a 1 s run) and the spmdaq nidaqmx:// backend."""
    nidaqmx = pytest.importorskip("nidaqmx")
    from nidaqmx.constants import AcquisitionType

    from spmdaq.backends.nidaqmx import grpc_session

    with emulated("--nidaqmx-grpc", "127.0.0.1:0", "--clock", "realtime") as (url, _):
        for seconds in (0.5, 1.0):
            elapsed, _, captured = _finite_run(url, seconds)
            assert captured == int(round(seconds * RATE))
            assert elapsed >= seconds
        with grpc_session(url.split("grpc=", 1)[1]), nidaqmx.Task() as ai:
            n = int(RATE)  # 1 s
            ai.ai_channels.add_ai_voltage_chan("Dev1/ai0")
            ai.timing.cfg_samp_clk_timing(RATE, sample_mode=AcquisitionType.FINITE,
                                          samps_per_chan=n)
            t0 = time.perf_counter()
            ai.start()
            ai.wait_until_done(timeout=60.0)
            elapsed = time.perf_counter() - t0
            data = ai.read(number_of_samples_per_channel=n, timeout=10.0)
        assert len(data) == n
        assert elapsed >= n / RATE

"""Soak tests of a served target (not run in CI; `pytest -m soak tests/test_soak.py -s`).

(a) At least 100,000 random and mutated frames in bounded batches against one freerun target,
    interleaved with random request sequences whose accepted COMMIT / ARM / STREAM_WRITE are
    judged against the limits in force; the target must never die, must answer IDENTIFY
    after every batch, and must never accept a drive sample outside the limits.
(b) A long realtime AO+AI stream through `spmdaq.open(url).task(mode="continuous")`
    (SPMDAQ_SOAK_SECONDS, default 600): every sample counter arrives exactly once.
"""

from __future__ import annotations

import os
import random
import struct
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

import spmdaq
from spmdaq.protocol import MAX_ENCODED, Identify, IdentifyReply, MsgType, Stop, TargetState
from tests.conftest import emulate
from tests.test_fuzz import (
    ACCEPTED,
    REQUEST_TYPES,
    Model,
    RawTarget,
    TargetGone,
    _restore,
    check_hold,
    check_target,
    frame_content,
    mutate,
    run_op,
)

pytestmark = pytest.mark.soak

SOAK_FRAMES = 100_000
BATCH = 250  # frames sent before the target must answer again
SEQUENCE_EVERY = 2  # batches between two random request sequences


# ------------------------------------------------------------------------ plain generators


def _u(rng: random.Random, bits: int) -> int:
    return rng.getrandbits(bits)


def _payload(rng: random.Random, t: int) -> bytes:
    """A payload of the right layout for request type `t`, fields random or plausible."""
    f32 = (lambda: rng.uniform(-12, 12)) if rng.random() < 0.7 else (
        lambda: struct.unpack("<f", rng.randbytes(4))[0])
    if t == MsgType.HELLO:
        return bytes([rng.randrange(3), rng.randrange(3)])
    if t == MsgType.CONFIGURE:
        return struct.pack("<dBBHB", rng.uniform(5e3, 250e3), rng.randrange(2), rng.randrange(2),
                           rng.choice([rng.randrange(2100), _u(rng, 16)]), rng.randrange(8))
    if t == MsgType.SET_LIMITS:
        return struct.pack("<ffff", f32(), f32(), abs(f32()), abs(f32()))
    if t in (MsgType.LOAD_WAVEFORM, MsgType.STREAM_WRITE):
        head = (struct.pack("<II", rng.randrange(1, 64), rng.randrange(64))
                if t == MsgType.LOAD_WAVEFORM else struct.pack("<Q", rng.randrange(100)))
        return head + rng.randbytes(2 * rng.randrange(40))
    if t in (MsgType.COMMIT_WAVEFORM, MsgType.FETCH):
        return struct.pack("<II", rng.randrange(100), _u(rng, 32))
    if t == MsgType.ARM:
        return struct.pack("<BBBBI", *(rng.randrange(3) for _ in range(4)),
                           rng.choice([rng.randrange(5000), _u(rng, 32)]))
    if t == MsgType.CREDIT:
        return struct.pack("<I", _u(rng, 32))
    if t == MsgType.RESET:
        return struct.pack("<Q", _u(rng, 64))
    return rng.randbytes(rng.choice([0, 0, rng.randrange(24)]))


def _mutations(rng: random.Random) -> list[tuple]:
    pool = [
        lambda: ("flip", _u(rng, 16), rng.randrange(8)),
        lambda: ("truncate", _u(rng, 16)),
        lambda: ("insert", _u(rng, 16), rng.randbytes(rng.randrange(1, 16))),
        lambda: ("length", _u(rng, 16)),
        lambda: ("header", rng.randrange(7), _u(rng, 8)),
        lambda: ("fix_crc",),
        lambda: ("bad_crc",),
        lambda: ("duplicate",),
        lambda: ("wire_flip", _u(rng, 16), rng.randrange(8)),
        lambda: ("wire_cut", _u(rng, 16)),
        lambda: ("no_delimiter",),
    ]
    return [rng.choice(pool)() for _ in range(rng.randrange(5))]


def random_wire(rng: random.Random, target: RawTarget) -> tuple[str, bytes]:
    """(kind, bytes) of one fuzz frame: random bytes or a mutated valid frame."""
    if rng.random() < 0.25:
        n = rng.choice([rng.randrange(600), rng.randrange(MAX_ENCODED, 2 * MAX_ENCODED)])
        data = rng.randbytes(n)
        if rng.random() < 0.5:
            data = data.replace(b"\x00", b"\x01")
        return "random", data + b"\x00"
    t = rng.choice(REQUEST_TYPES) if rng.random() < 0.85 else _u(rng, 8)
    seq = target.seq if rng.random() < 0.5 else _u(rng, 16)
    flags = rng.choice([0, 0, 0, 1, 0xFE])
    content = frame_content(t, seq, _payload(rng, t), flags)
    wire = mutate(content, _mutations(rng), rng)
    return "mutated", wire


def _walk(nprng: np.random.Generator, n: int, start: int | None = None) -> np.ndarray:
    step = int(nprng.choice([0, 3, 30, 300, 3000]))
    first = int(nprng.integers(-32768, 32768)) if start is None else start
    codes = np.clip(first + np.cumsum(nprng.integers(-step, step + 1, n)), -32768, 32767)
    codes = codes.astype(np.int16)
    if nprng.random() < 0.3:
        codes[int(nprng.integers(n))] = int(nprng.integers(-32768, 32768))
    return codes


def random_op(rng: random.Random, nprng: np.random.Generator) -> tuple:
    """One op of tests.test_fuzz.run_op with random fields (same vocabulary as the fuzz)."""
    kind = rng.choice(["limits", "limits", "finite_run", "finite_run", "stream_run",
                       "stream_run", "waveform", "arm", "start", "stop", "reset", "stream",
                       "credit", "fetch", "configure", "load", "commit"])
    n = int(nprng.integers(1, 5000))
    if kind == "limits":
        if rng.random() < 0.8:
            lo, hi = rng.uniform(-10, 0), rng.uniform(0.01, 10)
            return ("limits", (lo, hi, rng.uniform(0.001, 2.0), rng.uniform(0.5, 10)))
        return ("limits", tuple(struct.unpack("<4f", rng.randbytes(16))))
    if kind == "finite_run":
        return ("finite_run", _walk(nprng, n), rng.choice([rng.randrange(1, 6000), _u(rng, 32)]))
    if kind == "stream_run":
        chunks = [_walk(nprng, int(nprng.integers(1, 1500))) for _ in range(rng.randrange(1, 4))]
        return ("stream_run", chunks, rng.randrange(6000), rng.randrange(8000))
    if kind == "waveform":
        return ("waveform", _walk(nprng, n), rng.random() < 0.8)
    if kind == "arm":
        return ("arm", rng.randrange(3), rng.randrange(3), rng.randrange(3), rng.randrange(3),
                rng.choice([rng.randrange(6000), _u(rng, 32)]))
    if kind == "reset":
        return ("reset", _u(rng, 64))
    if kind == "stream":
        return ("stream", None if rng.random() < 0.8 else _u(rng, 64), _walk(nprng, 300))
    if kind == "credit":
        return ("credit", rng.choice([rng.randrange(5000), _u(rng, 32)]))
    if kind == "fetch":
        return ("fetch", rng.randrange(3000), rng.randrange(3000))
    if kind == "configure":
        return ("configure", rng.uniform(5e3, 250e3), rng.randrange(2), rng.randrange(2),
                rng.randrange(2100), rng.randrange(8))
    if kind == "load":
        return ("load", rng.randrange(1, 64), rng.randrange(64), rng.randbytes(2 * n % 64 + 2))
    if kind == "commit":
        return ("commit", rng.randrange(1, 64), _u(rng, 32))
    return (kind,)


# ------------------------------------------------------------------------ (a) frame soak


def test_soak_random_and_mutated_frames():
    rng = random.Random(20081001)
    nprng = np.random.default_rng(20081001)
    sent = {"random": 0, "mutated": 0}
    violations: list[str] = []
    sequences = ops_run = 0
    t0 = time.monotonic()
    with emulate("--tcp", "127.0.0.1:0", "--clock", "freerun") as (url, proc):
        target = RawTarget(url, proc, seed=20081001)  # HELLO seqs drawn from it
        try:
            target.hello()
            _restore(target)
            batches = -(-SOAK_FRAMES // BATCH)
            for b in range(batches):  # bounded: a fixed number of batches
                wires = []
                for _ in range(BATCH):
                    kind, wire = random_wire(rng, target)
                    sent[kind] += 1
                    wires.append(wire)
                target.send(b"".join(wires), frames=len(wires))
                check_target(target)  # alive, HELLO + IDENTIFY in 2 s, hold within limits
                _restore(target)  # a mutated frame may have changed state or limits
                if b % SEQUENCE_EVERY == 0:
                    sequences += 1
                    model = Model(limits=check_target(target).limits)
                    check_hold(target, model)
                    for _ in range(rng.randrange(4, 16)):
                        ops_run += 1
                        try:
                            run_op(target, model, random_op(rng, nprng))
                            check_hold(target, model)
                        except TargetGone:
                            raise
                        except AssertionError as exc:  # a limit breach: count, go on
                            violations.append(str(exc).splitlines()[0])
                            _restore(target)
                            model = Model(limits=check_target(target).limits)
                    target.request(Stop(), timeout=10.0)
                    check_hold(target, model)
                    _restore(target)
            assert proc.poll() is None, f"target died: rc {proc.returncode}"
            target.hello()
            ident = target.request(Identify())
            assert isinstance(ident, IdentifyReply), ident
        finally:
            target.close()
    elapsed = time.monotonic() - t0
    total = sent["random"] + sent["mutated"]
    print(f"\nframe soak: {total} frames sent ({sent['mutated']} mutated, {sent['random']} "
          f"random blobs) + {ops_run} random requests in {sequences} sequences, "
          f"{elapsed:.1f} s; target crashes 0; accepted limit or hold violations "
          f"{len(violations)}; accepted {ACCEPTED}")
    print("errors received by code:", dict(sorted(target.errors.items())))
    assert total >= SOAK_FRAMES
    assert not violations, violations[:10]


# ------------------------------------------------------------------------ (b) realtime stream


def test_soak_realtime_stream():
    seconds = float(os.environ.get("SPMDAQ_SOAK_SECONDS", "600"))
    rate = 25e3
    # injected faults: the target freezes for 40 ms every 200 000 samples (8 s); its output
    # FIFO lead and the host's 2 s of queued AO must carry the stream through every stall
    stall_every, stall_s = 200_000, 0.04
    faults = Path(tempfile.mkdtemp()) / "stalls.toml"
    faults.write_text(f"[faults]\nstall_at_sample = {stall_every}\nstall_seconds = {stall_s}\n"
                      f"stall_every_samples = {stall_every}\n")
    chunk = 5000  # AO samples per write (0.25 s)
    lead = 2 * int(rate)  # keep 2 s of AO queued ahead of what came back
    amp, freq = 0.5, 37.0  # V, Hz: slew 0.5 * 2 pi * 37 / 20e3 = 6 mV/sample
    with emulate("--tcp", "127.0.0.1:0", "--clock", "realtime", "--config",
                 str(faults)) as (url, proc):
        dev = spmdaq.open(url)
        try:
            dev.reset(seed=1)
            written = 0

            def next_chunk() -> np.ndarray:
                k = written + np.arange(chunk)
                return amp * np.sin(2 * np.pi * freq * k / rate)

            t0 = time.monotonic()
            received = 0
            next_counter = None
            with dev.task(sample_rate=rate, mode="continuous", block_size=1000) as task:
                for _ in range(lead // chunk):  # pre-fill (the first write arms)
                    task.write(next_chunk())
                    written += chunk
                start = task.start_counter
                next_counter = start
                task.start()
                end = t0 + seconds
                while time.monotonic() < end:
                    while written - received < lead:
                        task.write(next_chunk())
                        written += chunk
                    got = task.read(n_samples=1000, timeout=2.0)
                    assert got.first_counter == next_counter, (got.first_counter, next_counter)
                    n = len(got.volts["deflection"])
                    assert n > 0, "no samples for 2 s"
                    next_counter += n
                    received += n
                st = task.stop()
                assert st.state == TargetState.DONE, f"stream ended in {st.state!r} {st.fault!r}"
                captured = st.samples_captured
                deadline = time.monotonic() + 30.0
                while received < captured and time.monotonic() < deadline:
                    got = task.read(n_samples=min(1000, captured - received), timeout=2.0)
                    assert got.first_counter == next_counter, (got.first_counter, next_counter)
                    n = len(got.volts["deflection"])
                    next_counter += n
                    received += n
                elapsed = time.monotonic() - t0
                extra = task.read(timeout=0.5)  # nothing may follow the last sample
            assert proc.poll() is None
        finally:
            dev.close()
    stalls = captured // stall_every
    print(f"\nrealtime stream: {seconds:g} s asked, {elapsed:.1f} s run at {rate:g} Hz, "
          f"{stalls} injected stalls of {stall_s * 1e3:g} ms; "
          f"AO written {written}, AI received {received}, samples_captured {captured}, "
          f"counters {start}..{next_counter - 1}, lost {captured - received}, "
          f"extra {len(extra.volts['deflection'])}, state {st.state.name}")
    assert received == captured > 0
    assert next_counter == start + captured
    assert len(extra.volts["deflection"]) == 0

"""Protocol fuzzing of a served target (`spmdaq emulate --tcp`) with hypothesis.

Three kinds of input reach one real target process over TCP on 127.0.0.1: random bytes,
valid frames of any type mutated on the way (bit flips, truncation, insertion, duplication,
length-field lies, wrong CRC), and well-framed requests with random field values. After every
example the target must be alive, answer HELLO + IDENTIFY within 2 s, report the same limits
in STATUS and GET_LIMITS, and hold an AO value inside those limits; every COMMIT_WAVEFORM,
ARM and STREAM_WRITE it accepts must respect the limits in force (docs/protocol.md 5.2).
"""

from __future__ import annotations

import random
import socket
import struct
import time
import zlib
from dataclasses import dataclass, field

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from spmdaq.protocol import (
    MAX_CHUNK_SAMPLES,
    MAX_ENCODED,
    Arm,
    ArmReply,
    CommitWaveform,
    Configure,
    Credit,
    EmptyFrameError,
    ErrorCode,
    ErrorReply,
    Fetch,
    Frame,
    FrameDecoder,
    GetLimits,
    Hello,
    Identify,
    IdentifyReply,
    Limits,
    LoadWaveform,
    Message,
    MsgType,
    ProtocolError,
    Reset,
    RunMode,
    SetLimits,
    Start,
    Status,
    StatusReply,
    Stop,
    StreamWrite,
    TargetState,
    cobs_encode,
    decode_message,
    encode_frame,
    first_limit_violation,
    frame_content,
    waveform_crc32,
)
from tests.conftest import emulate

AO_RANGE = (-10.0, 10.0)
ANSWER_TIMEOUT = 2.0  # s: the liveness bound of the brief
REQUEST_TYPES = [t for t in MsgType if t < 0x80]
ACCEPTED: dict[str, int] = {}  # requests the target accepted during (c), by name


class TargetGone(AssertionError):
    """The target did not answer in time or closed the connection."""


# ------------------------------------------------------------------------ raw client


class RawTarget:
    """A bare TCP session with a served target: send any bytes, read decoded frames.

    Requests are stop-and-wait with a tracked seq; async frames and errors for earlier
    garbage are collected while waiting for the reply to the current request.

    Stale replies cannot be mistaken for the reply to HELLO: every byte sent also goes
    through a mirror of the target's decoder, so the seq of every frame (or framing error)
    the target may still answer is known, and `hello` draws its seq (from its own seeded
    generator) outside that set. Replies come back in request order, so once HELLO is
    answered nothing older is pending.
    """

    def __init__(self, url: str, proc=None, seed: int = 0):
        host, port = url.removeprefix("tcp://").rsplit(":", 1)
        self.proc = proc
        self.sock = socket.create_connection((host, int(port)), timeout=ANSWER_TIMEOUT)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.decoder = FrameDecoder()
        self.inbox: list[Frame | ProtocolError] = []
        self.seq = 0
        self.errors: dict[str, int] = {}  # ERROR replies seen, by code name
        self.frames_sent = 0
        self.internal: list[str] = []  # INTERNAL errors: a target bug each
        self.rng = random.Random(seed)  # the only source of HELLO seqs
        self._mirror = FrameDecoder()  # what the target's decoder makes of the bytes sent
        self.pending: set[int] = set()  # seqs the target may still answer

    def close(self) -> None:
        self.sock.close()

    def send(self, data: bytes, frames: int = 1) -> None:
        for item in self._mirror.feed(data):
            if not isinstance(item, EmptyFrameError):  # empty frames are dropped unanswered
                self.pending.add(item.seq)
        self.sock.sendall(data)
        self.frames_sent += frames

    def _recv(self, deadline: float) -> None:
        left = deadline - time.monotonic()
        if left <= 0:
            raise TargetGone("no answer in time")
        self.sock.settimeout(left)
        try:
            data = self.sock.recv(1 << 16)
        except TimeoutError:
            raise TargetGone("no answer in time") from None
        if not data:
            raise TargetGone("target closed the connection")
        self.inbox.extend(self.decoder.feed(data))

    def _count(self, frame: Frame) -> None:
        if frame.msg_type == MsgType.ERROR:
            try:
                err = ErrorReply.unpack(frame.payload)
                name = getattr(err.code, "name", f"0x{int(err.code):04x}")
            except ProtocolError:
                err, name = None, "unparsable"
            self.errors[name] = self.errors.get(name, 0) + 1
            if err is not None and err.code == ErrorCode.INTERNAL:
                self.internal.append(f"{err.request_type:#04x}: {err.message}")

    def wait_reply(self, seq: int, timeout: float = ANSWER_TIMEOUT) -> Frame:
        """First non-async frame with header seq `seq`; everything before it is counted."""
        deadline = time.monotonic() + timeout
        while True:
            while self.inbox:
                item = self.inbox.pop(0)
                if isinstance(item, ProtocolError):
                    raise AssertionError(f"target sent a malformed frame: {item!r}")
                self._count(item)
                if not item.is_async and item.seq == seq and item.msg_type != MsgType.DATA:
                    return item
            self._recv(deadline)

    def request(self, msg: Message, timeout: float = ANSWER_TIMEOUT) -> Message:
        """Send `msg` with the next seq; its reply (or ErrorReply). FETCH: the FETCH_DONE."""
        seq = self.seq
        self.seq = (self.seq + 1) & 0xFFFF
        self.send(msg.encode(seq))
        return decode_message(self.wait_reply(seq, timeout))

    def hello(self, seq: int | None = None) -> None:
        """Flush any partial frame, then HELLO with a seq no pending reply carries: afterwards
        the session is in sync."""
        self.send(b"\x00", frames=0)  # ends any partial frame (its error joins `pending`)
        if seq is None:
            seq = self.rng.randrange(1 << 16)
            while seq in self.pending:
                seq = self.rng.randrange(1 << 16)
        assert seq not in self.pending, f"HELLO seq {seq} may be answered by a stale reply"
        self.send(Hello(1, 1).encode(seq), frames=0)
        reply = self.wait_reply(seq)
        assert reply.msg_type == MsgType.HELLO_REPLY, f"HELLO answered by type {reply.msg_type}"
        self.pending.clear()  # everything sent before HELLO was answered before it
        self.seq = (seq + 1) & 0xFFFF


def check_target(target: RawTarget, strict_hold: bool = True) -> StatusReply:
    """The invariants after any input: alive, answers HELLO+IDENTIFY in 2 s, hold in limits.

    `strict_hold=False` skips the hold check, for callers that judge the hold against the
    limits of the run that produced it (see test_set_limits_keeps_the_held_value_inside).
    """
    if target.proc is not None:
        assert target.proc.poll() is None, f"target process died: rc {target.proc.returncode}"
    target.hello()
    assert not target.internal, f"target reported INTERNAL errors: {target.internal}"
    ident = target.request(Identify())
    assert isinstance(ident, IdentifyReply), f"IDENTIFY answered by {ident!r}"
    limits = target.request(GetLimits()).limits
    status = target.request(Status())
    assert isinstance(status, StatusReply), status
    assert status.limits == limits, f"STATUS limits {status.limits} != GET_LIMITS {limits}"
    if strict_hold:
        assert hold_within(status.ao_hold_code, limits), (
            f"AO hold code {status.ao_hold_code} ({hold_volts(status.ao_hold_code):.4f} V) "
            f"outside the limits in force [{limits.ao_min_v}, {limits.ao_max_v}] V")
    return status


def hold_volts(code: int) -> float:
    return (AO_RANGE[0] + AO_RANGE[1]) / 2 + code * (AO_RANGE[1] - AO_RANGE[0]) / 65536


def hold_within(code: int, limits: Limits) -> bool:
    return limits.ao_min_v <= hold_volts(code) <= limits.ao_max_v


# ------------------------------------------------------------------------ frame mutation


def recrc(content: bytes) -> bytes:
    body = content[:-4]
    return body + struct.pack("<I", zlib.crc32(body))


def mutate(content: bytes, ops: list[tuple], rng: random.Random) -> bytes:
    """Wire bytes of `content` after the mutation `ops` (content level, then wire level)."""
    data = bytearray(content)
    fix_crc = bad_crc = False
    wire_ops = []
    for op in ops:
        kind = op[0]
        if kind == "flip" and data:
            i = op[1] % len(data)
            data[i] ^= 1 << op[2]
        elif kind == "truncate":
            del data[op[1] % (len(data) + 1):]
        elif kind == "insert":
            i = op[1] % (len(data) + 1)
            data[i:i] = op[2]
        elif kind == "length" and len(data) >= 7:  # a lie in the length field, CRC valid
            data[5:7] = struct.pack("<H", op[1])
            fix_crc = True
        elif kind == "header" and len(data) >= 7:  # any header byte, CRC valid
            data[op[1] % 7] = op[2]
            fix_crc = True
        elif kind == "fix_crc":
            fix_crc = True
        elif kind == "bad_crc":
            bad_crc = True
        else:
            wire_ops.append(op)
    if fix_crc and len(data) >= 4:
        data = bytearray(recrc(bytes(data)))
    if bad_crc and len(data) >= 4:
        data[-1] ^= 0xFF
    wire = cobs_encode(bytes(data)) + b"\x00"
    for op in wire_ops:
        kind = op[0]
        if kind == "duplicate":
            wire = wire * 2
        elif kind == "wire_flip" and wire:
            w = bytearray(wire)
            w[op[1] % len(w)] ^= 1 << op[2]
            wire = bytes(w)
        elif kind == "wire_cut":
            wire = wire[: op[1] % (len(wire) + 1)]
        elif kind == "no_delimiter":
            wire = wire[:-1]
    return wire


# ------------------------------------------------------------------------ strategies

u8 = st.integers(0, 0xFF)
u16 = st.integers(0, 0xFFFF)
u32 = st.integers(0, 0xFFFFFFFF)
u64 = st.integers(0, (1 << 64) - 1)
f32s = st.floats(width=32, allow_nan=True, allow_infinity=True)
volts = st.floats(-12.0, 12.0, width=32)

mutation = st.one_of(
    st.tuples(st.just("flip"), u16, st.integers(0, 7)),
    st.tuples(st.just("truncate"), u16),
    st.tuples(st.just("insert"), u16, st.binary(min_size=1, max_size=16)),
    st.tuples(st.just("length"), u16),
    st.tuples(st.just("header"), st.integers(0, 6), u8),
    st.tuples(st.just("fix_crc")),
    st.tuples(st.just("bad_crc")),
    st.tuples(st.just("duplicate")),
    st.tuples(st.just("wire_flip"), u16, st.integers(0, 7)),
    st.tuples(st.just("wire_cut"), u16),
    st.tuples(st.just("no_delimiter")),
)


@st.composite
def payloads(draw, msg_type: int) -> bytes:
    """A plausible payload for `msg_type`: right size and layout, random field values."""
    t = msg_type
    if t == MsgType.HELLO:
        return struct.pack("<BB", draw(u8), draw(u8))
    if t == MsgType.CONFIGURE:
        rate = draw(st.one_of(st.floats(allow_nan=True), st.floats(5e3, 250e3)))
        return struct.pack("<dBBHB", rate, draw(u8), draw(u8), draw(u16), draw(u8))
    if t == MsgType.SET_LIMITS:
        return struct.pack("<ffff", *(draw(st.one_of(f32s, volts)) for _ in range(4)))
    if t == MsgType.LOAD_WAVEFORM:
        n = draw(st.integers(0, 40))
        return struct.pack("<II", draw(st.one_of(u32, st.integers(1, 64))),
                           draw(st.one_of(u32, st.integers(0, 64)))) + draw(
            st.binary(min_size=2 * n, max_size=2 * n))
    if t == MsgType.COMMIT_WAVEFORM:
        return struct.pack("<II", draw(u32), draw(u32))
    if t == MsgType.ARM:
        return struct.pack("<BBBBI", draw(st.integers(0, 3)), draw(st.integers(0, 3)),
                           draw(st.integers(0, 3)), draw(st.integers(0, 3)),
                           draw(st.one_of(u32, st.integers(0, 5000))))
    if t == MsgType.FETCH:
        return struct.pack("<II", draw(st.one_of(u32, st.integers(0, 100))),
                           draw(st.one_of(u32, st.integers(0, 100))))
    if t == MsgType.STREAM_WRITE:
        n = draw(st.integers(0, 40))
        return struct.pack("<Q", draw(st.one_of(u64, st.integers(0, 100)))) + draw(
            st.binary(min_size=2 * n, max_size=2 * n))
    if t == MsgType.CREDIT:
        return struct.pack("<I", draw(u32))
    if t == MsgType.RESET:
        return struct.pack("<Q", draw(u64))
    return draw(st.one_of(st.just(b""), st.binary(max_size=24)))


@st.composite
def mutated_frames(draw) -> tuple[bytes, int]:
    """(wire bytes, nominal frame count): a valid frame of any type, mutated."""
    msg_type = draw(st.one_of(st.sampled_from(REQUEST_TYPES), u8))
    seq = draw(st.one_of(st.just(None), u16))  # None: the seq the target expects
    flags = draw(st.sampled_from([0, 0, 1, 0xFE]))
    payload = draw(payloads(msg_type))
    ops = draw(st.lists(mutation, min_size=0, max_size=4))
    return msg_type, seq, flags, payload, ops


def wire_of(target: RawTarget, spec: tuple, rng: random.Random) -> bytes:
    msg_type, seq, flags, payload, ops = spec
    if seq is None:
        seq = target.seq
    content = frame_content(msg_type, seq, payload[:4096], flags)
    return mutate(content, ops, rng)


# ------------------------------------------------------------------------ fixtures


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    # the fuzzing checks the protocol, not the plant: a point-mass lever makes the plant the
    # target builds at every RESET (one per example) ~2x cheaper than the default beam lever
    cfg = tmp_path_factory.mktemp("fuzz") / "point_mass.toml"
    cfg.write_text('[cantilever]\nmodel = "point_mass"\n')
    with emulate("--tcp", "127.0.0.1:0", "--clock", "freerun", "--config", str(cfg)) as (url,
                                                                                       proc):
        yield url, proc


@pytest.fixture(scope="module")
def target(served):
    url, proc = served
    t = RawTarget(url, proc)
    t.hello()
    yield t
    t.close()


FUZZ = settings(deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                       HealthCheck.function_scoped_fixture])

# ------------------------------------------------------------------------ (a) random bytes


def _nonzero(data: bytes) -> bytes:
    return data.replace(b"\x00", b"\x01")


random_bytes = st.one_of(
    st.binary(max_size=600),  # zeros wherever they fall
    st.binary(max_size=600).map(_nonzero),  # no delimiter at all
    st.lists(st.binary(max_size=80).map(_nonzero), max_size=12).map(b"\x00".join),
    # longer than any frame without a delimiter: OVERSIZED, discarded to the next 0x00
    st.tuples(st.integers(MAX_ENCODED - 2, 2 * MAX_ENCODED), st.integers(0, 2**32)).map(
        lambda a: _nonzero(random.Random(a[1]).randbytes(a[0])) + b"\x00"),
)


@settings(FUZZ, max_examples=300)
@given(chunks=st.lists(random_bytes, min_size=1, max_size=3))
def test_random_bytes_never_break_the_target(target, chunks):
    for chunk in chunks:
        target.send(chunk)
    check_target(target)


# ------------------------------------------------------------------------ (b) mutated frames


@settings(FUZZ, max_examples=350)
@given(specs=st.lists(mutated_frames(), min_size=1, max_size=8), salt=st.integers(0, 2**32))
def test_mutated_frames_never_break_the_target(target, specs, salt):
    rng = random.Random(salt)
    target.hello()
    wire = b"".join(wire_of(target, spec, rng) for spec in specs)
    target.send(wire, frames=len(specs))
    check_target(target)
    # a mutated frame may have been executed (valid CRC, expected seq): leave a clean target
    _restore(target)


def _restore(target: RawTarget) -> None:
    target.hello()
    target.request(Reset(0), timeout=10.0)
    reply = target.request(SetLimits(FULL_LIMITS))
    assert not isinstance(reply, ErrorReply), reply


FULL_LIMITS = Limits(AO_RANGE[0], AO_RANGE[1], 2 * AO_RANGE[1], 10.0)


# ------------------------------------------------------------------------ (c) random requests


def _limits_in(limits: Limits, lo: float = -10.0, hi: float = 10.0) -> bool:
    return lo <= limits.ao_min_v < limits.ao_max_v <= hi


@st.composite
def waveform_codes(draw, max_len: int = 2 * MAX_CHUNK_SAMPLES + 50) -> np.ndarray:
    """A random walk in AO codes: mostly gentle (accepted), sometimes with a jump."""
    n = draw(st.integers(1, max_len))
    rng = np.random.default_rng(draw(st.integers(0, 2**32)))
    step = draw(st.sampled_from([0, 3, 30, 300, 3000]))
    start = draw(st.integers(-32768, 32767))
    walk = start + np.cumsum(rng.integers(-step, step + 1, n))
    codes = np.clip(walk, -32768, 32767).astype(np.int16)
    if draw(st.booleans()) and n > 1:  # one wild sample
        codes[draw(st.integers(0, n - 1))] = draw(st.integers(-32768, 32767))
    return codes


sane_limits = st.tuples(
    st.floats(-10.0, 0.0, width=32), st.floats(0.0, 10.0, width=32).filter(lambda v: v > 0),
    st.floats(0.0009765625, 2.0, width=32), st.floats(0.5, 10.0, width=32))
wild_limits = st.tuples(
    st.one_of(volts, f32s), st.one_of(volts, f32s),
    st.one_of(st.floats(2.0**-13, 25.0, width=32), f32s),
    st.one_of(st.floats(0.125, 12, width=32), f32s))

limits_values = st.one_of(sane_limits, wild_limits)

ops = st.one_of(
    st.tuples(st.just("limits"), limits_values),
    # whole runs, so that the sequences reach ARMED / RUNNING / DONE often
    st.tuples(st.just("finite_run"), waveform_codes(), st.one_of(st.integers(1, 6000), u32)),
    st.tuples(st.just("stream_run"), st.lists(waveform_codes(1500), min_size=1, max_size=4),
              st.integers(0, 6000), st.integers(0, 8000)),
    st.tuples(st.just("configure"), st.one_of(st.floats(5e3, 250e3), st.floats()), u8, u8,
              st.one_of(st.integers(0, 2100), u16), st.integers(0, 8)),
    st.tuples(st.just("waveform"), waveform_codes(), st.booleans()),  # bool: correct CRC
    st.tuples(st.just("load"), st.one_of(st.integers(1, 64), u32),
              st.one_of(st.integers(0, 64), u32), st.binary(min_size=2, max_size=64)),
    st.tuples(st.just("commit"), st.one_of(st.integers(1, 64), u32), u32),
    st.tuples(st.just("arm"), st.integers(0, 2), st.integers(0, 2), st.integers(0, 2),
              st.integers(0, 2), st.one_of(st.integers(0, 6000), u32)),
    st.tuples(st.just("start")),
    st.tuples(st.just("stop")),
    st.tuples(st.just("reset"), u64),
    st.tuples(st.just("stream"), st.one_of(st.none(), u64), waveform_codes(300)),
    st.tuples(st.just("credit"), st.one_of(st.integers(0, 5000), u32)),
    st.tuples(st.just("fetch"), st.one_of(st.integers(0, 3000), u32),
              st.one_of(st.integers(0, 3000), u32)),
)


@dataclass
class Model:
    """What the host knows of the target: enough to judge every accepted request."""

    limits: Limits
    hold: int = 0
    hold_limits: Limits | None = None  # limits in force when a run produced the hold
    staging: np.ndarray | None = None
    staged: int = 0
    waveform: np.ndarray | None = None
    last_written: int = 0
    next_write: int = 0
    finite_last: int | None = None  # code a complete finite run must leave held
    accepted: dict[str, int] = field(default_factory=lambda: ACCEPTED)


def _ok(reply: Message) -> bool:
    return not isinstance(reply, ErrorReply)


def run_op(target: RawTarget, model: Model, op: tuple) -> None:
    """Send one request of `op` (several for "waveform") and check what the target accepted."""
    kind = op[0]
    if kind == "finite_run":
        run_op(target, model, ("waveform", op[1], True))
        run_op(target, model, ("arm", RunMode.FINITE, 0, 0, 0, op[2]))
        run_op(target, model, ("start",))
    elif kind == "stream_run":
        chunks, n, credit = op[1:]
        run_op(target, model, ("arm", RunMode.CONTINUOUS, 0, 0, 0, n))
        for codes in chunks:
            run_op(target, model, ("stream", None, codes))
        run_op(target, model, ("credit", credit))
        run_op(target, model, ("start",))
    elif kind == "limits":
        reply = target.request(SetLimits(Limits(*op[1])))
        if _ok(reply):
            lim = reply.limits
            assert all(np.isfinite(lim.values())) and _limits_in(lim), f"accepted {lim}"
            assert lim.ao_slew_v_per_sample > 0 and lim.deflection_max_v > 0, lim
            model.limits = lim
    elif kind == "configure":
        target.request(Configure(op[1], op[2], op[3], op[4], op[5]))
    elif kind == "waveform":
        codes, good_crc = op[1], op[2]
        for offset in range(0, len(codes), MAX_CHUNK_SAMPLES):
            chunk = codes[offset:offset + MAX_CHUNK_SAMPLES]
            if not _ok(_load(target, model, len(codes), offset, chunk)):
                return
        crc = waveform_crc32(codes) ^ (0 if good_crc else 1)
        _commit(target, model, len(codes), crc)
    elif kind == "load":
        _load(target, model, op[1], op[2], np.frombuffer(op[3][: len(op[3]) // 2 * 2], "<i2"))
    elif kind == "commit":
        _commit(target, model, op[1], op[2])
    elif kind == "arm":
        mode, trigger, edge, line, n = op[1:]
        reply = target.request(Arm(mode, trigger, edge, line, n), timeout=5.0)
        if isinstance(reply, ArmReply):
            model.accepted["ARM"] = model.accepted.get("ARM", 0) + 1
            if mode == RunMode.FINITE:
                wave = model.waveform
                assert wave is not None, "finite ARM accepted without a committed waveform"
                played = np.resize(wave, min(n, len(wave) + 1))
                bad = first_limit_violation(played, model.limits, AO_RANGE,
                                            previous_code=model.hold)
                assert bad is None, f"ARM accepted: played sample {bad} breaks {model.limits}"
                model.finite_last = int(wave[(n - 1) % len(wave)])
            model.hold_limits = model.limits
            model.last_written = model.hold
            model.next_write = reply.start_counter
    elif kind == "stream":
        counter = model.next_write if op[1] is None else op[1]
        codes = op[2]
        reply = target.request(StreamWrite(counter, codes))
        if _ok(reply):
            model.accepted["STREAM_WRITE"] = model.accepted.get("STREAM_WRITE", 0) + 1
            bad = first_limit_violation(codes, model.limits, AO_RANGE,
                                        previous_code=model.last_written)
            assert bad is None, f"STREAM_WRITE accepted: sample {bad} breaks {model.limits}"
            model.last_written = int(codes[-1])
            model.next_write = reply.next_counter
    elif kind == "start":
        target.request(Start())
    elif kind == "stop":
        target.request(Stop(), timeout=10.0)
    elif kind == "reset":
        if _ok(target.request(Reset(op[1]), timeout=10.0)):
            model.staging, model.staged, model.waveform = None, 0, None
    elif kind == "credit":
        target.request(Credit(op[1]))
    elif kind == "fetch":
        target.request(Fetch(op[1], op[2]), timeout=10.0)


def _load(target: RawTarget, model: Model, total: int, offset: int, codes: np.ndarray):
    reply = target.request(LoadWaveform(total, offset, codes))
    if _ok(reply):
        if offset == 0:
            model.staging, model.staged = np.zeros(total, np.int16), 0
        model.staging[offset:offset + len(codes)] = codes
        model.staged = max(model.staged, offset + len(codes))
        model.waveform = None
        assert reply.received_samples == model.staged, (reply, model.staged)
    return reply


def _commit(target: RawTarget, model: Model, total: int, crc: int) -> None:
    reply = target.request(CommitWaveform(total, crc))
    if _ok(reply):
        model.accepted["COMMIT"] = model.accepted.get("COMMIT", 0) + 1
        wave = model.staging
        assert wave is not None and len(wave) == total == model.staged, "commit of what?"
        assert waveform_crc32(wave) == crc, "COMMIT accepted with a wrong CRC"
        bad = first_limit_violation(wave, model.limits, AO_RANGE)
        assert bad is None, f"COMMIT accepted: sample {bad} breaks {model.limits}"
        model.waveform = wave
        model.staging, model.staged = None, 0
    elif reply.code in (0x0208, 0x0206):  # CHECKSUM_MISMATCH, LIMIT_VIOLATION discard it
        model.staging, model.staged = None, 0


def check_hold(target: RawTarget, model: Model) -> StatusReply:
    """STATUS: a hold value produced by a run lies within the limits of that run."""
    status = target.request(Status())
    assert status.limits == model.limits, (status.limits, model.limits)
    if (status.state == TargetState.DONE and status.mode == RunMode.FINITE
            and status.samples_captured == status.n_samples):
        assert status.ao_hold_code == model.finite_last, (
            f"a complete finite run holds {status.ao_hold_code}, its last sample was "
            f"{model.finite_last}")
    if status.ao_hold_code != model.hold:
        if status.state in (TargetState.IDLE,) and status.sample_counter == 0:
            assert status.ao_hold_code == 0, "RESET must hold code 0"
            model.hold_limits = None
        else:
            lim = model.hold_limits
            assert lim is not None, f"hold changed to {status.ao_hold_code} without a run"
            assert hold_within(status.ao_hold_code, lim), (
                f"AO hold code {status.ao_hold_code} ({hold_volts(status.ao_hold_code):.4f} V)"
                f" outside the limits of its run {lim}")
        model.hold = status.ao_hold_code
    return status


@settings(FUZZ, max_examples=250)
@given(seq=st.lists(ops, min_size=1, max_size=14))
def test_random_requests_never_break_the_limits(target, seq):
    _restore(target)
    model = Model(limits=FULL_LIMITS)
    check_hold(target, model)
    for op in seq:
        run_op(target, model, op)
        check_hold(target, model)
    target.request(Stop(), timeout=10.0)  # a run still going ends; its hold is judged too
    check_hold(target, model)
    check_target(target, strict_hold=False)
    _restore(target)


def test_the_fuzzing_reached_every_check(target):
    """The examples above got past framing into the handlers: the fuzzer is not blind."""
    print(f"errors by code {target.errors}; accepted {ACCEPTED}")
    for code in ("BAD_COBS", "BAD_CRC", "TRUNCATED", "OVERSIZED", "BAD_MAGIC", "BAD_LENGTH",
                 "OUT_OF_ORDER_SEQ", "BAD_STATE", "OUT_OF_RANGE", "LIMIT_VIOLATION",
                 "CHECKSUM_MISMATCH", "UNKNOWN_TYPE"):
        assert target.errors.get(code, 0) > 0, f"no {code} provoked: {target.errors}"
    for name in ("COMMIT", "ARM", "STREAM_WRITE"):
        assert ACCEPTED.get(name, 0) > 0, f"no {name} accepted: {ACCEPTED}"


def test_set_limits_keeps_the_held_value_inside(target):
    """A finite run leaves AO holding 2 V; limits of [-1, 1] V must not be put in force."""
    _restore(target)
    codes = np.linspace(0, 6554, 100).astype(np.int16)  # 0 V .. 2 V in 20 mV steps
    assert _ok(target.request(LoadWaveform(len(codes), 0, codes)))
    assert _ok(target.request(CommitWaveform(len(codes), waveform_crc32(codes))))
    assert _ok(target.request(Arm(RunMode.FINITE, 0, 0, 0, len(codes))))
    assert _ok(target.request(Start()))
    deadline = time.monotonic() + 10.0
    while target.request(Status()).state == TargetState.RUNNING:
        assert time.monotonic() < deadline, "a 100-sample run did not end"
        time.sleep(0.01)
    assert target.request(Status()).ao_hold_code == 6554
    try:
        reply = target.request(SetLimits(Limits(-1.0, 1.0, 1.0, 10.0)))
        assert isinstance(reply, ErrorReply), f"accepted: {reply}"
        assert reply.code == ErrorCode.LIMIT_VIOLATION
        check_target(target)
    finally:
        _restore(target)


@pytest.mark.parametrize("rate", [9_999.0, 10e3, 15e3, 20_200.0, 25e3, 200e3, 200_001.0])
def test_configure_low_rates_follow_the_advertised_range(target, rate):
    """IDENTIFY's range is the clock's (20 MHz / 100..2000): inside it CONFIGURE answers the
    nearest producible rate, outside it OUT_OF_RANGE; never INTERNAL."""
    target.hello()
    ident = target.request(Identify())
    assert (ident.sample_rate_min_hz, ident.sample_rate_max_hz) == (10e3, 200e3)
    reply = target.request(Configure(rate, 0, 0, 1000, 1))
    try:
        if not ident.sample_rate_min_hz <= rate <= ident.sample_rate_max_hz:
            assert isinstance(reply, ErrorReply) and reply.code == ErrorCode.OUT_OF_RANGE
        else:
            assert not isinstance(reply, ErrorReply), reply
            assert reply.sample_rate_hz == 20e6 / round(20e6 / rate)
    finally:
        target.request(Configure(50e3, 0, 0, 1000, 1))


# ------------------------------------------------------------------------ host-side decoder


@settings(FUZZ, max_examples=300)
@given(chunks=st.lists(st.one_of(random_bytes, st.binary(max_size=64)), max_size=12),
       bound=st.sampled_from([MAX_ENCODED, 64, 11]))
def test_frame_decoder_never_raises_and_stays_bounded(chunks, bound):
    decoder = FrameDecoder(max_encoded=bound)
    for chunk in chunks:
        out = decoder.feed(chunk)
        assert all(isinstance(item, Frame | ProtocolError) for item in out)
        assert 0 <= decoder.buffered <= bound
    # whatever came before, a delimiter resynchronises: the next valid frame decodes
    frame = encode_frame(MsgType.STATUS, 7, b"")
    if len(frame) - 1 <= bound:
        out = decoder.feed(b"\x00" + frame)
        assert out and out[-1] == Frame(MsgType.STATUS, 7, 0, b""), out

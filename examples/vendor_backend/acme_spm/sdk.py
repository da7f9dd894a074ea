"""Stand-in for the ACME SPM-1 vendor SDK ("libacmedaq" and its Python wrapper).

Nothing in this module knows spmdaq. It is what a vendor already ships: its own names
(`download`, `arm`, `run`, `upload`, `push`, `allow`, `read_block`), its own units (AO and AI in
volts, inputs channel-major), its own states and exceptions, and its own safety checks, which
the instrument applies whatever the host did before. `acme_spm.backend` translates it to the
spmdaq `Backend` contract.

The simulated instrument (``AcmeDaq``) is a tip pressed on a hard sample: the AO drive reaches
the piezo after `LATENCY_SAMPLES` converter delays, the piezo is first order (corner
`PIEZO_CORNER_HZ`), and the deflection and z sensor read it through fixed gains plus seeded
Gaussian noise, quantised by 16-bit converters on +/-10 V. The instrument's sample clock runs
in a worker thread while a run is active: ``pace="freerun"`` computes as fast as possible and
waits for the host when streaming (never under- or overflows), ``pace="realtime"`` keeps the
real sample rate and aborts a stream the host does not keep fed or drained.
"""

from __future__ import annotations

import math
import re
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.signal import lfilter

MODEL = "ACME SPM-1"
FIRMWARE = "2.3.1"
BASE_CLOCK_HZ = 10e6  # sample clock = base clock / integer divisor
RATE_MIN_HZ, RATE_MAX_HZ = 1e3, 200e3
LATENCY_SAMPLES = 3  # AO sample n first shows in AI sample n + 3
MAX_BUFFER_SAMPLES = 1 << 20  # longest AO buffer and longest finite capture
FIFO_SAMPLES = 1 << 16  # AO FIFO of a continuous run
AI_DEPTH_SAMPLES = 1 << 16  # AI buffer of a continuous run
MAX_BLOCK_SAMPLES = 4096
TRIGGER_LINES = 2
FULL_SCALE_V = 10.0  # every converter: 16 bits on +/-FULL_SCALE_V
LSB_V = 2 * FULL_SCALE_V / 65536
OUTPUT = "PZT"
INPUTS = ("DEFL", "ZSENS")
CHUNK_SAMPLES = 1000  # samples the run engine computes at a time

PIEZO_CORNER_HZ = 2000.0
DEFL_GAIN = 0.8  # V of deflection per V of drive (tip on a hard sample)
ZSENS_GAIN = 0.5  # V of z sensor per V of drive

_SERIAL = re.compile(r"ACME-\d+")


class AcmeError(Exception):
    """Base of every SDK error."""


class AcmeNotFound(AcmeError):
    """No instrument with that serial number."""


class AcmeClosed(AcmeError):
    """The session was closed (or the instrument went away)."""


class AcmeStateError(AcmeError):
    """Call not allowed in the instrument's current state (`state`)."""

    def __init__(self, message: str, state: str):
        super().__init__(message)
        self.state = state


class AcmeRangeError(AcmeError):
    """An argument is outside what the instrument supports."""


class AcmeBusy(AcmeError):
    """The AO FIFO has only `free` samples of room; retry later."""

    def __init__(self, message: str, free: int):
        super().__init__(message)
        self.free = free


class AcmeLimitError(AcmeError):
    """Refused by the instrument's protection: sample `index` (`volts` V) breaks `rule`."""

    def __init__(self, index: int, volts: float, rule: str):
        super().__init__(f"protection refuses AO sample {index} ({volts:.4f} V): {rule}")
        self.index = index
        self.volts = volts
        self.rule = rule


class AcmeAbort(AcmeError):
    """The instrument aborted the run: `reason` ('deflection', 'overflow', 'underrun',
    'internal') at sample counter `counter`."""

    def __init__(self, reason: str, counter: int, message: str):
        super().__init__(message)
        self.reason = reason
        self.counter = counter


@dataclass(frozen=True)
class Protection:
    """Instrument-side safety settings: AO window (V), max AO step (V/sample), deflection
    trip level (|V| above it aborts the run)."""

    ao_lo: float = -FULL_SCALE_V
    ao_hi: float = FULL_SCALE_V
    max_step: float = 2 * FULL_SCALE_V
    defl_max: float = FULL_SCALE_V


@dataclass(frozen=True)
class AcmeStatus:
    """Snapshot from `AcmeDaq.poll()`. Times in seconds, voltages in V."""

    state: str  # 'idle', 'loaded', 'armed', 'running', 'done', 'aborted'
    continuous: bool
    faults: frozenset[str]  # abort reasons seen since the last reboot
    counter: int
    start_counter: int
    acquired: int
    n_samples: int
    chunk_time_min: float
    chunk_time_mean: float
    chunk_time_max: float
    late_chunks: int
    backlog: int
    queued: int
    allowance: int
    hold_volts: float
    protection: Protection


@dataclass(frozen=True)
class AcmeBlock:
    """AI samples of a continuous run: counter of the first, volts (inputs, k), what is left."""

    counter: int
    volts: np.ndarray
    backlog: int
    queued: int


def quantise(volts: np.ndarray) -> np.ndarray:
    """Volts as a 16-bit +/-FULL_SCALE_V converter reports them (rounded, saturated)."""
    return np.clip(np.rint(volts / LSB_V), -32768, 32767) * LSB_V


class _Plant:
    """Delay line -> first-order piezo -> deflection and z sensor readings (volts)."""

    def __init__(self, rate: float, seed: int, noise_v: float):
        self.noise_v = noise_v
        self.rng = np.random.default_rng(seed)
        self.set_rate(rate)
        self.settle(0.0)

    def set_rate(self, rate: float) -> None:
        self.pole = math.exp(-2 * math.pi * PIEZO_CORNER_HZ / rate)  # exact ZOH, first order

    def settle(self, hold: float) -> None:
        """AO held at `hold` V long enough for the piezo to be at rest there."""
        self.delay = np.full(LATENCY_SAMPLES, float(hold))
        self.zi = np.array([self.pole * hold])

    def step(self, ao: np.ndarray) -> np.ndarray:
        """Readings (len(INPUTS), len(ao)) in volts for drive `ao` (V)."""
        line = np.concatenate([self.delay, ao])
        self.delay = line[len(ao):]
        piezo, self.zi = lfilter([1 - self.pole], [1, -self.pole], line[:len(ao)], zi=self.zi)
        noise = self.rng.standard_normal((len(ao), len(INPUTS))).T * self.noise_v
        return quantise(np.vstack([DEFL_GAIN * piezo, ZSENS_GAIN * piezo]) + noise)


def first_violation(volts: np.ndarray, prot: Protection, previous: float | None
                    ) -> tuple[int, str] | None:
    """(index, rule) of the first sample `prot` forbids; the step into sample 0 is checked
    against `previous` (V) unless it is None."""
    outside = np.flatnonzero((volts < prot.ao_lo) | (volts > prot.ao_hi))
    steps = np.abs(np.diff(volts, prepend=volts[0] if previous is None else previous))
    steep = np.flatnonzero(steps > prot.max_step)
    i = min(outside[:1].tolist() + steep[:1].tolist(), default=None)
    if i is None:
        return None
    if outside.size and outside[0] == i:
        return i, f"outside [{prot.ao_lo:g}, {prot.ao_hi:g}] V"
    return i, f"step {steps[i]:.4f} V > {prot.max_step:g} V/sample"


class AcmeDaq:
    """One ACME SPM-1 session. Thread-safe: every method may be called from any thread;
    only `read_block` blocks (up to its timeout) and it never blocks the others."""

    model = MODEL
    firmware = FIRMWARE

    def __init__(self, serial: str, *, seed: int = 0, noise_v: float = 1e-3,
                 pace: str = "freerun"):
        if not _SERIAL.fullmatch(serial):
            raise AcmeNotFound(f"no ACME instrument with serial {serial!r} (expected ACME-<n>)")
        if pace not in ("freerun", "realtime"):
            raise AcmeRangeError(f"pace must be 'freerun' or 'realtime', not {pace!r}")
        if not (math.isfinite(noise_v) and noise_v >= 0):
            raise AcmeRangeError(f"noise_v must be >= 0 V, not {noise_v!r}")
        self.serial = serial
        self.pace = pace
        self.noise_v = float(noise_v)
        self._cond = threading.Condition()
        self._closed = False
        self._worker: threading.Thread | None = None
        self._rate = 50e3
        self._inputs: tuple[int, ...] = (0,)
        self._block = 1000
        self._protection = Protection()
        self._lines = [False] * TRIGGER_LINES
        self._power_up(seed)

    # ---------------------------------------------------------------- session

    @classmethod
    def open(cls, serial: str, **kwargs) -> AcmeDaq:
        """Connect to the instrument `serial` (the simulator accepts any 'ACME-<n>')."""
        return cls(serial, **kwargs)

    def close(self) -> None:
        """End the session (halts a run). Idempotent."""
        if self._closed:
            return
        self._stop_worker()
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def reboot(self, seed: int = 0) -> None:
        """Halt, clear buffers, faults and counter (to 0), AO to 0 V, reseed the noise.
        Rate, inputs, block size and protection are kept."""
        self._check_open()
        self._stop_worker()
        with self._cond:
            self._power_up(seed)
            self._cond.notify_all()

    def _power_up(self, seed: int) -> None:
        self._plant = _Plant(self._rate, int(seed), self.noise_v)
        self._state = "idle"
        self._faults: set[str] = set()
        self._counter = 0
        self._hold = 0.0
        self._buffer: np.ndarray | None = None
        self._reset_run(continuous=False, n=0, trigger=None)

    def _reset_run(self, *, continuous: bool, n: int, trigger: tuple[int, bool] | None) -> None:
        self._continuous = continuous
        self._n = n
        self._trigger = trigger
        self._start = self._counter
        self._acquired = 0
        self._halt = False
        self._abort_info: AcmeAbort | None = None
        self._abort_reported = False
        self._capture = np.zeros((len(self._inputs), n if not continuous else 0))
        self._fifo: deque[np.ndarray] = deque()
        self._queued = 0
        self._written = 0
        self._last_pushed = self._hold
        self._ai: deque[np.ndarray] = deque()
        self._backlog = 0
        self._delivered = 0
        self._allowance = 0
        self._times = [math.inf, 0.0, 0.0, 0]  # min, max, sum, count of chunk compute times
        self._late = 0

    def _check_open(self) -> None:
        if self._closed:
            raise AcmeClosed(f"{self.serial}: session closed")

    def _require(self, *states: str, what: str) -> None:
        self._check_open()
        if self._state not in states:
            raise AcmeStateError(f"{what} needs state {'/'.join(states)}, instrument is "
                                 f"{self._state}", self._state)

    # ---------------------------------------------------------------- setup

    def set_rate(self, hz: float) -> float:
        """Sample clock (Hz), coerced to base clock / integer divisor; returns the actual."""
        with self._cond:
            self._require("idle", "loaded", "done", what="set_rate")
            if not (math.isfinite(hz) and RATE_MIN_HZ <= hz <= RATE_MAX_HZ):
                raise AcmeRangeError(f"rate {hz!r} Hz outside [{RATE_MIN_HZ:g}, "
                                     f"{RATE_MAX_HZ:g}] Hz")
            self._rate = BASE_CLOCK_HZ / max(1, round(BASE_CLOCK_HZ / hz))
            self._plant.set_rate(self._rate)
            self._leave_done()
            return self._rate

    def select_inputs(self, names: Sequence[str]) -> tuple[str, ...]:
        """Inputs to acquire (DEFL always); rows of every capture follow INPUTS order."""
        with self._cond:
            self._require("idle", "loaded", "done", what="select_inputs")
            unknown = sorted(set(names) - set(INPUTS))
            if unknown or "DEFL" not in names:
                raise AcmeRangeError(f"inputs {list(names)}: must include DEFL, known {INPUTS}")
            self._inputs = tuple(i for i, name in enumerate(INPUTS) if name in names)
            self._leave_done()
            return tuple(INPUTS[i] for i in self._inputs)

    def set_block(self, samples: int) -> None:
        """Samples per block handed out by `read_block`."""
        with self._cond:
            self._require("idle", "loaded", "done", what="set_block")
            if not 1 <= samples <= MAX_BLOCK_SAMPLES:
                raise AcmeRangeError(f"block {samples} outside 1..{MAX_BLOCK_SAMPLES}")
            self._block = int(samples)

    def set_protection(self, prot: Protection) -> Protection:
        """Install the instrument's own safety limits; returns those in force."""
        with self._cond:
            self._require("idle", "loaded", "done", what="set_protection")
            vals = (prot.ao_lo, prot.ao_hi, prot.max_step, prot.defl_max)
            if not (all(math.isfinite(v) for v in vals)
                    and -FULL_SCALE_V <= prot.ao_lo < prot.ao_hi <= FULL_SCALE_V
                    and prot.max_step > 0 and prot.defl_max > 0):
                raise AcmeRangeError(f"bad protection {prot}: need -{FULL_SCALE_V:g} <= ao_lo "
                                     f"< ao_hi <= {FULL_SCALE_V:g}, max_step > 0, defl_max > 0")
            self._protection = Protection(*map(float, vals))
            return self._protection

    @property
    def protection(self) -> Protection:
        return self._protection

    def _leave_done(self) -> None:
        if self._state == "done":  # the last capture is dropped
            self._state = "loaded" if self._buffer is not None else "idle"

    # ---------------------------------------------------------------- finite runs

    def download(self, buffer: np.ndarray) -> None:
        """Store the AO buffer (V) of a finite run, after checking it against the protection."""
        volts = np.array(buffer, dtype=np.float64)
        with self._cond:
            self._require("idle", "loaded", "done", what="download")
            if volts.ndim != 1 or not 1 <= len(volts) <= MAX_BUFFER_SAMPLES:
                raise AcmeRangeError(f"buffer must be 1-D with 1..{MAX_BUFFER_SAMPLES} samples")
            if not np.all(np.isfinite(volts)):
                raise AcmeRangeError("buffer holds non-finite volts")
            self._buffer = None
            self._state = "idle"
            bad = first_violation(volts, self._protection, None)
            if bad is not None:
                raise AcmeLimitError(bad[0], float(volts[bad[0]]), bad[1])
            self._buffer = volts
            self._state = "loaded"

    def arm(self, n: int, *, continuous: bool = False, trigger_line: int | None = None,
            falling: bool = False) -> int:
        """Prepare a run of `n` samples (continuous: n = 0 runs until halt). Starts on `run()`,
        or on an edge of input `trigger_line`. Returns the counter of the run's first sample."""
        with self._cond:
            if continuous:
                self._require("idle", "loaded", "done", what="arm (continuous)")
            else:
                self._require("loaded", "done", what="arm (finite)")
                if self._buffer is None:
                    raise AcmeStateError("arm (finite) needs a downloaded buffer", self._state)
            top = (1 << 32) - 1 if continuous else MAX_BUFFER_SAMPLES
            if not (0 if continuous else 1) <= n <= top:
                raise AcmeRangeError(f"n = {n} outside the run length the instrument supports")
            if trigger_line is not None and not 0 <= trigger_line < TRIGGER_LINES:
                raise AcmeRangeError(f"trigger line {trigger_line} outside 0..{TRIGGER_LINES - 1}")
            if not continuous:
                played = self._buffer
                if n > len(played):  # cyclic: the wrap step is played too
                    played = np.concatenate([played, played[:1]])
                bad = first_violation(played, self._protection, self._hold)
                if bad is not None:
                    i = bad[0] % len(self._buffer)
                    raise AcmeLimitError(i, float(self._buffer[i]), bad[1] + " (as played)")
            trigger = None if trigger_line is None else (trigger_line, falling)
            self._reset_run(continuous=continuous, n=int(n), trigger=trigger)
            self._state = "armed"
            return self._start

    def run(self) -> int:
        """Software start of an armed run; returns its first counter."""
        with self._cond:
            self._require("armed", what="run")
            if self._trigger is not None:
                raise AcmeStateError("run() on a run armed for a trigger line", self._state)
            self._launch()
            return self._start

    def set_line(self, line: int, level: bool) -> None:
        """Drive digital input `line` (the simulator's stand-in for a TTL cable)."""
        with self._cond:
            self._check_open()
            if not 0 <= line < TRIGGER_LINES:
                raise AcmeRangeError(f"line {line} outside 0..{TRIGGER_LINES - 1}")
            old, self._lines[line] = self._lines[line], bool(level)
            if self._state == "armed" and self._trigger is not None:
                want_line, falling = self._trigger
                if line == want_line and old != level and bool(level) != falling:
                    self._launch()

    def halt(self) -> None:
        """Running -> done (capture kept); armed -> loaded/idle; otherwise nothing."""
        with self._cond:
            self._check_open()
            if self._state == "armed":
                self._state = "loaded" if self._buffer is not None else "idle"
                return
        self._stop_worker()

    def poll(self) -> AcmeStatus:
        with self._cond:
            self._check_open()
            t_min, t_max, t_sum, count = self._times
            return AcmeStatus(
                self._state, self._continuous, frozenset(self._faults), self._counter,
                self._start, self._acquired, self._n, t_min if count else 0.0,
                t_sum / count if count else 0.0, t_max, self._late, self._backlog,
                self._queued, self._allowance, self._hold, self._protection)

    def upload(self, first: int = 0, count: int | None = None) -> tuple[int, np.ndarray]:
        """Finite capture: (counter of sample `first`, volts (inputs, count)); count None =
        everything acquired from `first`. Allowed while running (the part so far)."""
        with self._cond:
            self._require("running", "done", "aborted", what="upload")
            if self._continuous:
                raise AcmeStateError("upload: a continuous run is read with read_block",
                                     self._state)
            count = self._acquired - first if count is None else count
            if first < 0 or count < 0 or first + count > self._acquired:
                raise AcmeRangeError(f"upload [{first}, {first + count}) past the "
                                     f"{self._acquired} samples acquired")
            return self._start + first, self._capture[:, first:first + count].copy()

    # ---------------------------------------------------------------- continuous runs

    def push(self, buffer: np.ndarray) -> int:
        """Queue AO volts for the armed/running continuous run (checked against the
        protection, the first push against the held value). Returns samples pushed so far."""
        volts = np.array(buffer, dtype=np.float64)
        with self._cond:
            self._require("armed", "running", what="push")
            if not self._continuous:
                raise AcmeStateError("push needs a continuous run", self._state)
            if volts.ndim != 1 or not len(volts) or not np.all(np.isfinite(volts)):
                raise AcmeRangeError("push needs a non-empty 1-D array of finite volts")
            if self._n and self._written + len(volts) > self._n:
                raise AcmeRangeError(f"push past the end of the {self._n}-sample run")
            free = FIFO_SAMPLES - self._queued
            if len(volts) > free:
                raise AcmeBusy(f"AO FIFO has room for {free} samples", free)
            bad = first_violation(volts, self._protection, self._last_pushed)
            if bad is not None:
                raise AcmeLimitError(bad[0], float(volts[bad[0]]), bad[1])
            self._fifo.append(volts)
            self._queued += len(volts)
            self._written += len(volts)
            self._last_pushed = float(volts[-1])
            self._cond.notify_all()
            return self._written

    def allow(self, samples: int) -> int:
        """Let `read_block` hand out `samples` more AI samples; returns the allowance."""
        with self._cond:
            self._check_open()
            if samples < 0:
                raise AcmeRangeError("allowance grant must be >= 0")
            self._allowance = min(self._allowance + int(samples), (1 << 32) - 1)
            self._cond.notify_all()
            return self._allowance

    def read_block(self, timeout: float) -> AcmeBlock | None:
        """Next AI block of a continuous run: `block` samples, or the remainder once the run
        ended. None after `timeout` s, or at once when nothing more can come. After an abort
        the samples acquired before it come first, then AcmeAbort is raised (once)."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                self._check_open()
                ended = self._state in ("done", "aborted")
                k = min(self._block, self._backlog, self._allowance)
                if self._continuous and k > 0 and (k == self._block or ended):
                    return self._pop_block(k)
                if ended and self._backlog == 0:
                    if (self._continuous and self._abort_info is not None
                            and not self._abort_reported):
                        self._abort_reported = True
                        raise self._abort_info
                    return None
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)

    def _pop_block(self, k: int) -> AcmeBlock:
        parts, need = [], k
        while need:
            head = self._ai[0]
            if head.shape[1] <= need:
                parts.append(self._ai.popleft())
                need -= head.shape[1]
            else:
                parts.append(head[:, :need])
                self._ai[0] = head[:, need:]
                need = 0
        first = self._start + self._delivered
        self._delivered += k
        self._backlog -= k
        self._allowance -= k
        self._cond.notify_all()  # a freerun clock may be waiting for room
        return AcmeBlock(first, np.concatenate(parts, axis=1), self._backlog, self._queued)

    # ---------------------------------------------------------------- the sample clock

    def _launch(self) -> None:
        """armed -> running (lock held): start the sample clock thread."""
        self._state = "running"
        self._plant.settle(self._hold)
        target = self._clock_stream if self._continuous else self._clock_finite
        self._worker = threading.Thread(target=self._clock, args=(target,),
                                        name=f"acme-{self.serial}", daemon=True)
        self._worker.start()

    def _stop_worker(self) -> None:
        with self._cond:
            worker = self._worker
            if worker is None:
                return
            self._halt = True
            self._cond.notify_all()
        if worker is not threading.current_thread():
            worker.join()
        with self._cond:
            self._worker = None
            if self._state == "running":
                self._state = "done"
            self._cond.notify_all()

    def _clock(self, body) -> None:
        self._t0 = time.perf_counter()
        try:
            body()
        except Exception as exc:  # a bug in the engine must not leave the run 'running'
            with self._cond:
                self._abort("internal", self._counter, f"engine failure: {exc!r}")
        with self._cond:
            if self._state == "running":
                self._state = "done"
            self._cond.notify_all()

    def _due(self, sample: int) -> float:
        """perf_counter time at which run sample `sample` is output (realtime pace)."""
        return self._t0 + sample / self._rate

    def _compute(self, ao: np.ndarray) -> np.ndarray:
        t = time.perf_counter()
        rows = self._plant.step(ao)[list(self._inputs)]
        dt = time.perf_counter() - t
        with self._cond:
            s = self._times
            s[0], s[1], s[2], s[3] = min(s[0], dt), max(s[1], dt), s[2] + dt, s[3] + 1
        return rows

    def _trip(self, rows: np.ndarray) -> int | None:
        over = np.flatnonzero(np.abs(rows[0]) > self._protection.defl_max)
        return int(over[0]) if over.size else None

    def _clock_finite(self) -> None:
        ao = np.resize(self._buffer, self._n)
        for i0 in range(0, self._n, CHUNK_SAMPLES):
            if self._halt:
                return
            if self.pace == "realtime":
                time.sleep(max(0.0, self._due(i0) - time.perf_counter()))
            drive = ao[i0:i0 + CHUNK_SAMPLES]
            rows = self._compute(drive)
            bad = self._trip(rows)
            keep = rows.shape[1] if bad is None else bad + 1
            with self._cond:
                self._capture[:, i0:i0 + keep] = rows[:, :keep]
                self._acquired += keep
                self._counter += keep
                self._hold = float(drive[keep - 1])
                if bad is not None:
                    self._abort("deflection", self._counter - 1, "deflection over the limit")
                    return

    def _clock_stream(self) -> None:
        realtime = self.pace == "realtime"
        while True:
            with self._cond:
                done = self._acquired
                remaining = self._n - done if self._n else CHUNK_SAMPLES
                if remaining <= 0 or self._halt:
                    return
                want = min(CHUNK_SAMPLES, remaining)
                short = False
                if realtime:  # the clock does not wait: what is queued by then is played
                    due = self._due(done + want)
                    while self._queued < want and not self._halt:
                        left = due - time.perf_counter()
                        if left <= 0:
                            short = True
                            break
                        self._cond.wait(left)
                    want = min(want, self._queued)
                    if short and not want:
                        self._abort("underrun", self._counter, "AO FIFO ran empty")
                        return
                else:  # freerun: play what is queued, wait for AO and for AI room
                    while (not self._queued or self._backlog + min(want, self._queued)
                           > AI_DEPTH_SAMPLES) and not self._halt:
                        self._cond.wait(0.5)
                    want = min(want, self._queued)
                if self._halt:
                    return
                drive = self._take(want)
            if realtime:
                lag = time.perf_counter() - self._due(done)
                self._late += lag > want / self._rate
                time.sleep(max(0.0, -lag))
            rows = self._compute(drive)
            bad = self._trip(rows)
            keep = rows.shape[1] if bad is None else bad + 1
            with self._cond:
                room = AI_DEPTH_SAMPLES - self._backlog
                overflow = keep > room
                keep = min(keep, room)
                if keep:
                    self._ai.append(rows[:, :keep])
                    self._backlog += keep
                    self._acquired += keep
                    self._counter += keep
                    self._hold = float(drive[keep - 1])
                self._cond.notify_all()
                if overflow:
                    self._abort("overflow", self._counter, "AI buffer overflow")
                    return
                if bad is not None:
                    self._abort("deflection", self._counter - 1, "deflection over the limit")
                    return
                if short:
                    self._abort("underrun", self._counter, "AO FIFO ran empty")
                    return

    def _take(self, n: int) -> np.ndarray:
        parts, need = [], n
        while need:
            head = self._fifo[0]
            if len(head) <= need:
                parts.append(self._fifo.popleft())
                need -= len(head)
            else:
                parts.append(head[:need])
                self._fifo[0] = head[need:]
                need = 0
        self._queued -= n
        return np.concatenate(parts)

    def _abort(self, reason: str, counter: int, text: str) -> None:
        """End the run as aborted (lock held); AO keeps its last output value."""
        self._faults.add(reason)
        self._state = "aborted"
        self._abort_info = AcmeAbort(reason, int(counter), f"{self.serial}: {text} at sample "
                                     f"counter {counter}")
        self._cond.notify_all()

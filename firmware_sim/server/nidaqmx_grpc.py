"""An emulated NI DAQ device behind NI's own protocol: the NiDAQmx service of NI's gRPC Device
Server, for the subset the `nidaqmx://` backend (and a plain nidaqmx-python script) uses.

The device ``Dev1`` has one analog output ``ao0`` (the piezo drive) and two analog inputs
``ai0`` (deflection) and ``ai1`` (z sensor). Every task drives the SAME `TargetCore`, engine
and plant as the spmdaq-protocol links (pty, TCP, shared memory): an AO task with an AI task on
``/Dev1/ao/SampleClock`` and ``/Dev1/ao/StartTrigger`` is one finite or continuous run of the
core, so AI sample n is converted on the very clock edge that updates AO sample n. What an NI
card does and this device does too:

* task names (``_unnamedTask<N>`` when none is given; a duplicate name is -200089), channel
  strings ``Dev1/ai0:1``, ``Dev1/ai0, Dev1/ai1``, ranges checked against the converter's;
* sample clock coerced to what the 20 MHz timebase divides down to (`SampClk.Rate` reads back
  the actual rate), finite (AO buffer regenerated cyclically when shorter than the run) and
  continuous (regeneration disallowed: the host feeds AO as it plays) tasks;
* AI on the AO sample clock and start trigger; an AI task on its own clock acquires with the AO
  held; AO started by a digital edge on ``/Dev1/PFI0`` (the stage controller's TTL output);
* the AI anti-alias filter as the channel attributes AI.Lowpass.Enable (0x1802) and
  AI.Lowpass.CutoffFreq (0x1803), from ``daq.ai_filter_hz`` (read-only);
* ResetDevice: plant power-cycled (power-up sample rate) and reseeded with the call's
  ``spmdaq-noise-seed`` metadata (the spmdaq backend's seed), else the configured noise.seed;
* reads grouped by channel or by scan, timeouts, and errors with DAQmx's documented numbers
  as ``DaqError`` on the client: -200279 (continuous AI read too late: samples overwritten),
  -200284 (read timeout), -200290 (AO ran out of samples with regeneration disallowed),
  -200560 (wait timeout), -200088 (no such task), -200089, -200170, -200077, -200479, -200524,
  -200452 (an AI attribute asked of an AO task).

Every other method of the service answers UNIMPLEMENTED (the base servicer). Volts at this
boundary are the converter's codes times one LSB (16 bits on the channel range).
"""

from __future__ import annotations

import collections
import functools
import re
import threading
import time
from concurrent import futures
from dataclasses import dataclass, field

import grpc
import numpy as np
from nidaqmx._stubs import nidaqmx_pb2 as pb
from nidaqmx._stubs import nidaqmx_pb2_grpc as pb_grpc
from session_pb2 import Session

from firmware_sim.config import Config
from firmware_sim.server.core import AO_FIFO, BASE_CLOCK_HZ, Connection, TargetCore
from spmdaq.protocol import (
    Arm,
    BusyError,
    CommitWaveform,
    Configure,
    Credit,
    Data,
    ErrorCode,
    ErrorReply,
    FaultFlags,
    FrameDecoder,
    ProtocolError,
    Reset,
    RunMode,
    Start,
    Stop,
    StreamWrite,
    TargetState,
    TriggerEdge,
    TriggerSource,
    decode_message,
    waveform_chunks,
    waveform_crc32,
)

# DAQmx constants (values as in NI-DAQmx's headers and nidaqmx.constants)
CHAN_AI, CHAN_AO = 10100, 10102
USAGE_VOLTAGE = 10322
MODE_FINITE, MODE_CONTINUOUS = 10178, 10123
EDGE_RISING, EDGE_FALLING = 10280, 10171
REGEN_ALLOW, REGEN_DONT_ALLOW = 10097, 10158
GROUP_BY_CHANNEL, GROUP_BY_SCAN = 0, 1
TASK_ABORT = 6
DRIVER_VERSION = (24, 8, 0)  # the NI-DAQmx API level this emulation follows

# DAQmx error codes and their documented messages
ERRORS = {
    -200010: "Finite acquisition or generation has been stopped before the requested number "
             "of samples were acquired or generated.",
    -200077: "Requested value is not a supported value for this property.",
    -200088: "Task specified is invalid or does not exist.",
    -200089: "Task name specified conflicts with an existing task name.",
    -200170: "Physical channel specified does not exist on this device.",
    -200279: "The application is not able to keep up with the hardware acquisition. "
             "Attempted to read samples that are no longer available.",
    -200284: "Some or all of the samples requested have not yet been acquired.",
    -200290: "The generation has stopped to prevent the regeneration of old samples. Your "
             "application was unable to write samples to the background buffer fast enough "
             "to prevent old samples from being regenerated.",
    -200292: "Some or all of the samples to write could not be written to the buffer yet.",
    -200462: "Generation cannot be started, because the output buffer is empty.",
    -200479: "Specified operation cannot be performed while the task is running.",
    -200524: "Write cannot be performed, because the number of channels in the data does not "
             "match the number of channels in the task.",
    -200560: "Wait Until Done did not indicate that the task was done within the specified "
             "timeout.",
    -200473: "Read cannot be performed when the task is not running or committed.",
    -200452: "Specified property is not supported by the device or is not applicable to the "
             "task.",
    -201003: "Device cannot be accessed.",
}

SEED_METADATA = "spmdaq-noise-seed"  # ResetDevice metadata: the plant's noise seed (emulator)
DEFAULT_AI_BUFFER = 1 << 20  # samples per channel of a continuous AI task's host buffer
ATTR = {  # attribute ids this device answers
    "task_name": 0x1276, "channel_names": 0x1273, "num_chans": 0x2181, "task_devices": 0x230E,
    "task_complete": 0x1274, "chan_type": 0x187F, "ai_meas_type": 0x0695,
    "ao_output_type": 0x1108, "chan_min": (0x17DE, 0x1187), "chan_max": (0x17DD, 0x1186),
    "channels_to_read": 0x1823, "avail": 0x1223, "read_num_chans": 0x217B,
    "write_num_chans": 0x217E, "default_read": 0x31E8,
    "read_all_avail": 0x1215, "total_acquired": 0x192A, "samp_clk_rate": 0x1344,
    "samp_quant_mode": 0x1300, "samp_quant_per_chan": 0x1310, "regen_mode": 0x1453,
    "in_buf": 0x186C, "out_buf": 0x186D, "product_type": 0x0631, "serial_num": 0x0632,
    "ai_max_rate": 0x298C, "ai_min_rate": 0x298E, "ao_max_rate": 0x2997, "ao_min_rate": 0x2998,
    "dev_names": 0x193B, "ai_phys": 0x231E, "ao_phys": 0x231F,
    "ai_lowpass_enable": 0x1802, "ai_lowpass_cutoff": 0x1803,  # DAQmx_AI_Lowpass_*
}
VERSION_ATTRS = {0x1272: DRIVER_VERSION[0], 0x1923: DRIVER_VERSION[1],
                 0x2F22: DRIVER_VERSION[2]}


class DaqmxError(Exception):
    """A DAQmx error: negative code with its documented message plus a detail."""

    def __init__(self, code: int, detail: str = "", samps_read: int | None = None):
        text = ERRORS.get(code, "NI-DAQmx error.")
        super().__init__(f"{text}\n{detail}" if detail else text)
        self.code = code
        self.samps_read = samps_read


def _enum(req, name: str) -> int:
    """Value of a proto `name`/`name_raw` oneof (DAQmx enums share their raw numbers)."""
    kind = req.WhichOneof(f"{name}_enum")
    return int(getattr(req, kind)) if kind else 0


def expand_channels(spec: str, device: str) -> list[str]:
    """``Dev1/ai0:1, Dev1/ai3`` -> ['Dev1/ai0', 'Dev1/ai1', 'Dev1/ai3'] (physical names)."""
    names = []
    for part in (p.strip() for p in spec.split(",")):
        if not part:
            continue
        m = re.fullmatch(r"/?([^/]+)/([a-z]+)(\d+)(?::(\d+))?", part, flags=re.IGNORECASE)
        if m is None:
            raise DaqmxError(-200170, f"Physical Channel: {part}")
        dev, kind, a, b = m.group(1), m.group(2).lower(), int(m.group(3)), m.group(4)
        if dev != device:
            raise DaqmxError(-200170, f"Device: {dev} (this device is {device})")
        last = a if b is None else int(b)
        step = 1 if last >= a else -1
        names += [f"{dev}/{kind}{i}" for i in range(a, last + step, step)]
    return names


@dataclass
class _Run:
    """One run of the core as an NI acquisition sees it (finite capture or pushed stream)."""

    finite: bool
    mask: int
    n: int
    captured_final: int | None = None  # frozen when the core moves on to another run
    error: int = 0  # DAQmx code the generation ended with (AO side), 0 = none
    ended: bool = False
    capture: np.ndarray | None = None  # the core's capture array, kept once frozen


@dataclass
class _Task:
    name: str
    kind: str = ""  # 'ai' or 'ao' once it has channels
    channels: list[int] = field(default_factory=list)  # physical indices
    names: list[str] = field(default_factory=list)  # virtual channel names
    ranges: list[tuple[float, float]] = field(default_factory=list)
    rate: float = 0.0
    clock: str = "onboard"  # 'onboard' or 'ao' (AI on /DEV/ao/SampleClock)
    mode: int = MODE_FINITE
    samps_per_chan: int = 1000
    start_trigger: str = ""  # '', 'ao' or 'pfi0'
    trigger_edge: int = EDGE_RISING
    regen: int = REGEN_ALLOW
    buf_size: int = 0
    read_all_avail: bool = False
    state: str = "idle"  # idle, armed, running, done
    ao_data: list[np.ndarray] = field(default_factory=list)  # AO volts written, not played
    run: _Run | None = None
    read_pos: int = 0
    stream: collections.deque = field(default_factory=collections.deque)  # AI code rows
    streamed: int = 0  # rows received into `stream`
    overflowed: bool = False


class _StreamConn(Connection):
    """Receives what the core sends to its arming host: pushed DATA and async ERRORs."""

    def __init__(self, device: EmulatedNiDevice):
        super().__init__(self._receive, "nidaqmx")
        self.device = device
        self.decoder = FrameDecoder()

    def _receive(self, data: bytes) -> None:
        for frame in self.decoder.feed(data):
            if isinstance(frame, ProtocolError):
                continue
            msg = decode_message(frame)
            if isinstance(msg, Data):
                self.device._on_data(np.frombuffer(msg.codes, np.int16))
            elif isinstance(msg, ErrorReply):
                self.device._on_abort(int(msg.code))


def _daqmx(method):
    """Run a servicer method; a DaqmxError becomes NI's status + trailing `ni-error`."""

    @functools.wraps(method)
    def wrapper(self, request, context):
        try:
            return method(self, request, context)
        except DaqmxError as exc:
            meta = [("ni-error", str(exc.code))]
            if exc.samps_read is not None:
                meta.append(("ni-samps-per-chan-read", str(exc.samps_read)))
            context.set_trailing_metadata(tuple(meta))
            context.abort(grpc.StatusCode.UNKNOWN, str(exc))
    return wrapper


class EmulatedNiDevice(pb_grpc.NiDAQmxServicer):
    """The NiDAQmx service over one `TargetCore` (device `device`). Thread-safe."""

    def __init__(self, core: TargetCore, device: str = "Dev1", *, serial: int = 0x5D0001,
                 reset_seed: int = 0):
        self.core = core
        self.device = device
        self.serial = serial
        self.reset_seed = reset_seed
        self.lock = threading.RLock()  # never held while waiting; taken before core.lock
        self.tasks: dict[str, _Task] = {}
        self._unnamed = 0
        self._run: _Run | None = None
        self._stream_task: _Task | None = None
        self._data_lock = threading.Lock()  # the core's run thread delivers under this only
        self._data_cond = threading.Condition(self._data_lock)
        self.conn = _StreamConn(self)
        lsb = (core.ai_range[1] - core.ai_range[0]) / 65536
        self.ai_lsb = lsb
        self.ao_lsb = (core.ao_range[1] - core.ao_range[0]) / 65536

    # ---------------------------------------------------------------- helpers

    def _task(self, session) -> _Task:
        task = self.tasks.get(session.name)
        if task is None:
            raise DaqmxError(-200088, f"Task Name: {session.name}")
        return task

    def _core(self, msg):
        """Execute one spmdaq request on the core, as a link would (its handler, locked)."""
        core = self.core
        with core.lock:
            return core._HANDLERS[type(msg)](core, msg, self.conn)

    def _check_idle(self, task: _Task) -> None:
        if task.state in ("armed", "running"):
            raise DaqmxError(-200479, f"Task Name: {task.name}")

    def _captured(self, run: _Run) -> int:
        if run.captured_final is not None:
            return run.captured_final
        with self.core.lock:
            return self.core.captured

    def _run_over(self, run: _Run) -> bool:
        if run.ended or run.captured_final is not None:
            return True
        if run is not self._run:
            return True
        with self.core.lock:
            return self.core.state in (TargetState.DONE, TargetState.FAULT, TargetState.IDLE,
                                       TargetState.LOADED)

    def _column(self, run: _Run, chan: int) -> int:
        return bin(run.mask & ((1 << chan) - 1)).count("1")

    def _freeze_run(self) -> None:
        """The core is about to start another run: keep what the current one captured."""
        run = self._run
        if run is not None and run.captured_final is None:
            with self.core.lock:
                run.captured_final = self.core.captured
                run.capture = self.core.capture
                run.ended = True
                if self.core.state == TargetState.FAULT:  # an NI card keeps no latched fault
                    self.core.state = TargetState.DONE
                    self.core.fault = FaultFlags.NONE

    def _on_data(self, rows: np.ndarray) -> None:
        with self._data_cond:
            task = self._stream_task
            if task is None or task.state != "running" or task.overflowed:
                return
            n_cols = bin(task.run.mask).count("1") if task.run else 1
            rows = rows.reshape(-1, n_cols)
            room = task.buf_size - (task.streamed - task.read_pos)
            if len(rows) > room:  # the host did not read in time: DAQmx overwrites
                task.overflowed = True
            task.stream.append(rows)
            task.streamed += len(rows)
            self._data_cond.notify_all()

    def _on_abort(self, code: int) -> None:
        run = self._run
        if run is not None:
            run.error = -200290 if code == ErrorCode.STREAM_UNDERRUN else -200010
            run.ended = True
        with self._data_cond:
            self._data_cond.notify_all()

    # ---------------------------------------------------------------- system and device

    @_daqmx
    def GetSystemInfoAttributeUInt32(self, request, context):
        attr = _enum(request, "attribute")
        if attr not in VERSION_ATTRS:
            raise DaqmxError(-200077, f"System attribute 0x{attr:x}")
        return pb.GetSystemInfoAttributeUInt32Response(value=VERSION_ATTRS[attr])

    @_daqmx
    def GetSystemInfoAttributeString(self, request, context):
        if _enum(request, "attribute") != ATTR["dev_names"]:
            raise DaqmxError(-200077, "System attribute")
        return pb.GetSystemInfoAttributeStringResponse(value=self.device)

    def GetErrorString(self, request, context):
        return pb.GetErrorStringResponse(error_string=ERRORS.get(request.error_code, ""))

    def _device(self, name: str) -> None:
        if name != self.device:
            raise DaqmxError(-200220 if name else -201003, f"Device Specified: {name}")

    @_daqmx
    def GetDeviceAttributeString(self, request, context):
        self._device(request.device_name)
        attr = _enum(request, "attribute")
        values = {ATTR["product_type"]: "SPMDAQ-SIM (emulated NI device)",
                  ATTR["ai_phys"]: f"{self.device}/ai0, {self.device}/ai1",
                  ATTR["ao_phys"]: f"{self.device}/ao0"}
        if attr not in values:
            raise DaqmxError(-200077, f"Device attribute 0x{attr:x}")
        return pb.GetDeviceAttributeStringResponse(value=values[attr])

    @_daqmx
    def GetDeviceAttributeUInt32(self, request, context):
        self._device(request.device_name)
        if _enum(request, "attribute") != ATTR["serial_num"]:
            raise DaqmxError(-200077, "Device attribute")
        return pb.GetDeviceAttributeUInt32Response(value=self.serial)

    @_daqmx
    def GetDeviceAttributeDouble(self, request, context):
        self._device(request.device_name)
        attr = _enum(request, "attribute")
        core = self.core
        values = {ATTR["ai_max_rate"]: core.rate_max, ATTR["ai_min_rate"]: core.rate_min,
                  ATTR["ao_max_rate"]: core.rate_max, ATTR["ao_min_rate"]: core.rate_min}
        if attr not in values:
            raise DaqmxError(-200077, f"Device attribute 0x{attr:x}")
        return pb.GetDeviceAttributeDoubleResponse(value=values[attr])

    @_daqmx
    def ResetDevice(self, request, context):
        """Power-cycle: tasks on the device aborted, plant at rest, noise reseeded with the
        call's ``spmdaq-noise-seed`` metadata (the spmdaq backend's reset seed) or, without
        it (a plain nidaqmx-python client), the configured `noise.seed`."""
        self._device(request.device_name)
        seed = self.reset_seed
        for key, value in context.invocation_metadata() or ():
            if key == SEED_METADATA:
                try:
                    seed = int(value)
                except ValueError:
                    raise DaqmxError(-200077, f"{SEED_METADATA}: {value!r} is no integer") \
                        from None
                if not 0 <= seed < 2**64:
                    raise DaqmxError(-200077, f"{SEED_METADATA}: {seed} outside 0..2^64-1")
        with self.lock:
            for task in self.tasks.values():
                self._stop(task)
            self._freeze_run()
            self._core(Reset(seed))
            self._run = None
        return pb.ResetDeviceResponse()

    # ---------------------------------------------------------------- tasks and channels

    @_daqmx
    def CreateTask(self, request, context):
        with self.lock:
            name = request.session_name
            if not name:
                name = f"_unnamedTask<{self._unnamed}>"
                self._unnamed += 1
            if name in self.tasks:
                raise DaqmxError(-200089, f"Task Name: {name}")
            self.tasks[name] = _Task(name)
        return pb.CreateTaskResponse(task=Session(name=name), new_session_initialized=True)

    @_daqmx
    def ClearTask(self, request, context):
        with self.lock:
            task = self._task(request.task)
            self._stop(task)
            del self.tasks[task.name]
        return pb.ClearTaskResponse()

    def _add_channels(self, request, kind: str) -> None:
        with self.lock:
            task = self._task(request.task)
            self._check_idle(task)
            if task.kind and task.kind != kind:
                raise DaqmxError(-200077, "AI and AO channels cannot share one task")
            phys = expand_channels(request.physical_channel, self.device)
            rng = self.core.ai_range if kind == "ai" else self.core.ao_range
            n_phys = 2 if kind == "ai" else 1
            lo, hi = request.min_val, request.max_val
            if not rng[0] <= lo < hi <= rng[1]:
                raise DaqmxError(-200077, f"Requested range [{lo:g}, {hi:g}] V; the device "
                                 f"has [{rng[0]:g}, {rng[1]:g}] V")
            for name in phys:
                m = re.fullmatch(rf"{re.escape(self.device)}/{kind}(\d+)", name)
                if m is None or int(m.group(1)) >= n_phys:
                    raise DaqmxError(-200170, f"Physical Channel: {name}")
                chan = int(m.group(1))
                if chan in task.channels:
                    raise DaqmxError(-200077, f"Physical Channel {name} twice in the task")
                assign = request.name_to_assign_to_channel
                task.channels.append(chan)
                task.names.append(assign if assign and len(phys) == 1 else name)
                task.ranges.append(rng)
            task.kind = kind

    @_daqmx
    def CreateAIVoltageChan(self, request, context):
        self._add_channels(request, "ai")
        return pb.CreateAIVoltageChanResponse()

    @_daqmx
    def CreateAOVoltageChan(self, request, context):
        self._add_channels(request, "ao")
        return pb.CreateAOVoltageChanResponse()

    @_daqmx
    def GetTaskAttributeString(self, request, context):
        task = self._task(request.task)
        attr = _enum(request, "attribute")
        if attr == ATTR["task_name"]:
            return pb.GetTaskAttributeStringResponse(value=task.name)
        if attr == ATTR["channel_names"]:
            return pb.GetTaskAttributeStringResponse(value=", ".join(task.names))
        if attr == ATTR["task_devices"]:
            return pb.GetTaskAttributeStringResponse(value=self.device if task.names else "")
        raise DaqmxError(-200077, f"Task attribute 0x{attr:x}")

    @_daqmx
    def GetTaskAttributeUInt32(self, request, context):
        task = self._task(request.task)
        attr = _enum(request, "attribute")
        if attr == ATTR["num_chans"]:
            return pb.GetTaskAttributeUInt32Response(value=len(task.names))
        raise DaqmxError(-200077, f"Task attribute 0x{attr:x}")

    def _chan_subset(self, task: _Task, spec: str) -> list[int]:
        if not spec.strip():
            return list(range(len(task.names)))
        wanted = [s.strip() for s in spec.split(",")]
        out = []
        for w in wanted:
            names = [w] if w in task.names else expand_channels(w, self.device)
            for n in names:
                if n not in task.names:
                    raise DaqmxError(-200170, f"Channel Name: {n}")
                out.append(task.names.index(n))
        return out

    @_daqmx
    def GetChanAttributeInt32(self, request, context):
        task = self._task(request.task)
        self._chan_subset(task, request.channel)
        attr = _enum(request, "attribute")
        if attr == ATTR["chan_type"]:
            value = CHAN_AI if task.kind == "ai" else CHAN_AO
        elif attr in (ATTR["ai_meas_type"], ATTR["ao_output_type"]):
            value = USAGE_VOLTAGE
        else:
            raise DaqmxError(-200077, f"Channel attribute 0x{attr:x}")
        return pb.GetChanAttributeInt32Response(value_raw=value)

    def _ai_filter_hz(self, task: _Task, attr: int) -> float:
        """The AI anti-alias filter's corner (Hz; 0 = none): the emulator's
        `daq.ai_filter_hz`, the same on every AI channel (a fixed filter, not settable)."""
        if task.kind != "ai":
            raise DaqmxError(-200452, f"Property: 0x{attr:x}; the task has no AI channels")
        return float(self.core.engine.power_up_config["daq.ai_filter_hz"])

    @_daqmx
    def GetChanAttributeBool(self, request, context):
        task = self._task(request.task)
        self._chan_subset(task, request.channel)
        attr = _enum(request, "attribute")
        if attr != ATTR["ai_lowpass_enable"]:
            raise DaqmxError(-200077, f"Channel attribute 0x{attr:x}")
        return pb.GetChanAttributeBoolResponse(value=self._ai_filter_hz(task, attr) > 0)

    @_daqmx
    def GetChanAttributeDouble(self, request, context):
        task = self._task(request.task)
        idx = self._chan_subset(task, request.channel)
        attr = _enum(request, "attribute")
        if attr == ATTR["ai_lowpass_cutoff"]:
            return pb.GetChanAttributeDoubleResponse(value=self._ai_filter_hz(task, attr))
        if attr in ATTR["chan_min"]:
            return pb.GetChanAttributeDoubleResponse(value=task.ranges[idx[0]][0])
        if attr in ATTR["chan_max"]:
            return pb.GetChanAttributeDoubleResponse(value=task.ranges[idx[0]][1])
        raise DaqmxError(-200077, f"Channel attribute 0x{attr:x}")

    # ---------------------------------------------------------------- timing and triggers

    def _coerce_rate(self, rate: float) -> float:
        core = self.core
        if not core.rate_min <= rate <= core.rate_max:
            raise DaqmxError(-200077, f"Property: DAQmx_SampClk_Rate; Requested: {rate:g}; "
                             f"Possible: {core.rate_min:g} .. {core.rate_max:g}")
        return BASE_CLOCK_HZ / max(1, round(BASE_CLOCK_HZ / rate))

    @_daqmx
    def CfgSampClkTiming(self, request, context):
        with self.lock:
            task = self._task(request.task)
            self._check_idle(task)
            source = request.source.strip().lstrip("/")
            if source in ("", "OnboardClock"):
                clock = "onboard"
            elif source.lower() in (f"{self.device}/ao/sampleclock".lower(), "ao/sampleclock"):
                clock = "ao"
                if task.kind == "ao":
                    raise DaqmxError(-200077, "an AO task cannot use its own sample clock "
                                     "as an external source")
            else:
                raise DaqmxError(-200077, f"Property: DAQmx_SampClk_Src; Requested: "
                                 f"{request.source}; Possible: OnboardClock, "
                                 f"/{self.device}/ao/SampleClock")
            mode = _enum(request, "sample_mode")
            if mode not in (MODE_FINITE, MODE_CONTINUOUS):
                raise DaqmxError(-200077, "Property: DAQmx_SampQuant_SampMode")
            if request.samps_per_chan < 1 and mode == MODE_FINITE:
                raise DaqmxError(-200077, "Property: DAQmx_SampQuant_SampPerChan")
            task.rate = self._coerce_rate(request.rate)
            task.clock = clock
            task.mode = mode
            task.samps_per_chan = int(request.samps_per_chan)
        return pb.CfgSampClkTimingResponse()

    @_daqmx
    def GetTimingAttributeDouble(self, request, context):
        task = self._task(request.task)
        if _enum(request, "attribute") != ATTR["samp_clk_rate"]:
            raise DaqmxError(-200077, "Timing attribute")
        return pb.GetTimingAttributeDoubleResponse(value=task.rate)

    @_daqmx
    def GetTimingAttributeInt32(self, request, context):
        task = self._task(request.task)
        if _enum(request, "attribute") != ATTR["samp_quant_mode"]:
            raise DaqmxError(-200077, "Timing attribute")
        return pb.GetTimingAttributeInt32Response(value_raw=task.mode)

    @_daqmx
    def GetTimingAttributeUInt64(self, request, context):
        task = self._task(request.task)
        if _enum(request, "attribute") != ATTR["samp_quant_per_chan"]:
            raise DaqmxError(-200077, "Timing attribute")
        return pb.GetTimingAttributeUInt64Response(value=task.samps_per_chan)

    @_daqmx
    def CfgDigEdgeStartTrig(self, request, context):
        with self.lock:
            task = self._task(request.task)
            self._check_idle(task)
            src = request.trigger_source.strip().lstrip("/").lower()
            dev = self.device.lower()
            if src in (f"{dev}/ao/starttrigger", "ao/starttrigger") and task.kind == "ai":
                task.start_trigger = "ao"
            elif src in (f"{dev}/pfi0", "pfi0") and task.kind == "ao":
                task.start_trigger = "pfi0"
            else:
                raise DaqmxError(-200077, f"Property: DAQmx_DigEdge_StartTrig_Src; Requested: "
                                 f"{request.trigger_source}; Possible: /{self.device}/ao/"
                                 f"StartTrigger (AI tasks), /{self.device}/PFI0 (AO tasks)")
            task.trigger_edge = _enum(request, "trigger_edge") or EDGE_RISING
        return pb.CfgDigEdgeStartTrigResponse()

    @_daqmx
    def DisableStartTrig(self, request, context):
        with self.lock:
            task = self._task(request.task)
            self._check_idle(task)
            task.start_trigger = ""
        return pb.DisableStartTrigResponse()

    # ---------------------------------------------------------------- buffers and attributes

    @_daqmx
    def SetWriteAttributeInt32(self, request, context):
        task = self._task(request.task)
        if _enum(request, "attribute") != ATTR["regen_mode"]:
            raise DaqmxError(-200077, "Write attribute")
        value = _enum(request, "value")
        if value not in (REGEN_ALLOW, REGEN_DONT_ALLOW):
            raise DaqmxError(-200077, "Property: DAQmx_Write_RegenMode")
        task.regen = value
        return pb.SetWriteAttributeInt32Response()

    @_daqmx
    def GetWriteAttributeUInt32(self, request, context):
        task = self._task(request.task)
        if _enum(request, "attribute") != ATTR["write_num_chans"]:
            raise DaqmxError(-200077, "Write attribute")
        return pb.GetWriteAttributeUInt32Response(value=len(task.channels))

    @_daqmx
    def GetWriteAttributeInt32(self, request, context):
        task = self._task(request.task)
        if _enum(request, "attribute") != ATTR["regen_mode"]:
            raise DaqmxError(-200077, "Write attribute")
        return pb.GetWriteAttributeInt32Response(value_raw=task.regen)

    def _set_buffer(self, task: _Task, samples: int) -> None:
        self._check_idle(task)
        task.buf_size = int(samples)

    @_daqmx
    def CfgInputBuffer(self, request, context):
        self._set_buffer(self._task(request.task), request.num_samps_per_chan)
        return pb.CfgInputBufferResponse()

    @_daqmx
    def CfgOutputBuffer(self, request, context):
        self._set_buffer(self._task(request.task), request.num_samps_per_chan)
        return pb.CfgOutputBufferResponse()

    @_daqmx
    def SetBufferAttributeUInt32(self, request, context):
        if _enum(request, "attribute") not in (ATTR["in_buf"], ATTR["out_buf"]):
            raise DaqmxError(-200077, "Buffer attribute")
        self._set_buffer(self._task(request.task), request.value)
        return pb.SetBufferAttributeUInt32Response()

    @_daqmx
    def GetBufferAttributeUInt32(self, request, context):
        task = self._task(request.task)
        if _enum(request, "attribute") not in (ATTR["in_buf"], ATTR["out_buf"]):
            raise DaqmxError(-200077, "Buffer attribute")
        return pb.GetBufferAttributeUInt32Response(value=self._buf_size(task))

    def _buf_size(self, task: _Task) -> int:
        if task.buf_size:
            return task.buf_size
        return task.samps_per_chan if task.mode == MODE_FINITE else DEFAULT_AI_BUFFER

    @_daqmx
    def SetReadAttributeBool(self, request, context):
        task = self._task(request.task)
        if _enum(request, "attribute") != ATTR["read_all_avail"]:
            raise DaqmxError(-200077, "Read attribute")
        task.read_all_avail = bool(request.value)
        return pb.SetReadAttributeBoolResponse()

    @_daqmx
    def GetReadAttributeString(self, request, context):
        task = self._task(request.task)
        if _enum(request, "attribute") != ATTR["channels_to_read"]:
            raise DaqmxError(-200077, "Read attribute")
        return pb.GetReadAttributeStringResponse(value=", ".join(task.names))

    def _available(self, task: _Task) -> int:
        if task.run is None:
            return 0
        if task.run.finite:
            got = min(self._captured(task.run), task.samps_per_chan)
            return max(got - task.read_pos, 0)
        with self._data_lock:
            return task.streamed - task.read_pos

    @_daqmx
    def GetReadAttributeUInt32(self, request, context):
        task = self._task(request.task)
        attr = _enum(request, "attribute")
        if attr == ATTR["avail"]:
            return pb.GetReadAttributeUInt32Response(value=self._available(task))
        if attr == ATTR["read_num_chans"]:
            return pb.GetReadAttributeUInt32Response(value=len(task.channels))
        if attr == ATTR["default_read"]:
            if task.mode == MODE_FINITE and not task.read_all_avail:
                value = task.samps_per_chan
            else:
                value = self._available(task)
            return pb.GetReadAttributeUInt32Response(value=value)
        raise DaqmxError(-200077, f"Read attribute 0x{attr:x}")

    @_daqmx
    def GetReadAttributeUInt64(self, request, context):
        task = self._task(request.task)
        if _enum(request, "attribute") != ATTR["total_acquired"]:
            raise DaqmxError(-200077, "Read attribute")
        return pb.GetReadAttributeUInt64Response(value=task.read_pos + self._available(task))

    # ---------------------------------------------------------------- write

    def _to_codes(self, task: _Task, volts: np.ndarray) -> np.ndarray:
        lo, hi = task.ranges[0]
        bad = np.flatnonzero(~np.isfinite(volts) | (volts < lo) | (volts > hi))
        if bad.size:
            raise DaqmxError(-200077, f"AO sample {int(bad[0])} ({volts[bad[0]]:g} V) is "
                             f"outside the channel's range [{lo:g}, {hi:g}] V")
        return np.clip(np.floor(volts / self.ao_lsb + 0.5), -32768, 32767).astype(np.int16)

    @_daqmx
    def WriteAnalogF64(self, request, context):
        task = self._task(request.task)
        if task.kind != "ao":
            raise DaqmxError(-200077, "Write needs an AO task")
        data = np.asarray(request.write_array, dtype=np.float64)
        n = int(request.num_samps_per_chan)
        if data.size != n * len(task.channels):
            raise DaqmxError(-200524, f"Channels in task: {len(task.channels)}; samples: "
                             f"{data.size} for {n} per channel")
        codes = self._to_codes(task, data)  # one AO channel: layout does not matter
        if task.state != "running":
            with self.lock:
                regen = task.mode == MODE_FINITE or task.regen == REGEN_ALLOW
                if regen and not task.buf_size:
                    task.ao_data = [codes]  # the first write sizes (and fills) the buffer
                else:  # a configured buffer (or a stream) fills up write after write
                    held = sum(len(c) for c in task.ao_data)
                    if regen and held + len(codes) > task.buf_size:
                        task.ao_data = []  # a full buffer: the write starts it again
                    task.ao_data.append(codes)
            if request.auto_start:
                self._start(task)
            return pb.WriteAnalogF64Response(samps_per_chan_written=n)
        if task.run is None or task.run.finite:
            raise DaqmxError(-200479, f"Task Name: {task.name}")
        self._stream_write(task, codes, request.timeout)
        return pb.WriteAnalogF64Response(samps_per_chan_written=n)

    def _stream_write(self, task: _Task, codes: np.ndarray, timeout: float) -> None:
        deadline = time.monotonic() + (1e9 if timeout < 0 else timeout)
        i = 0
        while i < len(codes):
            run = task.run
            if run.error:
                raise DaqmxError(run.error, f"Task Name: {task.name}")
            with self.core.lock:
                free = AO_FIFO - self.core.ao_queued
                nxt = self.core.next_write
                if free > 0:
                    chunk = codes[i:i + min(free, 16384)]
                    try:
                        self._core(StreamWrite(nxt, chunk))
                        i += len(chunk)
                        continue
                    except BusyError:
                        pass
            if time.monotonic() > deadline:
                raise DaqmxError(-200292, f"Samples written: {i}")
            time.sleep(0.001)

    # ---------------------------------------------------------------- start, stop, wait

    @_daqmx
    def StartTask(self, request, context):
        self._start(self._task(request.task))
        return pb.StartTaskResponse()

    def _start(self, task: _Task) -> None:
        with self.lock:
            if task.state in ("armed", "running"):
                return  # DAQmx: starting a running task is a no-op
            if not task.kind:
                raise DaqmxError(-200077, "the task has no channels")
            if task.rate == 0.0:
                raise DaqmxError(-200077, "configure the sample clock first")
            task.read_pos = 0
            task.stream.clear()
            task.streamed = 0
            task.overflowed = False
            task.run = None
            if task.kind == "ai" and (task.clock == "ao" or task.start_trigger == "ao"):
                task.state = "armed"  # waits for the AO task's clock and start trigger
                return
            if task.kind == "ai":
                if task.mode != MODE_FINITE:
                    raise DaqmxError(-200077, "this device acquires AI continuously only on "
                                     f"/{self.device}/ao/SampleClock")
                hold = np.array([self.core._hold_code()], np.int16)
                self._begin(task.rate, hold, task.samps_per_chan, [task], None, finite=True)
                return
            self._start_ao(task)

    def _start_ao(self, task: _Task) -> None:
        if not task.ao_data:
            raise DaqmxError(-200462, f"Task Name: {task.name}")
        partners = [t for t in self.tasks.values() if t.kind == "ai" and t.state == "armed"]
        finite = task.mode == MODE_FINITE
        for p in partners:
            if (p.mode == MODE_FINITE) != finite:
                raise DaqmxError(-200077, "an AI task on the AO clock must have the AO "
                                 "task's sample mode")
        if not finite and task.regen != REGEN_DONT_ALLOW:
            raise DaqmxError(-200077, "Property: DAQmx_Write_RegenMode; this device "
                             "generates continuously only with regeneration disallowed")
        codes = np.concatenate(task.ao_data)
        task.ao_data = [] if not finite else task.ao_data
        n = task.samps_per_chan if finite else 0
        self._begin(task.rate, codes, n, partners, task, finite=finite)

    def _begin(self, rate: float, codes: np.ndarray, n: int, ai_tasks: list[_Task],
               ao_task: _Task | None, *, finite: bool) -> None:
        """One run of the core: configure, load or prefill, arm, start (lock held)."""
        mask = 1
        for t in ai_tasks:
            for c in t.channels:
                mask |= 1 << c
        self._freeze_run()
        core = self.core
        with core.lock:
            if core.state in (TargetState.ARMED, TargetState.RUNNING):
                raise DaqmxError(-200479, "the device's timing engine is in use by another "
                                 "task")
        block = 1000 if finite else 500
        try:
            self._core(Configure(rate, 0, 0, block, mask))
            if finite:
                for chunk in waveform_chunks(codes):
                    self._core(chunk)
                self._core(CommitWaveform(len(codes), waveform_crc32(codes)))
            pfi = ao_task is not None and ao_task.start_trigger == "pfi0"
            edge = (TriggerEdge.FALLING if ao_task is not None
                    and ao_task.trigger_edge == EDGE_FALLING else TriggerEdge.RISING)
            source = TriggerSource.DIGITAL_EDGE if pfi else TriggerSource.SOFTWARE
            run = _Run(finite=finite, mask=mask, n=n)
            self._run = run
            for t in [*ai_tasks, *([ao_task] if ao_task else [])]:
                t.run = run
                t.state = "running"
                if t.kind == "ai" and not finite:
                    t.buf_size = t.buf_size or DEFAULT_AI_BUFFER
            with self._data_cond:
                self._stream_task = ai_tasks[0] if ai_tasks and not finite else None
            self._core(Arm(RunMode.FINITE if finite else RunMode.CONTINUOUS, source, edge, 0,
                           n))
            if not finite:
                self._core(Credit(2**32 - 1))
                for i in range(0, len(codes), 16384):
                    self._core(StreamWrite(core.next_write, codes[i:i + 16384]))
            if not pfi:
                self._core(Start())
        except ProtocolError as exc:
            for t in [*ai_tasks, *([ao_task] if ao_task else [])]:
                t.state = "idle"
            raise DaqmxError(-200077, f"the device refused the run: {exc}") from None

    def _done(self, task: _Task) -> bool:
        if task.state not in ("running",) or task.run is None:
            return task.state != "armed"
        run = task.run
        if run.error:
            raise DaqmxError(run.error, f"Task Name: {task.name}")
        if task.kind == "ai" and task.overflowed:
            raise DaqmxError(-200279, f"Task Name: {task.name}")
        if not run.finite:
            return False
        return self._run_over(run) or self._captured(run) >= task.samps_per_chan

    @_daqmx
    def IsTaskDone(self, request, context):
        return pb.IsTaskDoneResponse(is_task_done=self._done(self._task(request.task)))

    @_daqmx
    def WaitUntilTaskDone(self, request, context):
        task = self._task(request.task)
        wait = request.time_to_wait
        deadline = time.monotonic() + (1e9 if wait < 0 else wait)
        while not self._done(task):
            if time.monotonic() > deadline:
                raise DaqmxError(-200560, f"Task Name: {task.name}")
            time.sleep(0.002)
        return pb.WaitUntilTaskDoneResponse()

    def _stop(self, task: _Task) -> None:
        """Stop `task` (lock held); stopping the AO task of a run stops the core's run."""
        run = task.run
        if task.state == "running" and run is not None and run is self._run:
            uses_clock = task.kind == "ao" or task.clock == "onboard"
            if uses_clock and not self._run_over(run):
                self._core(Stop())
            if uses_clock:
                self._freeze_run()
        if task.state == "running" and task.kind == "ai":
            with self._data_cond:
                if self._stream_task is task:
                    self._stream_task = None
        task.state = "idle" if task.state == "armed" else (
            "done" if task.state == "running" else task.state)

    @_daqmx
    def StopTask(self, request, context):
        with self.lock:
            task = self._task(request.task)
            self._stop(task)
        return pb.StopTaskResponse()

    @_daqmx
    def TaskControl(self, request, context):
        with self.lock:
            task = self._task(request.task)
            if _enum(request, "action") == TASK_ABORT:
                self._stop(task)
        return pb.TaskControlResponse()

    # ---------------------------------------------------------------- read

    @_daqmx
    def ReadAnalogF64(self, request, context):
        task = self._task(request.task)
        if task.kind != "ai":
            raise DaqmxError(-200077, "Read needs an AI task")
        if task.state == "idle" and task.run is None:
            raise DaqmxError(-200473, f"Task Name: {task.name}")
        n_ch = len(task.channels)
        want = int(request.num_samps_per_chan)
        if want < 0:  # -1: everything available (finite: the whole acquisition)
            want = (task.samps_per_chan - task.read_pos if task.mode == MODE_FINITE
                    and not task.read_all_avail else self._available(task))
        if want * n_ch > request.array_size_in_samps:
            raise DaqmxError(-200077, f"read array of {request.array_size_in_samps} for "
                             f"{want} samples x {n_ch} channels")
        timeout = request.timeout
        deadline = time.monotonic() + (1e9 if timeout < 0 else timeout)
        while True:
            if task.overflowed:
                raise DaqmxError(-200279, f"Task Name: {task.name}", samps_read=0)
            avail = self._available(task)
            if avail >= want:
                break
            if task.run is not None and task.run.finite and self._run_over(task.run) and (
                    self._captured(task.run) < task.samps_per_chan):
                raise DaqmxError(-200010, f"Task Name: {task.name}", samps_read=0)
            if task.mode == MODE_FINITE and task.read_pos + want > task.samps_per_chan:
                raise DaqmxError(-200284, f"{want} samples requested past the "
                                 f"{task.samps_per_chan} of this finite task", samps_read=0)
            if time.monotonic() >= deadline:
                raise DaqmxError(-200284, f"Samples available: {avail}; requested: {want}",
                                 samps_read=0)
            if task.run is None or task.run.finite:
                time.sleep(0.002)
            else:
                with self._data_cond:
                    if task.streamed - task.read_pos < want and not task.overflowed:
                        self._data_cond.wait(min(0.05, max(deadline - time.monotonic(),
                                                           0.001)))
        rows = self._take_rows(task, want)
        cols = [self._column(task.run, c) for c in task.channels]
        codes = rows[:, cols] if len(rows) else np.zeros((0, n_ch), np.int16)
        volts = codes.astype(np.float64) * self.ai_lsb
        fill = _enum(request, "fill_mode")
        flat = volts.T.reshape(-1) if fill == GROUP_BY_CHANNEL else volts.reshape(-1)
        return pb.ReadAnalogF64Response(read_array=flat, samps_per_chan_read=want)

    def _take_rows(self, task: _Task, n: int) -> np.ndarray:
        run = task.run
        if run.finite:
            with self.core.lock:
                capture = (run.capture if run.captured_final is not None
                           else self.core.capture)
                rows = capture[task.read_pos:task.read_pos + n].copy()
            task.read_pos += n
            return rows
        with self._data_lock:
            parts, need = [], n
            while need:
                head = task.stream[0]
                if len(head) <= need:
                    parts.append(task.stream.popleft())
                    need -= len(head)
                else:
                    parts.append(head[:need])
                    task.stream[0] = head[need:]
                    need = 0
            task.read_pos += n
        ncols = bin(run.mask).count("1")
        return np.concatenate(parts) if parts else np.zeros((0, ncols), np.int16)


@dataclass
class NiGrpcServer:
    """A running emulated NI gRPC device server."""

    server: grpc.Server
    device: EmulatedNiDevice
    host: str
    port: int

    @property
    def url(self) -> str:
        return f"nidaqmx://{self.device.device}?grpc={self.host}:{self.port}"

    def stop(self) -> None:
        with self.device.lock:
            for task in list(self.device.tasks.values()):
                try:
                    self.device._stop(task)
                except DaqmxError:
                    pass
        self.server.stop(grace=0.2).wait(5.0)


def serve_nidaqmx(core: TargetCore, *, host: str = "127.0.0.1", port: int = 0,
                  device: str = "Dev1", reset_seed: int = 0) -> NiGrpcServer:
    """Serve the NiDAQmx gRPC service for `core` on host:port (0: a free port)."""
    servicer = EmulatedNiDevice(core, device, reset_seed=reset_seed)
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=8, thread_name_prefix="nidaqmx"))
    pb_grpc.add_NiDAQmxServicer_to_server(servicer, server)
    try:
        bound = server.add_insecure_port(f"{host}:{port}")
    except RuntimeError as exc:
        raise OSError(f"cannot bind the NiDAQmx gRPC service to {host}:{port}") from exc
    if not bound:
        raise OSError(f"cannot bind the NiDAQmx gRPC service to {host}:{port}")
    server.start()
    return NiGrpcServer(server, servicer, host, bound)


@dataclass
class RunningNiTarget:
    """The emulated NI device with its stage CAN node, as `spmdaq emulate --nidaqmx-grpc`."""

    core: TargetCore
    grpc: NiGrpcServer
    stage: object

    @property
    def url(self) -> str:
        return self.grpc.url

    def stop(self) -> None:
        self.grpc.stop()
        self.stage.stop()
        self.core.shutdown()


def start_nidaqmx_target(config: Config, *, host: str = "127.0.0.1", port: int = 0,
                         clock: str | None = None, device: str = "Dev1") -> RunningNiTarget:
    """Start core + stage node + NiDAQmx gRPC service. ResetDevice reseeds the plant with the
    configuration's `noise.seed` (a real card has no seed to pass)."""
    from firmware_sim.server.core import Identity
    from firmware_sim.server.stage_backend import EngineStage
    from firmware_sim.stage_node import StageService

    core = TargetCore(config, clock=clock, identity=Identity(serial="NI-SIM-0001"))
    stage = StageService(EngineStage(core)).start()
    core.identity.can_endpoint = stage.endpoint
    try:
        served = serve_nidaqmx(core, host=host, port=port, device=device,
                               reset_seed=int(config["noise.seed"]))
    except (OSError, RuntimeError) as exc:  # e.g. the port is taken
        stage.stop()
        core.shutdown()
        raise OSError(f"cannot serve the NiDAQmx gRPC service on {host}:{port}: {exc}") \
            from None
    return RunningNiTarget(core, served, stage)

"""Built-in backends: the spmdaq wire protocol over serial, TCP or the embedded emulator."""

from __future__ import annotations

import queue
from collections.abc import Sequence
from urllib.parse import parse_qs, urlsplit

import numpy as np

from spmdaq.backends.base import (
    Backend,
    ChannelSpec,
    DeviceInfo,
    Limits,
    RunMode,
    RunStatus,
    StreamBlock,
    Trigger,
)
from spmdaq.driver.client import ProtocolClient
from spmdaq.protocol import (
    MAX_CHUNK_SAMPLES,
    Arm,
    ChannelDirection,
    CommitWaveform,
    ConfigurationError,
    Configure,
    Credit,
    Identify,
    Reset,
    SetLimits,
    Start,
    Status,
    StatusReply,
    Stop,
    StreamWrite,
    waveform_chunks,
    waveform_crc32,
)
from spmdaq.transports.base import EmuTransport, SerialTransport, TcpTransport, Transport


def _status(r: StatusReply) -> RunStatus:
    us = 1e-6
    return RunStatus(r.state, r.mode, r.fault_flags, r.sample_counter, r.run_start_counter,
                     r.samples_captured, r.n_samples, r.tet_min_us * us, r.tet_mean_us * us,
                     r.tet_max_us * us, r.overrun_count, r.ai_backlog, r.ao_queued, r.credit,
                     r.ao_hold_code, r.limits)


class ProtocolBackend(Backend):
    """A target that speaks docs/protocol.md over some `Transport`."""

    scheme = ""

    def __init__(self, transport: Transport, *, timeout: float = 5.0,
                 hello_timeout: float | None = None):
        self.transport = transport
        self.client = ProtocolClient(transport, timeout=timeout, hello_timeout=hello_timeout)
        self.n_ai = 1

    def identify(self) -> DeviceInfo:
        r = self.client.request(Identify())
        channels = tuple(
            ChannelSpec(c.id, "ao" if c.direction == ChannelDirection.AO else "ai", c.name,
                        c.bits, tuple(tuple(x) for x in c.ranges), float(c.filter_hz),
                        int(c.filter_order)) for c in r.channels)
        return DeviceInfo(r.model, r.serial, r.firmware_version, r.protocol_version,
                          (r.sample_rate_min_hz, r.sample_rate_max_hz), r.latency_samples,
                          r.max_waveform_samples, r.max_capture_samples, r.ai_buffer_samples,
                          r.n_trigger_lines, r.can_endpoint, channels)

    def configure(self, sample_rate: float, ai_channels: Sequence[int],
                  block_size: int) -> float:
        mask = sum(1 << int(i) for i in ai_channels)
        self.n_ai = len(set(ai_channels))
        return self.client.request(Configure(float(sample_rate), 0, 0, block_size,
                                             mask)).sample_rate_hz

    def set_limits(self, limits: Limits) -> Limits:
        return self.client.request(SetLimits(limits)).limits

    def load_waveform(self, codes: np.ndarray) -> None:
        codes = np.ascontiguousarray(codes, dtype=np.int16)
        for chunk in waveform_chunks(codes):
            self.client.request(chunk)
        self.client.request(CommitWaveform(len(codes), waveform_crc32(codes)))

    def arm(self, mode: RunMode, n_samples: int, trigger: Trigger) -> int:
        self._drain_stream()
        return self.client.request(Arm(mode, trigger.source, trigger.edge, trigger.line,
                                       n_samples)).start_counter

    def start(self) -> int:
        return self.client.request(Start()).start_counter

    def stop(self) -> RunStatus:
        self.client.request(Stop(), timeout=max(self.client.timeout, 30.0))
        return self.status()

    def status(self) -> RunStatus:
        return _status(self.client.request(Status()))

    def fetch(self, offset: int, count: int) -> tuple[int, np.ndarray]:
        first, frames = self.client.fetch(offset, count)
        if not frames:
            return first, np.zeros((0, self.n_ai), np.int16)
        codes = np.concatenate([np.frombuffer(f.codes, np.int16) for f in frames])
        return first, codes.reshape(-1, self.n_ai)

    def stream_write(self, start_counter: int, codes: np.ndarray) -> int:
        codes = np.ascontiguousarray(codes, dtype=np.int16)
        chunk = MAX_CHUNK_SAMPLES
        msgs = [StreamWrite(start_counter + i, codes[i:i + chunk])
                for i in range(0, len(codes), chunk)]
        return self.client.request_many(msgs)[-1].next_counter

    def grant_credit(self, samples: int) -> None:
        self.client.request(Credit(int(samples)))

    def stream_read(self, timeout: float) -> StreamBlock | None:
        """Next pushed block; pushed data always comes out before a later run abort."""
        try:
            chunk = self.client.stream.get(timeout=timeout)
        except queue.Empty:
            self.client._check_alive()
            return None
        if chunk.codes is None:  # an async ERROR arrived after all data before it
            self.client.raise_async()
            return None
        codes = np.frombuffer(chunk.codes, np.int16).reshape(-1, self.n_ai)
        return StreamBlock(chunk.first_counter, codes, chunk.ai_backlog, chunk.ao_queued)

    def _drain_stream(self) -> None:
        while not self.client.stream.empty():
            self.client.stream.get_nowait()
        self.client.async_errors.clear()

    def reset(self, seed: int = 0) -> None:
        self.client.request(Reset(int(seed)), timeout=max(self.client.timeout, 30.0))

    def close(self) -> None:
        self.client.close()


class SerialBackend(ProtocolBackend):
    """``serial://<pyserial URL or device>``, e.g. ``serial:///dev/pts/3``."""

    scheme = "serial"

    @classmethod
    def open(cls, url: str, **options) -> SerialBackend:
        port = url.split("://", 1)[1]
        if not port:
            raise ConfigurationError("serial:// URL needs a port, e.g. serial:///dev/ttyUSB0",
                                     request="url", value=url)
        return cls(SerialTransport(port, **options))


class TcpBackend(ProtocolBackend):
    """``tcp://host:port``."""

    scheme = "tcp"

    @classmethod
    def open(cls, url: str, **options) -> TcpBackend:
        parts = urlsplit(url)
        if not parts.hostname or not parts.port:
            raise ConfigurationError(
                f"tcp URL needs host and port, e.g. tcp://127.0.0.1:5025: {url}", request="url",
                value=url)
        query = {k: v[-1] for k, v in parse_qs(parts.query).items()}
        token = options.pop("token", query.get("token"))
        if options:
            raise TypeError(f"unknown tcp:// options {sorted(options)}")
        return cls(TcpTransport(parts.hostname, parts.port, token=token))


#: s the host waits for the embedded target's first reply (a live child only).
EMU_STARTUP_TIMEOUT = 600.0


class EmuBackend(ProtocolBackend):
    """``emu://``: spawns the embedded emulated target. Query: ``emu://?clock=realtime&seed=3``.

    Options: ``config`` (a firmware_sim Config), ``clock``, ``seed``.
    """

    scheme = "emu"

    @classmethod
    def open(cls, url: str, **options) -> EmuBackend:
        query = {k: v[-1] for k, v in parse_qs(urlsplit(url).query).items()}
        clock = options.pop("clock", query.get("clock", "freerun"))
        seed = options.pop("seed", int(query["seed"]) if "seed" in query else None)
        config = options.pop("config", None)
        if options:
            raise TypeError(f"unknown emu:// options {sorted(options)}")
        transport = EmuTransport(config, clock=clock, seed=seed)
        try:
            # the child compiles its plant kernels on a fresh install (minutes on a loaded
            # machine); its death ends the wait at once (the transport reports it)
            return cls(transport, timeout=30.0, hello_timeout=EMU_STARTUP_TIMEOUT)
        except BaseException:
            transport.close()  # no orphaned target, no leaked shared memory
            raise

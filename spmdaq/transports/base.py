"""Host-side byte transports to a target: serial (pyserial), TCP, and the embedded emulator.

A transport moves bytes, nothing more: `write(data)`, `read(timeout) -> bytes` (b"" when
nothing arrived in time) and `close()`. `read` raises `TransportClosed` once the peer is
gone, so a dead target is noticed instead of waited for.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
from abc import ABC, abstractmethod

import serial

from spmdaq.transports.shm_ring import RingClosed, ShmRing


class TransportClosed(ConnectionError):
    """The link to the target is gone (process died, socket closed, port unplugged)."""


class Transport(ABC):
    """A bidirectional byte link to a target."""

    url: str

    @abstractmethod
    def write(self, data: bytes) -> None:
        """Send all of `data`; raises TransportClosed if the link is gone."""

    @abstractmethod
    def read(self, timeout: float = 0.1) -> bytes:
        """Bytes that arrived within `timeout` s (b"" if none); TransportClosed if gone."""

    @abstractmethod
    def close(self) -> None:
        """Release the link; idempotent."""


class SerialTransport(Transport):
    """Any pyserial URL or device path (`serial:///dev/pts/3`, `serial://loop://`)."""

    def __init__(self, port: str, baudrate: int = 3_000_000):
        self.url = f"serial://{port}"
        try:
            self.port = serial.serial_for_url(port, baudrate=baudrate, timeout=0.1,
                                              write_timeout=10.0)
        except (serial.SerialException, ValueError) as exc:
            raise TransportClosed(f"cannot open serial port {port}: {exc}") from exc

    def write(self, data: bytes) -> None:
        try:
            self.port.write(data)
        except (serial.SerialException, OSError) as exc:
            raise TransportClosed(f"serial write failed: {exc}") from exc

    def read(self, timeout: float = 0.1) -> bytes:
        try:
            self.port.timeout = timeout
            first = self.port.read(1)
            if not first:
                return b""
            return first + self.port.read(self.port.in_waiting)
        except (serial.SerialException, OSError, TypeError) as exc:
            raise TransportClosed(f"serial port lost: {exc}") from exc

    def close(self) -> None:
        try:
            self.port.close()
        except (serial.SerialException, OSError):
            pass


class TcpTransport(Transport):
    """A TCP connection to `host:port`."""

    def __init__(self, host: str, port: int, timeout: float = 5.0, token: str | None = None):
        self.url = f"tcp://{host}:{port}"
        try:
            self.sock = socket.create_connection((host, port), timeout=timeout)
            if token is not None:  # docs/protocol.md section 2: before any frame
                self.sock.sendall(b"SPMDAQ-TOKEN " + token.encode() + b"\n")
        except OSError as exc:
            raise TransportClosed(f"cannot connect to {host}:{port}: {exc}") from exc
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def write(self, data: bytes) -> None:
        try:
            self.sock.settimeout(10.0)
            self.sock.sendall(data)
        except OSError as exc:
            raise TransportClosed(f"TCP write failed: {exc}") from exc

    def read(self, timeout: float = 0.1) -> bytes:
        try:
            self.sock.settimeout(timeout)
            data = self.sock.recv(1 << 16)
        except TimeoutError:
            return b""
        except OSError as exc:
            raise TransportClosed(f"TCP connection lost: {exc}") from exc
        if not data:
            raise TransportClosed("target closed the TCP connection")
        return data

    def close(self) -> None:
        try:
            self.sock.close()
        except OSError:
            pass


class EmuTransport(Transport):
    """Spawns the emulated target process: commands over its stdin pipe, frames back over a
    shared-memory ring. The target ends when this transport closes."""

    def __init__(self, config=None, *, clock: str | None = "freerun", seed: int | None = None,
                 serial_number: str = "EMU-0001", ring_bytes: int = 1 << 23):
        self.url = "emu://"
        self.ring = ShmRing(capacity=ring_bytes)
        self._config_file = None
        cmd = [sys.executable, "-m", "firmware_sim.server.emu", "--ring", self.ring.name,
               "--clock", clock or "freerun", "--serial", serial_number]
        if seed is not None:
            cmd += ["--seed", str(seed)]
        if config is not None:
            self._config_file = tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False)
            self._config_file.write(config.to_toml())
            self._config_file.close()
            cmd += ["--config", self._config_file.name]
        self.process = subprocess.Popen(cmd, stdin=subprocess.PIPE, bufsize=0)

    def _dead(self) -> TransportClosed:
        return TransportClosed(f"emulated target died (exit code {self.process.poll()})")

    def write(self, data: bytes) -> None:
        if self.process.poll() is not None:
            raise self._dead()
        try:
            self.process.stdin.write(data)
        except (OSError, ValueError) as exc:
            raise self._dead() from exc

    def read(self, timeout: float = 0.1) -> bytes:
        try:
            data = self.ring.read(timeout=timeout)
        except RingClosed as exc:
            raise self._dead() from exc
        if not data and self.process.poll() is not None:
            raise self._dead()
        return data

    def close(self) -> None:
        try:
            self.process.stdin.close()
        except OSError:
            pass
        try:
            self.process.wait(5.0)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait(2.0)
        self.ring.close()
        if self._config_file is not None:
            os.unlink(self._config_file.name)

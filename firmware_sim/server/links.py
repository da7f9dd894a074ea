"""Target-side links: the byte paths a host reaches the target by.

- `PtyLink`: a pseudo-terminal; the host opens its slave path with pyserial, as it would a
  USB-serial adapter (`serial:///dev/pts/N`).
- `TcpLink`: a TCP listener, 127.0.0.1 unless told otherwise (`tcp://127.0.0.1:PORT`).
- `EmuLink`: commands over a pipe from the host process that spawned the target, every
  target-to-host frame (replies and samples) over a shared-memory ring (`emu://`).

Each link decodes frames with the protocol codec and hands them to `TargetCore.handle`;
framing errors are answered with ERROR frames and the link resynchronises on the next 0x00.
"""

from __future__ import annotations

import hmac
import ipaddress
import os
import select
import socket
import threading
import tty
from collections.abc import Callable

from firmware_sim.server.core import Connection, TargetCore
from spmdaq.protocol import EmptyFrameError, ErrorReply, Frame, FrameDecoder, ProtocolError


def serve_stream(core: TargetCore, conn: Connection, read: Callable[[], bytes | None],
                 stop: threading.Event) -> None:
    """Feed bytes from `read` (None = nothing yet, b"" = closed) to the core until stop."""
    decoder = FrameDecoder()
    while not stop.is_set():
        data = read()
        if data is None:
            continue
        if not data:
            return
        for item in decoder.feed(data):
            if isinstance(item, Frame):
                core.handle(item, conn)
            elif isinstance(item, EmptyFrameError):
                continue  # consecutive delimiters: dropped without reply
            elif isinstance(item, ProtocolError):
                conn.send(ErrorReply.from_exception(item).encode(item.seq))


class PtyLink:
    """Serve the protocol on a pseudo-terminal; `path` is what the host opens."""

    def __init__(self, core: TargetCore):
        self.core = core
        self.master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo, no line editing, no CR/LF translation
        self.path = os.ttyname(self._slave)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="pty-link", daemon=True)

    @property
    def url(self) -> str:
        return f"serial://{self.path}"

    def start(self) -> PtyLink:
        self._thread.start()
        return self

    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            n = os.write(self.master, view)
            view = view[n:]

    def _hangup(self) -> None:
        """A pulled serial cable: the pty goes away (the host's reads fail)."""
        self._stop.set()
        for fd in (self.master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass

    def _read(self) -> bytes | None:
        ready, _, _ = select.select([self.master], [], [], 0.2)
        if not ready:
            return None
        try:
            return os.read(self.master, 1 << 16)
        except OSError:
            return None  # the host side closed; the slave stays open for the next host

    def _serve(self) -> None:
        faults = self.core.faults
        conn = Connection(self._write, name=self.path, close=self._hangup,
                          mangle=faults.mangle if faults.mangles_bytes else None)
        serve_stream(self.core, conn, self._read, self._stop)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        for fd in (self.master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass


TOKEN_PREFIX = b"SPMDAQ-TOKEN "
TOKEN_WAIT = 5.0  # s a client has to present its token


def is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(socket.gethostbyname(host)).is_loopback
    except (OSError, ValueError):
        return False


class TcpLink:
    """Serve the protocol on TCP. Binds 127.0.0.1 by default; each client its own session.

    On any other address a `token` is required: a client must first send the line
    ``SPMDAQ-TOKEN <token>\n`` (docs/protocol.md, section 2) or it is disconnected."""

    def __init__(self, core: TargetCore, host: str = "127.0.0.1", port: int = 0,
                 token: str | None = None):
        if token is None and not is_loopback(host):
            raise ValueError(f"serving on {host} (not loopback) needs a token")
        self.token = token
        self.core = core
        self.sock = socket.create_server((host, port))
        self.host, self.port = self.sock.getsockname()[:2]
        self._stop = threading.Event()
        self._clients: list[socket.socket] = []
        self._thread = threading.Thread(target=self._accept, name="tcp-accept", daemon=True)

    @property
    def url(self) -> str:
        return f"tcp://{self.host}:{self.port}"

    def start(self) -> TcpLink:
        self._thread.start()
        return self

    def _accept(self) -> None:
        self.sock.settimeout(0.2)
        while not self._stop.is_set():
            try:
                client, addr = self.sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._clients.append(client)
            threading.Thread(target=self._serve, args=(client, addr), daemon=True,
                             name=f"tcp-{addr[1]}").start()

    def _authenticated(self, client: socket.socket) -> tuple[bool, bytes]:
        """Read the token line; returns (accepted, bytes that followed it)."""
        client.settimeout(TOKEN_WAIT)
        data = b""
        try:
            while b"\n" not in data and len(data) < 512:
                chunk = client.recv(512)
                if not chunk:
                    return False, b""
                data += chunk
        except OSError:
            return False, b""
        line, _, rest = data.partition(b"\n")
        expected = TOKEN_PREFIX + self.token.encode()
        return hmac.compare_digest(line.strip(), expected), rest

    def _serve(self, client: socket.socket, addr) -> None:
        early = b""
        if self.token is not None:
            ok, early = self._authenticated(client)
            if not ok:
                client.close()
                return
        client.settimeout(0.2)

        pending = [early] if early else []

        def read() -> bytes | None:
            if pending:
                return pending.pop()
            try:
                return client.recv(1 << 16)
            except TimeoutError:
                return None
            except OSError:
                return b""

        faults = self.core.faults

        def hangup() -> None:
            client.shutdown(socket.SHUT_RDWR)

        conn = Connection(client.sendall, name=f"{addr[0]}:{addr[1]}", close=hangup,
                          mangle=faults.mangle if faults.mangles_bytes else None)
        try:
            serve_stream(self.core, conn, read, self._stop)
        finally:
            conn.closed = True
            client.close()

    def stop(self) -> None:
        self._stop.set()
        self.sock.close()
        for c in self._clients:
            try:
                c.close()
            except OSError:
                pass
        self._thread.join(2.0)


class EmuLink:
    """Commands from a multiprocessing pipe, all replies and data into a shared-memory ring."""

    def __init__(self, core: TargetCore, pipe, ring):
        self.core = core
        self.pipe = pipe
        self.ring = ring
        self._stop = threading.Event()

    def _read(self) -> bytes | None:
        try:
            if not self.pipe.poll(0.2):
                return None
            return self.pipe.recv_bytes()
        except (EOFError, OSError):
            return b""

    def serve_forever(self) -> None:
        conn = Connection(lambda data: self.ring.write(data), name="emu")
        serve_stream(self.core, conn, self._read, self._stop)

    def stop(self) -> None:
        self._stop.set()

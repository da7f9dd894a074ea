"""A TCP server speaking the socketcand protocol: one emulated CAN bus for TCP clients and a node.

On a bench the CAN bus is reached through SocketCAN or a socketcand daemon; here the bus exists
only inside this server. Clients (e.g. python-can's ``socketcand`` interface) connect over TCP,
and a node callback (e.g. the stage node) sits on the bus: every frame a client sends reaches
the node and every *other* client in RAW mode; every frame the node sends reaches every client
in RAW mode. A sender never gets its own frame back (SocketCAN's CAN_RAW_RECV_OWN_MSGS off).

Protocol subset (linux-can/socketcand ``doc/protocol.md``), ASCII elements ``< ... >``:

===========================  =================================================================
client -> server             server -> client
===========================  =================================================================
(connect)                    ``< hi >``  (mode NO_BUS)
``< open can0 >``            ``< ok >`` (mode BCM); other bus: ``< error could not open bus >``
                             and the connection is closed
``< rawmode >``              ``< ok >`` (mode RAW); frames then arrive as
                             ``< frame 610 1712345678.123456 0102A0 >`` (id %03X or %08X,
                             seconds.microseconds, data bytes as contiguous %02X)
``< bcmmode >``              ``< ok >`` (mode BCM: no frames are delivered, no subscriptions)
``< send 610 3 1 2 a0 >``    (nothing; in BCM and RAW mode) puts the frame on the bus; an id of
                             8 hex digits is extended; a malformed send is dropped silently,
                             like socketcand, and counted in ``stats["bad_commands"]``
``< echo >``                 ``< echo >``
anything else                ``< error unknown command >``
===========================  =================================================================

python-can reads each handshake reply with one ``recv()`` and compares it exactly, so a
client's bus frames are held back for up to RAW_HOLDOFF after its rawmode ``< ok >`` (until
its next command shows it has read it); otherwise a busy bus could glue a frame to the ok.

The server is one thread running a selector loop over non-blocking sockets, so partial TCP
reads and writes, several commands in one segment and clients coming and going are all the
same case. ``stop()`` (or leaving the ``with`` block) closes every connection, the listener and
the thread; the loop also shuts itself down, closing everything, if it ever hits an unexpected
error (kept in ``error``).
"""

from __future__ import annotations

import logging
import selectors
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

log = logging.getLogger(__name__)

MAX_COMMAND = 512  # bytes; a '<' with no '>' within this many bytes is discarded as garbage
MAX_OUTBUF = 1 << 20  # bytes queued for a client that does not read before it is dropped
# python-can reads each handshake reply with one recv() and compares it exactly, so bus frames
# must not follow the rawmode "< ok >" into the same read: they are held back this long (s), or
# until the client's next command shows it has read the "< ok >".
RAW_HOLDOFF = 0.1


@dataclass(frozen=True)
class CanFrame:
    """A classic CAN data frame: 11-bit (or 29-bit if `is_extended`) id and 0..8 data bytes."""

    arbitration_id: int
    data: bytes = b""
    is_extended: bool = False

    def __post_init__(self) -> None:
        limit = 0x1FFFFFFF if self.is_extended else 0x7FF
        if not 0 <= self.arbitration_id <= limit:
            raise ValueError(f"CAN id {self.arbitration_id:#x} out of range 0..{limit:#x}")
        if len(self.data) > 8:
            raise ValueError(f"CAN frame carries at most 8 data bytes, got {len(self.data)}")
        object.__setattr__(self, "data", bytes(self.data))


FrameHandler = Callable[[CanFrame], None]


def format_frame(frame: CanFrame, timestamp: float) -> bytes:
    """The RAW-mode ``< frame ... >`` element for `frame` received at `timestamp` (s)."""
    ident = f"{frame.arbitration_id:08X}" if frame.is_extended else f"{frame.arbitration_id:03X}"
    secs = int(timestamp)
    usecs = min(int(round((timestamp - secs) * 1e6)), 999_999)
    return f"< frame {ident} {secs}.{usecs:06d} {frame.data.hex().upper()} >".encode("ascii")


def parse_send(tokens: list[str]) -> CanFrame | None:
    """The frame of a ``< send id dlc b0 .. >`` element split into tokens, or None if malformed."""
    if len(tokens) < 3 or tokens[0] != "send":
        return None
    ident, dlc_text, data_tokens = tokens[1], tokens[2], tokens[3:]
    try:
        can_id = int(ident, 16)
        dlc = int(dlc_text, 10)
        data = bytes(int(t, 16) for t in data_tokens if len(t) <= 2)
    except ValueError:
        return None
    if not 0 <= dlc <= 8 or len(data) != dlc or len(data_tokens) != dlc:
        return None
    try:
        return CanFrame(can_id, data, is_extended=len(ident) == 8)
    except ValueError:
        return None


class _Client:
    def __init__(self, sock: socket.socket, peer: tuple):
        self.sock = sock
        self.peer = peer
        self.inbuf = bytearray()
        self.outbuf = bytearray()  # guarded by the server's lock
        self.held = bytearray()  # frames during the RAW_HOLDOFF after rawmode; same lock
        self.raw_since = 0.0
        self.key = sock.fileno()
        self.mode = "nobus"
        self.close_after_flush = False
        self.drop = False  # set when it stops reading and its output queue overflows


class SocketcandServer:
    """A socketcand-protocol server for one emulated CAN bus named `channel`.

    `on_frame(frame)` is called, on the server thread, for every frame a client sends; it must
    not block (hand long work to another thread). `send_frame` may be called from any thread.
    Bind to `host` (127.0.0.1 by default) and `port` (0 picks a free port; read it from
    `port` after `start()`).
    """

    def __init__(self, on_frame: FrameHandler | None = None, *, host: str = "127.0.0.1",
                 port: int = 0, channel: str = "can0"):
        if not channel or len(channel) > 16 or any(c in channel for c in " <>"):
            raise ValueError(f"bad bus name {channel!r}: 1..16 characters, no blanks or <>")
        self.channel = channel
        self._handler = on_frame
        self._bind = (host, port)
        self._lock = threading.Lock()
        self._clients: dict[int, _Client] = {}
        self._listener: socket.socket | None = None
        self._selector: selectors.BaseSelector | None = None
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()
        self._address: tuple[str, int] | None = None
        self.error: BaseException | None = None
        self.stats = {"connections": 0, "frames_in": 0, "frames_out": 0, "bad_commands": 0,
                      "handler_errors": 0, "dropped_clients": 0}

    # -- life cycle ---------------------------------------------------------------------------

    def start(self) -> SocketcandServer:
        """Bind, listen and start the server thread. Returns self."""
        if self._thread is not None or self._stopping.is_set():
            raise RuntimeError("a server starts once; make a new one")
        listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            listener.bind(self._bind)
            listener.listen(16)
            listener.setblocking(False)
        except OSError:
            listener.close()
            raise
        self._listener = listener
        self._address = listener.getsockname()[:2]
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._selector = selectors.DefaultSelector()
        self._selector.register(listener, selectors.EVENT_READ, "listen")
        self._selector.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._thread = threading.Thread(target=self._run, name=f"socketcand-{self.port}",
                                        daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 5.0) -> None:
        """Close every connection and the listener, and end the thread. Idempotent."""
        self._stopping.set()
        self._wake()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout)

    def __enter__(self) -> SocketcandServer:
        if not self.started:
            self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def started(self) -> bool:
        return self._thread is not None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @property
    def host(self) -> str:
        return self._require_address()[0]

    @property
    def port(self) -> int:
        """The TCP port actually bound (the ephemeral one when constructed with port 0)."""
        return self._require_address()[1]

    @property
    def clients(self) -> int:
        """Number of connected TCP clients."""
        with self._lock:
            return len(self._clients)

    def url(self) -> str:
        """``socketcand://HOST:PORT/CHANNEL``, the endpoint form of docs/stage-can.md."""
        return f"socketcand://{self.host}:{self.port}/{self.channel}"

    def set_handler(self, on_frame: FrameHandler | None) -> None:
        """Attach (or detach, with None) the node that receives the clients' frames."""
        self._handler = on_frame

    def _require_address(self) -> tuple[str, int]:
        if self._address is None:
            raise RuntimeError("server not started")
        return self._address

    # -- the bus ------------------------------------------------------------------------------

    def send_frame(self, frame: CanFrame) -> None:
        """Put a frame from the node on the bus: every client in RAW mode receives it."""
        self._broadcast(frame, exclude=None)

    def _broadcast(self, frame: CanFrame, exclude: _Client | None) -> None:
        element = format_frame(frame, time.time())
        with self._lock:
            for client in self._clients.values():
                if client is not exclude and client.mode == "raw" and not client.close_after_flush:
                    if client.held or time.monotonic() - client.raw_since < RAW_HOLDOFF:
                        client.held += element
                    else:
                        client.outbuf += element
                    self.stats["frames_out"] += 1
                    if len(client.outbuf) + len(client.held) > MAX_OUTBUF:
                        client.drop = True
        self._wake()

    def _wake(self) -> None:
        w = self._wake_w
        if w is None:
            return
        try:
            w.send(b"\0")
        except (BlockingIOError, OSError):
            pass  # already woken, or closing

    # -- the loop -----------------------------------------------------------------------------

    def _run(self) -> None:
        try:
            while not self._stopping.is_set():
                holding = self._update_interest()
                for key, events in self._selector.select(timeout=0.01 if holding else 0.5):
                    if key.data == "listen":
                        self._accept()
                    elif key.data == "wake":
                        self._drain_wake()
                    else:
                        self._service(key.data, events)
        except BaseException as exc:  # keep the cause, but never leave sockets open
            self.error = exc
            log.exception("socketcand server loop failed; shutting down")
        finally:
            self._shutdown()

    def _service(self, client: _Client, events: int) -> None:
        try:
            if events & selectors.EVENT_READ:
                self._read(client)
            if events & selectors.EVENT_WRITE and client.sock.fileno() >= 0:
                self._flush(client)
        except Exception:  # one client's trouble must not end the others' sessions
            log.exception("socketcand client %s failed; closing it", client.peer)
            self._close(client)

    def _update_interest(self) -> bool:
        """Select writability where output waits; True while some client's frames are held."""
        now = time.monotonic()
        with self._lock:
            clients = list(self._clients.values())
            for c in clients:
                if c.held and now - c.raw_since >= RAW_HOLDOFF:
                    c.outbuf += c.held
                    c.held.clear()
            pending = {id(c) for c in clients if c.outbuf}
            holding = any(c.held for c in clients)
        for client in clients:
            if client.drop:
                self.stats["dropped_clients"] += 1
                log.warning("client %s does not read; dropped", client.peer)
                self._close(client)
                continue
            if client.close_after_flush and id(client) not in pending:
                self._close(client)
                continue
            events = selectors.EVENT_READ
            if id(client) in pending:
                events |= selectors.EVENT_WRITE
            self._selector.modify(client.sock, events, client)
        return holding

    def _drain_wake(self) -> None:
        try:
            while self._wake_r.recv(4096):
                pass
        except (BlockingIOError, OSError):
            pass

    def _accept(self) -> None:
        try:
            sock, peer = self._listener.accept()
        except (BlockingIOError, InterruptedError):
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        client = _Client(sock, peer)
        with self._lock:
            self._clients[client.key] = client
            self.stats["connections"] += 1
            client.outbuf += b"< hi >"
        self._selector.register(sock, selectors.EVENT_READ | selectors.EVENT_WRITE, client)
        log.debug("client %s connected", peer)

    def _read(self, client: _Client) -> None:
        try:
            chunk = client.sock.recv(4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            chunk = b""
        if not chunk:
            self._close(client)
            return
        client.inbuf += chunk
        for element in self._elements(client):
            self._command(client, element)

    def _elements(self, client: _Client) -> list[bytes]:
        """Cut complete ``< ... >`` elements off the input buffer; keep a partial tail."""
        found = []
        buf = client.inbuf
        while buf:
            start = buf.find(b"<")
            if start < 0:
                buf.clear()  # no element can start here
                break
            stop = buf.find(b">", start)
            if stop < 0:
                if len(buf) - start > MAX_COMMAND:
                    self.stats["bad_commands"] += 1
                    buf.clear()
                elif start:
                    del buf[:start]
                break
            found.append(bytes(buf[start:stop + 1]))
            del buf[:stop + 1]
        return found

    def _command(self, client: _Client, element: bytes) -> None:
        text = element.decode("ascii", errors="replace")
        tokens = text[1:-1].split()
        verb = tokens[0] if tokens else ""
        if client.mode == "raw":
            self._end_holdoff(client)
        if client.mode == "nobus":
            if verb == "open" and len(tokens) == 2:
                if tokens[1] == self.channel:
                    client.mode = "bcm"
                    self._reply(client, b"< ok >")
                else:
                    self._reply(client, b"< error could not open bus >")
                    client.close_after_flush = True
            else:
                self._reply(client, b"< error unknown command >")
            return
        if verb == "send":
            frame = parse_send(tokens)
            if frame is None:
                self.stats["bad_commands"] += 1
                log.debug("malformed send from %s: %r", client.peer, text)
                return
            self._from_client(client, frame)
        elif verb == "rawmode" and len(tokens) == 1:
            with self._lock:
                client.outbuf += b"< ok >"
                if client.mode != "raw":
                    client.raw_since = time.monotonic()
                client.mode = "raw"

        elif verb == "bcmmode" and len(tokens) == 1:
            client.mode = "bcm"
            self._reply(client, b"< ok >")
        elif verb == "echo" and len(tokens) == 1:
            self._reply(client, b"< echo >")
        else:
            self._reply(client, b"< error unknown command >")

    def _end_holdoff(self, client: _Client) -> None:
        with self._lock:
            client.raw_since = -RAW_HOLDOFF
            client.outbuf += client.held
            client.held.clear()

    def _from_client(self, client: _Client, frame: CanFrame) -> None:
        self.stats["frames_in"] += 1
        self._broadcast(frame, exclude=client)
        handler = self._handler
        if handler is None:
            return
        try:
            handler(frame)
        except Exception:  # a failing node must not take the bus down
            self.stats["handler_errors"] += 1
            log.exception("node handler failed on %s", frame)

    def _reply(self, client: _Client, element: bytes) -> None:
        with self._lock:
            client.outbuf += element

    def _flush(self, client: _Client) -> None:
        with self._lock:
            data = bytes(client.outbuf)
        if not data:
            return
        try:
            sent = client.sock.send(data)
        except (BlockingIOError, InterruptedError):
            sent = 0
        except OSError:
            self._close(client)
            return
        with self._lock:
            del client.outbuf[:sent]

    def _close(self, client: _Client) -> None:
        with self._lock:
            if self._clients.pop(client.key, None) is None:
                return
        try:
            self._selector.unregister(client.sock)
        except (KeyError, ValueError):
            pass
        try:
            client.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        client.sock.close()
        log.debug("client %s closed", client.peer)

    def _shutdown(self) -> None:
        with self._lock:
            clients = list(self._clients.values())
        for client in clients:
            if client.outbuf:
                try:  # best effort: deliver what was already queued
                    client.sock.send(bytes(client.outbuf))
                except OSError:
                    pass
            self._close(client)
        for sock in (self._listener, self._wake_r, self._wake_w):
            if sock is not None:
                sock.close()
        self._wake_w = None
        if self._selector is not None:
            self._selector.close()

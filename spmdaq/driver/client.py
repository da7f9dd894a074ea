"""Protocol client: requests and replies over any transport (docs/protocol.md).

A reader thread decodes every incoming frame: replies go to the waiting request, pushed
(ASYNC) DATA frames to the stream queue, async ERRORs (run aborts) are kept and raised in
the caller. A failure of the reader thread itself (the link died) is raised in the caller
of the next request, never lost.
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass, field

from spmdaq.protocol import (
    MAX_CHUNK_SAMPLES,
    MIN_PROTOCOL_VERSION,
    PROTOCOL_VERSION,
    Data,
    ErrorReply,
    Fetch,
    FetchDone,
    Frame,
    FrameDecoder,
    Hello,
    Message,
    MsgType,
    ProtocolError,
    RunAbortedError,
    SpmdaqError,
    check_version,
    decode_message,
)
from spmdaq.transports.base import Transport, TransportClosed

SEQ_MOD = 1 << 16


class TargetError(SpmdaqError, RuntimeError):
    """Base of host-side errors about the target (``request``: what was asked of it)."""


class TargetTimeout(TargetError, TimeoutError):
    """The target did not answer in time."""


class TargetLost(TargetError, ConnectionError):
    """The link to the target is gone (it died, or the cable/socket closed)."""


def _refused(reply: ErrorReply, request: Message) -> ProtocolError:
    """The ProtocolError of an ERROR reply, carrying the request the target refused."""
    exc = reply.to_exception()
    exc.request = request
    return exc


@dataclass
class StreamChunk:
    """One pushed DATA frame: first sample counter, codes (interleaved), backlog."""

    first_counter: int
    codes: object
    ai_backlog: int
    ao_queued: int
    async_seq: int


@dataclass
class _Pending:
    seq: int
    frames: list[Frame] = field(default_factory=list)
    done: threading.Event = field(default_factory=threading.Event)
    multi: bool = False


class ProtocolClient:
    """Stop-and-wait protocol session over a `Transport`."""

    def __init__(self, transport: Transport, *, timeout: float = 5.0,
                 hello_timeout: float | None = None):
        """timeout: s per request; hello_timeout: s for the first reply (default `timeout`;
        a local target that compiles its plant on first start needs longer)."""
        self.transport = transport
        self.timeout = timeout
        self._seq = 0
        self._lock = threading.Lock()  # one request at a time
        self._pending: dict[int, _Pending] = {}
        self._pending_lock = threading.Lock()
        self.stream: queue.Queue[StreamChunk] = queue.Queue()
        self.async_errors: list[ProtocolError] = []
        self.framing_errors = 0
        self._reader_error: BaseException | None = None
        self._closed = threading.Event()
        self._reader = threading.Thread(target=self._read_loop, name="spmdaq-reader",
                                        daemon=True)
        self._reader.start()
        # every version this codec speaks; the target picks the highest both speak (3)
        self.version = check_version(
            self.request(Hello(MIN_PROTOCOL_VERSION, PROTOCOL_VERSION),
                         timeout=hello_timeout).version)

    # ---------------------------------------------------------------- reader thread

    def _read_loop(self) -> None:
        decoder = FrameDecoder()
        try:
            while not self._closed.is_set():
                data = self.transport.read(0.1)
                if not data:
                    continue
                for item in decoder.feed(data):
                    if isinstance(item, Frame):
                        self._dispatch(item)
                    else:
                        self.framing_errors += 1
        except TransportClosed as exc:
            if not self._closed.is_set():
                self._reader_error = TargetLost(str(exc))
        except BaseException as exc:  # surfaced in the caller, never lost
            self._reader_error = exc
        finally:
            with self._pending_lock:
                for pending in self._pending.values():
                    pending.done.set()

    def _dispatch(self, frame: Frame) -> None:
        if frame.is_async:
            msg = decode_message(frame)
            if isinstance(msg, Data):
                self.stream.put(StreamChunk(msg.first_counter, msg.codes, msg.ai_backlog,
                                            msg.ao_queued, frame.seq))
            elif isinstance(msg, ErrorReply):
                self.async_errors.append(msg.to_exception())
                self.stream.put(StreamChunk(-1, None, 0, 0, frame.seq))  # wake readers
            return
        with self._pending_lock:
            pending = self._pending.get(frame.seq)
            if pending is None:
                return  # a late reply to a request that already timed out
            pending.frames.append(frame)
            final = not (pending.multi and frame.msg_type == MsgType.DATA)
            if final:
                pending.done.set()

    # ---------------------------------------------------------------- requests

    def _check_alive(self, what: str | None = None) -> None:
        """Raise the reader thread's failure (if any) in the caller, naming the request
        (`what`) that was waiting for the lost link."""
        if self._reader_error is not None:
            err = self._reader_error
            if isinstance(err, TargetError):
                raise type(err)(str(err), request=err.request or what)
            raise TargetLost(f"reader thread failed: {err!r}", request=what) from err

    def _wait(self, pending: _Pending, limit: float, what: str) -> None:
        deadline = time.monotonic() + limit
        while True:
            got = len(pending.frames)
            if pending.done.wait(min(0.05, max(deadline - time.monotonic(), 0))):
                return
            if len(pending.frames) > got:  # multi-frame replies extend the deadline
                deadline = time.monotonic() + limit
            self._check_alive(what)
            if time.monotonic() > deadline:
                raise TargetTimeout(f"no reply to {what} within {limit:g} s", request=what,
                                    value=limit)

    def _exchange_many(self, msgs: list[Message], timeout: float | None,
                       multi: bool) -> list[list[Frame]]:
        """Send `msgs` back to back (pipelined), then collect each one's reply frames."""
        with self._lock:
            self._check_alive(type(msgs[0]).__name__)
            if isinstance(msgs[0], Hello):
                self._seq = 0
            pendings = []
            wire = bytearray()
            for msg in msgs:
                pending = _Pending(self._seq, multi=multi)
                pendings.append(pending)
                wire += msg.encode(self._seq)
                self._seq = (self._seq + 1) % SEQ_MOD
            with self._pending_lock:
                for pending in pendings:
                    self._pending[pending.seq] = pending
            try:
                try:
                    self.transport.write(bytes(wire))
                except TransportClosed as exc:
                    raise TargetLost(str(exc), request=type(msgs[0]).__name__) from exc
                limit = self.timeout if timeout is None else timeout
                for msg, pending in zip(msgs, pendings, strict=True):
                    self._wait(pending, limit, type(msg).__name__)
            finally:
                with self._pending_lock:
                    for pending in pendings:
                        self._pending.pop(pending.seq, None)
            self._check_alive(type(msgs[0]).__name__)
            return [p.frames for p in pendings]

    def _exchange(self, msg: Message, timeout: float | None, multi: bool) -> list[Frame]:
        return self._exchange_many([msg], timeout, multi)[0]

    def request_many(self, msgs: list[Message], *, timeout: float | None = None
                     ) -> list[Message]:
        """Pipelined requests (e.g. STREAM_WRITE chunks): replies in order; the first ERROR
        reply is raised after all replies arrived."""
        msgs = list(msgs)
        replies = [decode_message(frames[-1]) for frames in
                   self._exchange_many(msgs, timeout, multi=False)]
        for msg, reply in zip(msgs, replies, strict=True):
            if isinstance(reply, ErrorReply):
                raise _refused(reply, msg)
        return replies

    def request(self, msg: Message, *, timeout: float | None = None) -> Message:
        """Send one request and return its reply; an ERROR reply is raised as ProtocolError."""
        frames = self._exchange(msg, timeout, multi=False)
        reply = decode_message(frames[-1])
        if isinstance(reply, ErrorReply):
            raise _refused(reply, msg)
        return reply

    def fetch(self, offset: int, count: int, *, timeout: float | None = None
              ) -> tuple[int, list[Data]]:
        """FETCH: the DATA frames of [offset, offset + count) and the first counter."""
        fetch = Fetch(offset, count)
        frames = self._exchange(fetch, timeout, multi=True)
        msgs = [decode_message(f) for f in frames]
        if isinstance(msgs[-1], ErrorReply):
            raise _refused(msgs[-1], fetch)
        done = msgs[-1]
        assert isinstance(done, FetchDone)
        data = [m for m in msgs[:-1] if isinstance(m, Data)]
        return done.first_counter, data

    def raise_async(self) -> None:
        """Raise the first pending run-abort error the target pushed, if any."""
        if self.async_errors:
            err = self.async_errors.pop(0)
            if isinstance(err, RunAbortedError):
                raise err
            raise err

    def close(self) -> None:
        self._closed.set()
        self._reader.join(1.0)
        self.transport.close()


MAX_LOAD_CHUNK = MAX_CHUNK_SAMPLES

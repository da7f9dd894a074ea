"""A single-producer single-consumer byte ring in shared memory (the emu:// sample path).

Layout of the shared block: three u64 words (bytes written, bytes read, closed flag), padded
to 64 bytes, then `capacity` data bytes. The producer only advances the write count, the
consumer only the read count, so no lock is needed; each side polls with short sleeps.
"""

from __future__ import annotations

import time
from multiprocessing import shared_memory

import numpy as np

HEADER = 64
W, R, CLOSED = 0, 1, 2


class RingClosed(EOFError):
    """The other side closed the ring."""


class ShmRing:
    """Byte ring over `multiprocessing.shared_memory`. Create on one side, attach by name."""

    def __init__(self, name: str | None = None, capacity: int = 1 << 22, create: bool = True):
        if create:
            self.shm = shared_memory.SharedMemory(create=True, size=HEADER + capacity)
            self.capacity = capacity
        else:
            self.shm = shared_memory.SharedMemory(name=name)
            self.capacity = self.shm.size - HEADER
        self.owner = create
        self._head = np.ndarray((3,), dtype=np.uint64, buffer=self.shm.buf[:24])
        self._data = np.ndarray((self.capacity,), dtype=np.uint8, buffer=self.shm.buf[HEADER:])
        if create:
            self._head[:] = 0

    @property
    def name(self) -> str:
        return self.shm.name

    @property
    def closed(self) -> bool:
        return bool(self._head[CLOSED])

    def write(self, data: bytes, timeout: float = 10.0) -> None:
        """Append `data`, waiting up to `timeout` s for room; TimeoutError if none came."""
        view = np.frombuffer(data, dtype=np.uint8)
        deadline = time.monotonic() + timeout
        pos = 0
        while pos < len(view):
            if self._head[CLOSED]:
                raise RingClosed("ring closed by the reader")
            w, r = int(self._head[W]), int(self._head[R])
            free = self.capacity - (w - r)
            if free == 0:
                if time.monotonic() > deadline:
                    raise TimeoutError("shared-memory ring full: the reader stopped reading")
                time.sleep(0.0002)
                continue
            n = min(free, len(view) - pos)
            start = w % self.capacity
            first = min(n, self.capacity - start)
            self._data[start:start + first] = view[pos:pos + first]
            if n > first:
                self._data[:n - first] = view[pos + first:pos + n]
            self._head[W] = w + n
            pos += n

    def read(self, max_bytes: int = 1 << 20, timeout: float = 0.1) -> bytes:
        """Up to `max_bytes` available bytes, waiting up to `timeout` s; b"" if none came.

        Raises RingClosed once the writer has closed and everything was read.
        """
        deadline = time.monotonic() + timeout
        while True:
            w, r = int(self._head[W]), int(self._head[R])
            if w > r:
                break
            if self._head[CLOSED]:
                raise RingClosed("ring closed by the writer")
            if time.monotonic() >= deadline:
                return b""
            time.sleep(0.0002)
        n = min(w - r, max_bytes)
        start = r % self.capacity
        first = min(n, self.capacity - start)
        out = self._data[start:start + first].tobytes()
        if n > first:
            out += self._data[:n - first].tobytes()
        self._head[R] = r + n
        return out

    def close(self) -> None:
        """Mark closed (the peer sees RingClosed) and release this side's mapping."""
        try:
            self._head[CLOSED] = 1
        except (TypeError, ValueError):
            pass
        self._head = np.zeros(3, np.uint64)
        self._data = np.zeros(0, np.uint8)
        try:
            self.shm.close()
            if self.owner:
                self.shm.unlink()
        except (FileNotFoundError, BufferError):
            pass

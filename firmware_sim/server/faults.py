"""Fault injection for the emulated target (config table [faults]); deterministic under the
noise seed: the same config, seed and commands give the same faults at the same bytes and
sample counters."""

from __future__ import annotations

import os
import threading
import time

import numpy as np

from firmware_sim.config import Config

DIE_EXIT_CODE = 70


class FaultInjector:
    """Applies the configured faults: byte corruption/loss on the way out, and at given
    sample counters a stall, a process exit or a dropped link."""

    def __init__(self, config: Config):
        self.corrupt = config["faults.corrupt_rate"]
        self.drop = config["faults.drop_rate"]
        self.stall_at = config["faults.stall_at_sample"]
        self.stall_seconds = config["faults.stall_seconds"]
        self.stall_every = config["faults.stall_every_samples"]
        self.stalls = 0
        self.die_at = config["faults.die_at_sample"]
        self.disconnect_at = config["faults.disconnect_at_sample"]
        self.stage_fault_at = config["faults.stage_fault_at_motion"]
        self._rng = np.random.Generator(np.random.PCG64([config["noise.seed"], 0xFA17]))
        self._lock = threading.Lock()
        self.stalled = self.died = self.disconnected = False
        self.motions = 0

    @property
    def mangles_bytes(self) -> bool:
        return self.corrupt > 0 or self.drop > 0

    def mangle(self, data: bytes) -> bytes:
        """Flip bits and drop bytes of an outgoing chunk at the configured rates."""
        if not self.mangles_bytes or not data:
            return data
        with self._lock:
            buf = np.frombuffer(data, dtype=np.uint8).copy()
            if self.corrupt > 0:
                hit = self._rng.random(buf.size) < self.corrupt
                bits = self._rng.integers(0, 8, buf.size, dtype=np.uint8)
                buf[hit] ^= (1 << bits[hit]).astype(np.uint8)
            if self.drop > 0:
                buf = buf[self._rng.random(buf.size) >= self.drop]
        return buf.tobytes()

    def at_counter(self, counter: int, *, disconnect) -> None:
        """Called by the run loop after each block with the sample counter reached."""
        if 0 <= self.die_at <= counter and not self.died:
            self.died = True
            os._exit(DIE_EXIT_CODE)  # a target that dies: no cleanup, no goodbye
        if 0 <= self.stall_at <= counter and not self.stalled:
            self.stalled = self.stall_every < 0
            if self.stall_every > 0:
                self.stall_at = counter + self.stall_every
            self.stalls += 1
            time.sleep(self.stall_seconds)
        if 0 <= self.disconnect_at <= counter and not self.disconnected:
            self.disconnected = True
            disconnect()

    def next_motion_fails(self) -> bool:
        self.motions += 1
        return self.motions == self.stage_fault_at

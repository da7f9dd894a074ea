"""Shared fixtures: emulated targets started the way a user starts them."""

from __future__ import annotations

import signal
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager

import pytest


@contextmanager
def emulate(*args: str, startup: float = 60.0) -> Iterator[tuple[str, subprocess.Popen]]:
    """Run `spmdaq emulate ARGS` as its own process; yield (url, process); stop it after."""
    proc = subprocess.Popen([sys.executable, "-m", "spmdaq", "emulate", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        if not line.startswith("listening "):
            proc.kill()
            raise RuntimeError(f"emulate did not start: {line!r} {proc.stderr.read()!r}")
        yield line.split()[1], proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)
        proc.stdout.close()
        proc.stderr.close()


@pytest.fixture
def emulated():
    """Factory fixture: `with emulated("--tcp", "127.0.0.1:0") as (url, proc): ...`."""
    return emulate

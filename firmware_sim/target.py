"""The engine in its own process, driven over a command pipe.

`TargetProcess` spawns the emulated target (a separate OS process, like the xPC target
machine) and calls named engine operations in it. Errors raised in the target come back as
`TargetError` in the caller; a target that dies gives `TargetDied` within the timeout.
"""

from __future__ import annotations

import multiprocessing as mp
import traceback
from typing import Any

import numpy as np

from firmware_sim.config import Config


class TargetError(RuntimeError):
    """An operation failed inside the target process."""


class TargetDied(TargetError):
    """The target process ended or stopped answering."""


def _serve(conn, config_values: dict, clock: str | None, seed: int | None) -> None:
    from firmware_sim.config import Config
    from firmware_sim.engine import Engine

    engine = Engine(Config(config_values), clock=clock, seed=seed)
    ops = {
        "run_finite": lambda ao: _pack(engine.run_finite(ao), engine),
        "hold": lambda n: _pack(engine.hold(n), engine),
        "move_stage_z": lambda target, **kw: _pack(engine.move_stage_z(target, **kw), engine),
        "move_to_site": lambda site: _pack(engine.move_to_site(site), engine),
        "timing": lambda: engine.timing.as_dict(),
        "status": lambda: {"samples": engine.sample_counter, "site": engine.plant.site,
                           "stage_z": engine.plant.stage_z, "clock": engine.clock_name,
                           "in_contact": engine.plant.in_contact},
    }
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        name, args, kwargs = msg
        if name == "close":
            conn.send(("ok", None))
            return
        try:
            conn.send(("ok", ops[name](*args, **kwargs)))
        except Exception as exc:  # reported to the caller, the target keeps serving
            conn.send(("error", f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"))


def _pack(out, engine) -> dict[str, Any]:
    return {"ai_codes": out.ai_codes, "deflection": out.deflection, "force": out.force,
            "z_piezo": out.z_piezo, "indentation": out.indentation,
            "stage_stop": out.stage_stop, "ao_clipped": out.ao_clipped,
            "ai_clipped": out.ai_clipped, "timing": engine.timing.as_dict(),
            "sample_counter": engine.sample_counter}


class TargetProcess:
    """A running emulated target. Use as a context manager; `call(name, ...)` runs an op."""

    def __init__(self, config: Config, *, clock: str | None = None, seed: int | None = None,
                 timeout: float = 120.0):
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self.timeout = timeout
        self.process = ctx.Process(target=_serve, args=(child, dict(config), clock, seed),
                                   daemon=True, name="firmware_sim-target")
        self.process.start()
        child.close()

    def call(self, name: str, *args, timeout: float | None = None, **kwargs) -> Any:
        try:
            self._conn.send((name, args, kwargs))
            if not self._conn.poll(self.timeout if timeout is None else timeout):
                raise TargetDied(f"target did not answer '{name}' within the timeout")
            status, value = self._conn.recv()
        except (EOFError, BrokenPipeError, ConnectionResetError) as exc:
            raise TargetDied(f"target process ended during '{name}'") from exc
        if status == "error":
            raise TargetError(value)
        return value

    def run_finite(self, ao: np.ndarray) -> dict[str, Any]:
        return self.call("run_finite", np.asarray(ao, dtype=np.float64))

    def close(self) -> None:
        if self.process.is_alive():
            try:
                self.call("close", timeout=5.0)
            except TargetError:
                pass
            self.process.join(5.0)
            if self.process.is_alive():
                self.process.kill()
        self._conn.close()

    def __enter__(self) -> TargetProcess:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

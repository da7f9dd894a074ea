"""The stage node's backend over the target's engine (`StageBackend` of stage_node)."""

from __future__ import annotations

from typing import Any

from firmware_sim.server.core import TargetCore
from firmware_sim.stage_node import (
    FAULT_BUSY,
    FAULT_MOTOR_STALL,
    FAULT_NOT_RETRACTED,
    StageBackendError,
)

ENGINE_WAIT = 2.0  # s a stage command waits for a run or another motion to finish


class EngineStage:
    """Stage motions step the same plant as the runs, so they take the engine in turn."""

    def __init__(self, core: TargetCore):
        self.core = core
        self._ttl: dict[int, bool] = {}  # TTL output levels, wired to the DAQ trigger inputs

    def set_trigger_line(self, line: int, level: bool) -> None:
        """Drive TTL output `line`; its edges reach the target's digital trigger input."""
        before = self._ttl.get(line, False)
        self._ttl[line] = level
        if level != before:
            self.core.trigger_edge(line, rising=level)

    def _engine(self):
        core = self.core
        if core.faults.next_motion_fails():
            raise StageBackendError(FAULT_MOTOR_STALL, "z motor stall (injected fault)")
        if not core.engine_lock.acquire(timeout=ENGINE_WAIT):
            raise StageBackendError(FAULT_BUSY, "the target is running; stage motion refused")
        return core.engine_lock

    def move_to_site(self, site: str) -> None:
        lock = self._engine()
        try:
            if self.core.engine.plant.in_contact:
                raise StageBackendError(FAULT_NOT_RETRACTED, "retract before moving")
            self.core.engine.move_to_site(site)
        finally:
            lock.release()

    def retract(self, distance: float) -> None:
        lock = self._engine()
        try:
            engine = self.core.engine
            engine.move_stage_z(engine.plant.stage_z - distance)
        finally:
            lock.release()

    def approach(self, setpoint: float, max_travel: float) -> bool:
        lock = self._engine()
        try:
            engine = self.core.engine
            target = engine.plant.stage_z + max_travel
            engine.move_stage_z(target, stop_deflection=setpoint,
                                timeout=max_travel / engine.config["stage.z_speed"] + 1.0)
            return engine.plant.stage_z < target
        finally:
            lock.release()

    def status(self) -> dict[str, Any]:
        plant = self.core.engine.plant
        return {"site": plant.site, "stage_z": plant.stage_z, "in_contact": plant.in_contact,
                "fault": 0}

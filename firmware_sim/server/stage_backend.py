"""The stage node's backend over the target's engine (`StageBackend` of stage_node)."""

from __future__ import annotations

from typing import Any

from firmware_sim.config import sample_names
from firmware_sim.server.core import TargetCore
from firmware_sim.stage_node import (
    FAULT_BUSY,
    FAULT_MOTOR_STALL,
    FAULT_NOT_RETRACTED,
    StageBackendError,
)

ENGINE_WAIT = 2.0  # s a stage command waits for a run or another motion to finish


CONTACT_SLACK = 1e-9  # m of downward z encoder travel that ends "in contact"


class EngineStage:
    """Stage motions step the same plant as the runs, so they take the engine in turn.

    What it reports is what a stage controller measures: its z motor position (encoder) and
    whether its last approach stopped on the deflection setpoint (the comparator on the
    deflection signal fired). `in_contact` is that latch: set when an approach reaches its
    setpoint, cleared by a retract or any downward z travel since (docs/stage-can.md). The
    plant's own contact state is emulator truth and never reported.
    """

    def __init__(self, core: TargetCore):
        self.core = core
        self._ttl: dict[int, bool] = {}  # TTL output levels, wired to the DAQ trigger inputs
        self._contact_z: float | None = None  # encoder z where the last approach stopped
        self._contact_plant = None  # the plant (power cycle) that latch belongs to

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

    def in_contact(self) -> bool:
        """The contact latch (see the class): from the controller's own measurements only."""
        plant = self.core.engine.plant
        return (self._contact_z is not None and plant is self._contact_plant
                and plant.stage_z >= self._contact_z - CONTACT_SLACK)

    def move_to_site(self, site: str) -> None:
        lock = self._engine()
        try:
            if self.in_contact():
                raise StageBackendError(FAULT_NOT_RETRACTED, "retract before moving")
            self.core.engine.move_to_site(site)
        finally:
            lock.release()

    def move_xy(self, x: float, y: float) -> None:
        """Fine lateral move to (x, y) m within the current site, at stage.xy_speed."""
        lock = self._engine()
        try:
            if self.in_contact():
                raise StageBackendError(FAULT_NOT_RETRACTED, "retract before moving")
            self.core.engine.move_xy(x, y)
        finally:
            lock.release()

    def sites(self) -> list[str]:
        """Every [samples.<name>] table of the configuration; site code = index."""
        return sample_names(self.core.engine.config)

    def retract(self, distance: float) -> None:
        lock = self._engine()
        try:
            engine = self.core.engine
            self._contact_z = None
            engine.move_stage_z(engine.plant.stage_z - distance)
        finally:
            lock.release()

    def approach(self, setpoint: float, max_travel: float) -> bool:
        """Up until the deflection input reads `setpoint` volts (the host converted its load
        with its own sensitivity) or `max_travel` m is used."""
        lock = self._engine()
        try:
            engine = self.core.engine
            target = engine.plant.stage_z + max_travel
            self._contact_z = None
            engine.move_stage_z(target, stop_volts=setpoint,
                                timeout=max_travel / engine.config["stage.z_speed"] + 1.0)
            reached = engine.plant.stage_z < target
            if reached:
                self._contact_z, self._contact_plant = engine.plant.stage_z, engine.plant
            return reached
        finally:
            lock.release()

    def status(self) -> dict[str, Any]:
        plant = self.core.engine.plant
        x, y = plant.xy
        return {"site": plant.site, "stage_z": plant.stage_z, "in_contact": self.in_contact(),
                "fault": 0, "x": x, "y": y}

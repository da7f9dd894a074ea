"""Carry a plan's messages out on a device, keeping a run record.

The runner is the only place where a plan meets hardware: `run_plan(plan, device, record)`
sends each `Msg` to the device, its stage or the record, and feeds the result back into the
plan. Progress messages go to an optional `reporter(kind, payload)` (the CLI's rich tables,
the console's view). An exception anywhere leaves the record marked incomplete.

Record writes between two device (or stage) messages are one transaction of the record: a
step's data and its checkpoint, with the progress reports among them, commit together, once,
before the next message to the hardware (each commit copies, verifies and syncs the whole
record: 0.02-0.1 s each on a default run's record). What a plan recorded is committed
before the hardware goes on, at the plan's end, and when it raises: nothing recorded is lost.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from spmdaq.plans.msg import Msg, Plan
from spmdaq.record import RecordError

Reporter = Callable[[str, Any], None]

#: messages that write the record (committed together), and those that leave such a batch open
RECORD_COMMANDS = ("record", "checkpoint")
PASSIVE_COMMANDS = ("progress",)


class PlanRunner:
    """Executes plan messages on `device` (a `spmdaq.Device`) and `record` (a RunRecord)."""

    def __init__(self, device, record=None, *, sample_rate: float = 50e3,
                 reporter: Reporter | None = None, stage_timeout: float = 60.0,
                 should_stop: Callable[[], bool] | None = None,
                 invols_nm_per_volt: float | None = None):
        self.device = device
        # the host's deflection sensitivity (nm/V): it turns an approach load (m) into the
        # volts the stage stops on; plans set it (configured, then calibrated) by "sensitivity"
        self.invols_nm_per_volt = invols_nm_per_volt
        self.record = record
        self.sample_rate = sample_rate
        self.reporter = reporter or (lambda kind, payload: None)
        self.stage_timeout = stage_timeout
        self.should_stop = should_stop
        self.timing: list[dict[str, float]] = []
        self._batch = None  # the open record transaction (RECORD_COMMANDS since the hardware)

    def run(self, plan: Plan) -> Any:
        reply: Any = None
        try:
            while True:
                if self.should_stop is not None and self.should_stop():
                    plan.throw(KeyboardInterrupt("stopped by the operator"))
                message = plan.send(reply)
                reply = self.execute(message)
        except StopIteration as done:
            self.commit()
            self._write_timing()
            return done.value
        except BaseException as exc:
            try:
                self.commit()  # what the plan recorded before it failed stays recorded
            except RecordError as rec:
                exc.add_note(f"and the writes before it could not be committed: {rec}")
            raise

    def execute(self, m: Msg) -> Any:
        handler = getattr(self, f"_do_{m.command}", None)
        if handler is None:
            raise ValueError(f"plan sent an unknown command {m.command!r}")
        if m.command in RECORD_COMMANDS:
            # a record with transactions (a RunRecord; a map record writes as it goes)
            begin = getattr(self.record, "transaction", None)
            if self._batch is None and begin is not None:
                self._batch = begin()
                self._batch.__enter__()
        elif m.command not in PASSIVE_COMMANDS:
            self.commit()
        return handler(*m.args, **m.kwargs)

    def commit(self) -> None:
        """Commit the record writes since the last message to the hardware (RecordError if
        the record cannot take them: it then keeps its previous version)."""
        batch, self._batch = self._batch, None
        if batch is not None:
            batch.__exit__(None, None, None)

    # ---------------------------------------------------------------- device

    def _do_reset(self, seed: int) -> None:
        self.device.reset(seed)

    def _do_identify(self):
        return self.device.info

    def _do_status(self):
        return self.device.status()

    def _do_run(self, ao: np.ndarray, channels=("deflection",)):
        capture = self.device.acquire(ao, sample_rate=self.sample_rate, ai_channels=channels)
        st = self.device.status()
        self.timing.append({"first_counter": capture.first_counter, "samples": len(capture),
                            "tet_min": st.tet_min, "tet_mean": st.tet_mean,
                            "tet_max": st.tet_max, "overruns": st.overruns})
        return capture

    # ---------------------------------------------------------------- stage

    def _do_sensitivity(self, invols_nm_per_volt: float) -> None:
        self.invols_nm_per_volt = float(invols_nm_per_volt)

    def _do_approach(self, setpoint: float, max_travel: float) -> bool:
        """Approach to a load of `setpoint` m of deflection: the stage stops on the volts that
        load gives with the host's current sensitivity."""
        if not self.invols_nm_per_volt:
            raise ValueError("approach: no deflection sensitivity to convert the setpoint to "
                             "volts (a plan sends 'sensitivity' before approaching)")
        volts = setpoint / (self.invols_nm_per_volt * 1e-9)
        return self.device.stage.approach(volts, max_travel, timeout=self.stage_timeout)

    def _do_retract(self, distance: float) -> None:
        self.device.stage.retract(distance, timeout=self.stage_timeout)

    def _do_move_to(self, site: str) -> None:
        self.device.stage.move_to(site, timeout=self.stage_timeout)

    def _do_move_xy(self, x: float, y: float) -> None:
        self.device.stage.move_xy(x, y, timeout=self.stage_timeout)

    def _do_sites(self) -> list[str] | None:
        """The site names the stage offers, or None if it publishes none."""
        sites = getattr(self.device.stage, "sites", None)
        return list(sites()) if sites is not None else None

    # ---------------------------------------------------------------- record and progress

    def _do_record(self, group: str, arrays: dict, attrs: dict | None = None,
                   units: dict | None = None) -> None:
        if self.record is not None:
            self.record.write_arrays(group, arrays, attrs=attrs, units=units)

    def _do_checkpoint(self, step: str, info: dict | None = None) -> None:
        if self.record is not None:
            self.record.complete_step(step, info)

    def _do_progress(self, kind: str, payload: Any) -> None:
        self.reporter(kind, payload)

    def _write_timing(self) -> None:
        if self.record is None or not self.timing:
            return
        keys = self.timing[0].keys()
        self.record.write_arrays("timing", {k: np.array([t[k] for t in self.timing])
                                            for k in keys},
                                 units={"tet_min": "s", "tet_mean": "s", "tet_max": "s",
                                        "first_counter": "samples", "samples": "samples"})


def run_plan(plan: Plan, device, record=None, **kwargs) -> Any:
    """Run `plan` on `device`, recording into `record`; returns the plan's result."""
    return PlanRunner(device, record, **kwargs).run(plan)

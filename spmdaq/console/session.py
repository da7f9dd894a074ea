"""The console's work on the instrument: connect, poll status, run jobs, keep the target safe.

`Session` owns the open `Device`. Jobs (connect, approach, learn, measure, ...) run one at a
time in a worker thread; a poller thread reads the target's and the stage's status at
POLL_HZ. Both write into the shared `ConsoleState` under `lock`; the view only reads it.

The poller sends only STATUS requests (and stage status frames): it never starts a run and
never streams, so it does not move the target's sample counter and cannot change what a later
measurement records. The deflection trace comes from the last capture a job made.
"""

from __future__ import annotations

import datetime as _dt
import inspect
import math
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

import numpy as np

from spmdaq.console.errors import ConsoleError, describe, is_link_loss
from spmdaq.console.state import AnalysisView, ConsoleState, MiicRow, Offer, RunView, StageView
from spmdaq.measure_config import load_measure_config

POLL_HZ = 4.0
TRACE_POINTS = 200  # deflection trace kept for the view (chunk means of the last capture)
PEEK_SECONDS = 0.1
PARKED_VOLTS = 1e-4  # |hold| below this is "parked at 0 V"
EMU_URL = "emu://"


def transport_of(url: str) -> tuple[str, str]:
    """(transport, clock) described for the operator, from the target URL."""
    parts = urlsplit(url)
    if parts.scheme == "emu":
        clock = parse_qs(parts.query).get("clock", ["freerun"])[-1]
        return "embedded emulator (spawned process, shared-memory ring)", clock
    if parts.scheme == "tcp":
        return f"TCP {parts.hostname}:{parts.port}", "set by the target"
    if parts.scheme == "serial":
        return f"serial {url.split('://', 1)[1]}", "set by the target"
    return f"{parts.scheme} backend", "set by the target"


def decimate(values: np.ndarray, points: int = TRACE_POINTS) -> list[float]:
    """Means of `points` equal chunks of `values` (all of them if there are fewer)."""
    values = np.asarray(values, dtype=np.float64)
    if len(values) <= points:
        return values.tolist()
    edges = np.linspace(0, len(values), points + 1).astype(int)
    return [float(values[a:b].mean()) for a, b in zip(edges[:-1], edges[1:], strict=True)]


def analysis_view(summary: dict[str, Any], source: str) -> AnalysisView | None:
    """The Prony table and moduli of a summary or analysis JSON, None if it has none."""
    prony, moduli = summary.get("prony"), summary.get("moduli")
    if not prony or not moduli:
        return None
    return AnalysisView(float(prony["J0"]), [float(x) for x in prony["Ji"]],
                        [float(x) for x in prony["tau_i"]], float(moduli["instantaneous"]),
                        float(moduli["relaxed"]), source)


def _plan_runner_class():
    from spmdaq.plans.runner import PlanRunner

    class TappedRunner(PlanRunner):
        """A PlanRunner that hands every capture to `on_capture` (the deflection trace)."""

        def __init__(self, *args, on_capture: Callable[[Any], None], **kwargs):
            super().__init__(*args, **kwargs)
            self.on_capture = on_capture

        def _do_run(self, ao, channels=("deflection",)):
            capture = super()._do_run(ao, channels)
            self.on_capture(capture)
            return capture

    return TappedRunner


class Session:
    """The connected target and the jobs run on it, reflected into `state`."""

    def __init__(self, state: ConsoleState, lock: threading.RLock,
                 on_log: Callable[[str, str], None] | None = None):
        self.state = state
        self.lock = lock
        self.on_log = on_log or (lambda level, text: None)
        self.device = None
        self.url: str | None = None
        self.generation = 0  # bumped per (re)connect: errors of an older device are ignored
        self.stage_ok = False
        self.poll_stage = True
        self.config_path: str | None = None
        self.cfg, _ = load_measure_config(None)
        self.calibration = None
        self.summary: dict[str, Any] | None = None
        self.stop_event = threading.Event()
        self._job: threading.Thread | None = None
        self._job_started = 0.0
        self._closing = threading.Event()
        self._poller = threading.Thread(target=self._poll_loop, name="console-poller",
                                        daemon=True)
        self._apply_cfg_to_state()

    # ---------------------------------------------------------------- log and jobs

    def log(self, level: str, text: str, *, screen: bool = True) -> None:
        """Add a log line; `screen=False`: only for the plain (no terminal) output."""
        if screen:
            with self.lock:
                self.state.add_log(level, text)
        self.on_log(level, text)

    @property
    def busy(self) -> str | None:
        with self.lock:
            return self.state.job

    def start(self) -> None:
        self._poller.start()

    def start_job(self, name: str, fn: Callable[..., None], *args: Any) -> None:
        """Run `fn(*args)` in the worker; ConsoleError if another job is running."""
        with self.lock:
            if self.state.job is not None:
                raise ConsoleError(f"{self.state.job} is running: wait for it, or type s to "
                                   "stop it")
            self.state.job = name
            self.state.job_step = ""
            self.state.job_elapsed = 0.0
            self.state.stopping = False
            self.stop_event.clear()
            self._job_started = time.monotonic()
        self._job = threading.Thread(target=self._run_job, args=(name, fn, args),
                                     name=f"console-{name}", daemon=True)
        self._job.start()

    def _run_job(self, name: str, fn: Callable[..., None], args: tuple) -> None:
        try:
            fn(*args)
        except KeyboardInterrupt:
            self.log("warning", f"{name} stopped by the operator")
        except BaseException as exc:  # shown in the view; the console stays up
            self.fail(name, exc)
        finally:
            with self.lock:
                self.state.job = None
                self.state.job_step = ""
                self.state.stopping = False
            self.stop_event.clear()

    def fail(self, what: str, exc: BaseException) -> None:
        self.log("error", describe(exc, what))
        if is_link_loss(exc):
            self._mark_lost(exc)

    def stop(self) -> bool:
        """Ask the running job to stop at its next safe point; False if nothing runs."""
        with self.lock:
            if self.state.job is None:
                return False
            self.state.stopping = True
        self.stop_event.set()
        return True

    def wait_job(self, timeout: float | None = None) -> bool:
        job = self._job
        if job is not None:
            job.join(timeout)
            return not job.is_alive()
        return True

    def tick(self) -> None:
        """Called by the app before each redraw: elapsed time of the running job."""
        with self.lock:
            if self.state.job is not None:
                self.state.job_elapsed = time.monotonic() - self._job_started

    def close(self) -> None:
        self._closing.set()
        dev, self.device = self.device, None
        self.generation += 1
        if dev is not None:
            try:
                dev.close()
            except Exception:  # leaving anyway; the target stops a run on disconnect
                pass

    # ---------------------------------------------------------------- config

    def set_config(self, path: str | None) -> None:
        """Load (validate) the measurement config at `path` (None: defaults)."""
        cfg, _ = load_measure_config(path)
        self.cfg = cfg
        self.config_path = str(path) if path is not None else None
        self._apply_cfg_to_state()

    def _apply_cfg_to_state(self) -> None:
        with self.lock:
            s, c = self.state, self.cfg
            s.config_path = self.config_path
            s.sample_rate = c["measure"]["sample_rate"]
            s.normal_load_setpoint = c["measure"]["normal_load"]
            if self.calibration is None:
                s.spring_constant = c["calibration"]["spring_constant"]
                s.invols_nm_per_volt = c["calibration"]["invols_nm_per_volt"]
                s.calibration_source = "configured"

    # ---------------------------------------------------------------- connection

    def _mark_lost(self, exc: BaseException) -> None:
        from spmdaq.client import TargetError

        with self.lock:
            if isinstance(exc, TargetError):
                self.state.connection = "lost"
                self.state.stage = None
                self.state.stage_note = ""
            else:  # the stage link only
                self.stage_ok = False
                self.state.stage = None
                self.state.stage_note = "stage link lost: type c to reconnect"

    def require_device(self):
        with self.lock:
            connected = self.state.connection == "connected"
        if self.device is None or not connected:
            raise ConsoleError("no target connected: type c to connect (c emu:// for the "
                               "embedded emulator)")
        return self.device

    def connect(self, url: str) -> None:
        """Job: (re)connect to `url`, set the config's safety limits, open the stage."""
        import spmdaq
        from spmdaq.protocol import Limits
        from spmdaq.stage import StageError

        with self.lock:
            self.state.connection = "connecting"
            self.state.job_step = f"opening {url}"
            self.state.run = None
            self.state.stage = None
            self.state.stage_note = ""
        old, self.device = self.device, None
        self.generation += 1
        self.stage_ok = False
        if old is not None:
            try:
                old.close()
            except Exception:  # the old link is being replaced; its errors are moot
                pass
        self.url = url
        try:
            dev = spmdaq.open(url)
        except BaseException:
            with self.lock:
                self.state.connection = "disconnected"
            raise
        try:
            m = self.cfg["measure"]
            dev.set_limits(Limits(m["ao_min"], m["ao_max"], m["ao_slew"], m["deflection_max"]))
            info = dev.info
            note = ""
            if info.can_endpoint:
                with self.lock:
                    self.state.job_step = f"opening the stage {info.can_endpoint}"
                try:
                    dev.stage  # noqa: B018 - connects the CAN stage now, not in the poller
                    self.stage_ok = True
                except StageError as exc:
                    note = f"stage not reachable ({exc}): type c to retry"
            else:
                note = "this target reports no stage"
        except BaseException:
            dev.close()
            with self.lock:
                self.state.connection = "disconnected"
            raise
        from spmdaq.console.state import TargetView

        transport, clock = transport_of(url)
        with self.lock:
            self.device = dev
            self.generation += 1
            self.state.target = TargetView(url, info.model, info.serial, info.firmware_version,
                                           transport, clock, info.sample_rate_range,
                                           info.latency_samples, info.can_endpoint)
            self.state.connection = "connected"
            self.state.stage_note = note
            self.state.alert = None
        self.log("info", f"connected to {url}: {info.model} {info.serial}")
        if note:
            self.log("warning", note)

    def discover(self) -> None:
        """Job: offers = targets found by zeroconf on 127.0.0.1, then the embedded emulator."""
        from spmdaq.discovery import discover

        with self.lock:
            self.state.job_step = "listening for _spmdaq._tcp.local. on 127.0.0.1"
        offers = []
        try:
            for t in discover(timeout=1.5):
                label = " ".join(x for x in (t.model, t.serial, t.name) if x)
                offers.append(Offer(t.url, label))
        except OSError as exc:
            self.log("warning", f"discovery failed ({exc}); the embedded emulator is offered")
        offers.append(Offer(EMU_URL, "embedded emulator (spawned by the console)"))
        with self.lock:
            self.state.offers = offers
        found = len(offers) - 1
        self.log("info", f"found {found} target{'s' if found != 1 else ''}: type c N to connect")

    # ---------------------------------------------------------------- poller

    def _poll_loop(self) -> None:
        period = 1.0 / POLL_HZ
        failures = 0
        while not self._closing.wait(period * (1 + min(failures, 8))):
            try:
                self.poll_once()
                failures = 0
            except Exception as exc:  # never silent: surfaces in the view
                failures += 1
                if failures == 1:
                    self.log("error", describe(exc, "status poller"))

    def poll_once(self) -> None:
        """Read the target's (and the stage's) status into the state; report a lost link."""
        from spmdaq.client import TargetError
        from spmdaq.protocol import ProtocolError, code_to_volts
        from spmdaq.stage import FAULT_MESSAGES, StageError, StageTimeout

        dev, gen = self.device, self.generation
        with self.lock:
            connected = self.state.connection == "connected"
        if dev is None or not connected:
            return
        try:
            st = dev.status()
        except (TargetError, ProtocolError, OSError) as exc:
            if gen == self.generation and self.device is dev:
                self.log("error", describe(exc, "reading the target status"))
                self._mark_lost(exc if isinstance(exc, TargetError) else _as_lost(exc))
            return
        lim = st.limits
        run = RunView(st.state.name, st.sample_counter, st.tet_min, st.tet_mean, st.tet_max,
                      st.overruns, _fault_text(st.fault), lim.ao_min_v, lim.ao_max_v,
                      lim.ao_slew_v_per_sample, lim.deflection_max_v,
                      float(code_to_volts(st.ao_hold_code, *dev.ao_range, dev.ao_bits)))
        stage = None
        note = None
        if self.stage_ok and not self.poll_stage:
            note = "status paused while the measurement drives the stage"
        elif self.stage_ok:
            try:
                s = dev.stage.status(timeout=0.5)
                stage = StageView(s.site, s.stage_z, s.in_contact, s.busy, s.fault,
                                  FAULT_MESSAGES.get(s.fault, "") if s.fault else "")
            except StageTimeout:
                note = "stage status late"
            except StageError as exc:
                if gen == self.generation:
                    self.log("error", describe(exc, "reading the stage status"))
                    self._mark_lost(exc)
                return
        with self.lock:
            if gen != self.generation:
                return
            self.state.run = run
            if stage is not None:
                self.state.stage = stage
                self.state.stage_note = ""
            elif note is not None:
                self.state.stage_note = note

    # ---------------------------------------------------------------- helpers for jobs

    def _stage(self, dev):
        if not self.stage_ok:
            raise ConsoleError("no stage connection: type c to reconnect")
        return dev.stage

    def _apply_limits(self, dev) -> None:
        from spmdaq.protocol import Limits

        m = self.cfg["measure"]
        dev.set_limits(Limits(m["ao_min"], m["ao_max"], m["ao_slew"], m["deflection_max"]))

    def _calibration(self):
        from spmdaq.plans.broadband import Calibration

        if self.calibration is not None:
            return self.calibration
        c = self.cfg["calibration"]
        return Calibration(c["spring_constant"], c["invols_nm_per_volt"], "configured")

    def _runner(self, dev, what: str, stoppable: bool = True):
        count = [0]

        def on_capture(capture) -> None:
            count[0] += 1
            self.show_capture(capture.volts["deflection"], capture.sample_rate,
                              f"{what} run {count[0]}")

        return _plan_runner_class()(
            dev, None, sample_rate=self.cfg["measure"]["sample_rate"], reporter=self.report,
            stage_timeout=self.cfg["approach"]["timeout"],
            should_stop=self.stop_event.is_set if stoppable else None, on_capture=on_capture,
            invols_nm_per_volt=self._calibration().invols_nm_per_volt)

    def show_capture(self, deflection_volts: np.ndarray, sample_rate: float, what: str) -> None:
        """Make `deflection_volts` (V) the live deflection trace (converted to m)."""
        invols = self._calibration().invols
        trace = decimate(np.asarray(deflection_volts) * invols)
        with self.lock:
            self.state.trace = trace
            self.state.actual_rate = sample_rate
            self.state.trace_source = (f"last capture: {what}, "
                                       f"{len(deflection_volts) / sample_rate:.2f} s")

    def report(self, kind: str, payload: Any) -> None:
        """The plan runner's reporter: steps, MIIC iterations, warnings, analysis."""
        if kind == "miic":
            m = payload.metrics
            row = MiicRow(payload.iteration, m.in_band, m.full_band, m.max_error, m.dc_error,
                          int(payload.update_mask.sum()), str(payload.verdict))
            with self.lock:
                self.state.miic_rows.append(row)
                self.state.job_step = f"MIIC iteration {row.iteration}: in-band error " \
                                      f"{row.in_band:.2%} ({row.verdict})"
            self.log("info", self.state.job_step, screen=False)  # the table shows it
        elif kind in ("step", "analysis"):
            with self.lock:
                self.state.job_step = str(payload)
            self.log("info", str(payload))
        elif kind == "warning":
            self.log("warning", str(payload))

    def make_safe(self, dev) -> None:
        """Stop any run and ramp the drive to 0 V; check the stage still answers."""
        from spmdaq.plans.broadband import park
        from spmdaq.protocol import TargetState

        try:
            st = dev.status()
            if st.state in (TargetState.RUNNING, TargetState.ARMED):
                dev.backend.stop()
            hold = dev.hold_volts
            if abs(hold) > PARKED_VOLTS:
                self._runner(dev, "park", stoppable=False).run(park(hold, self.cfg))
                self.log("info", f"drive parked: ramped from {hold:+.3f} V to 0 V")
            if self.stage_ok:
                s = dev.stage.status(timeout=2.0)
                where = "in contact (r retracts)" if s.in_contact else "retracted"
                self.log("info", f"stage answers: {s.site}, {where}")
        except Exception as exc:  # reported; the operator decides (reconnect, retract)
            self.log("error", describe(exc, "parking the drive"))
            if is_link_loss(exc):
                self._mark_lost(exc)

    def _park_if_needed(self, dev) -> None:
        from spmdaq.plans.broadband import park

        hold = dev.hold_volts
        if abs(hold) > PARKED_VOLTS:
            self._runner(dev, "park", stoppable=False).run(park(hold, self.cfg))

    # ---------------------------------------------------------------- jobs on the stage

    def approach(self) -> None:
        dev = self.require_device()
        stage = self._stage(dev)
        self._park_if_needed(dev)  # the approach reference is the drive at 0 V
        a, load = self.cfg["approach"], self.cfg["measure"]["normal_load"]
        with self.lock:
            self.state.job_step = f"approaching to {load * 1e9:g} nm of deflection"
        # the stage stops on volts: the load converted with this session's sensitivity
        volts = load / self._calibration().invols
        if not stage.approach(volts, a["max_travel"], timeout=a["timeout"]):
            raise ConsoleError(f"the setpoint was not reached within {a['max_travel'] * 1e6:g}"
                               " um of travel: check the sample, or raise approach.max_travel")
        s = stage.status()
        self.log("info", f"in contact on {s.site} at the {load * 1e9:g} nm setpoint")

    def retract(self) -> None:
        dev = self.require_device()
        stage = self._stage(dev)
        d = self.cfg["approach"]["retract_distance"]
        stage.retract(d, timeout=self.cfg["approach"]["timeout"])
        self.log("info", f"retracted by {d * 1e6:g} um")

    def swap(self, site: str | None = None) -> None:
        from spmdaq.stage import SITE_CODES

        dev = self.require_device()
        stage = self._stage(dev)
        s = stage.status()
        if site is None:
            site = "sapphire" if s.site == "pdms" else "pdms"
        site = site.lower()
        if site not in SITE_CODES:
            raise ConsoleError(f"unknown site '{site}': use pdms or sapphire")
        if s.in_contact:
            self._park_if_needed(dev)
            self.retract()
        with self.lock:
            self.state.job_step = f"moving to {site}"
        stage.move_to(site, timeout=self.cfg["approach"]["timeout"])
        self.log("info", f"stage on {site} (retracted): type a to approach")

    def peek(self) -> None:
        dev = self.require_device()
        fs = self.cfg["measure"]["sample_rate"]
        n = max(int(round(PEEK_SECONDS * fs)), 2)
        cap = dev.acquire(np.full(n, dev.hold_volts), sample_rate=fs)
        self.show_capture(cap.volts["deflection"], cap.sample_rate, "peek at the held drive")

    # ---------------------------------------------------------------- plans

    def calibrate(self) -> None:
        from spmdaq.plans.broadband import calibrate

        dev = self.require_device()
        stage = self._stage(dev)
        self._apply_limits(dev)
        if stage.status().in_contact:
            self._park_if_needed(dev)
            self.retract()
        try:
            plan = _plan(calibrate, self.cfg, latency=dev.info.latency_samples)
            result = self._runner(dev, "calibrate").run(plan)
        except BaseException:
            self.make_safe(dev)
            raise
        self.calibration = result
        with self.lock:
            self.state.spring_constant = result.spring_constant
            self.state.invols_nm_per_volt = result.invols_nm_per_volt
            self.state.calibration_source = result.source
        self.log("info", f"calibrated: k = {result.spring_constant:.4g} N/m, invols = "
                 f"{result.invols_nm_per_volt:.4g} nm/V (stage back on pdms, retracted)")

    def learn(self) -> None:
        from spmdaq.plans.broadband import MeasurementResult, learn, park

        dev = self.require_device()
        stage = self._stage(dev)
        s = stage.status()
        if not s.in_contact:
            raise ConsoleError("the tip is not in contact: type a to approach first")
        self._apply_limits(dev)
        calib = self._calibration()
        result = MeasurementResult(calib, None)
        mi = self.cfg["miic"]
        with self.lock:
            self.state.miic_rows = []
            self.state.miic_max_iterations = mi["max_iterations"]
            self.state.miic_title = f"learn · MIIC on {s.site}"
            self.state.analysis = None
        try:
            runner = self._runner(dev, "learn")
            hold = runner.run(_plan(learn, self.cfg, calib, result,
                                    latency=dev.info.latency_samples))
            self._runner(dev, "park", stoppable=False).run(park(hold, self.cfg))
        except KeyboardInterrupt:
            with self.lock:
                shown = {r.iteration for r in self.state.miic_rows}
            for step in result.miic_steps:  # measured, but stopped before it was reported
                if step.iteration not in shown:
                    self.report("miic", step)
            done = len(result.miic_steps)
            self.log("warning", f"learning stopped by the operator after {done} "
                     f"iteration{'s' if done != 1 else ''}")
            self.make_safe(dev)
            return
        except BaseException:
            self.make_safe(dev)
            raise
        n = len(result.miic_steps)
        err = result.miic_steps[-1].metrics.in_band if n else float("nan")
        self.log("info", f"MIIC {result.miic_verdict} after {n} iterations (in-band error "
                 f"{err:.2%}); drive parked at 0 V")

    def measure(self, config: str | None, out: str | None) -> None:
        """Job: the whole measurement (spmdaq.measure.run_measurement) with a run record."""
        from spmdaq.measure import MeasureOptions, build_config, run_measurement

        dev = self.require_device()
        if config is not None:
            self.set_config(config)
        out = out or _dt.datetime.now().strftime("run-%Y%m%d-%H%M%S.h5")
        url = self.url or EMU_URL
        kwargs: dict[str, Any] = {}
        # An open Device can be lent to run_measurement if it takes one; otherwise it opens
        # its own link: a second session on a TCP target, the embedded emulator for emu://.
        lend = "device" in inspect.signature(run_measurement).parameters
        scheme = urlsplit(url).scheme
        if lend:
            kwargs["device"] = dev
            target = url
        elif scheme == "emu":
            target = None
        else:
            target = url
        opts = MeasureOptions(device=target, config=self.config_path, out=out,
                              overwrite=False)
        cfg, _ = build_config(opts)
        with self.lock:
            self.state.miic_rows = []
            self.state.miic_max_iterations = cfg["miic"]["max_iterations"]
            self.state.miic_title = "measure · MIIC on pdms"
            self.state.analysis = None
            self.state.record_path = str(Path(out).resolve())
            self.state.record_status = "being written"
        second_link = not lend and scheme != "emu"  # the measurement's own link, same target
        separate_target = not lend and scheme == "emu"
        if separate_target:
            self.log("info", "measuring on a fresh embedded emulator set up by the config "
                     "(as spmdaq measure does); the console's emulator stays idle")
        if second_link and scheme == "serial":
            self.close_for_exclusive_use()
        # stage replies are matched by sequence number only, so a second CAN client must not
        # poll while the measurement's own stage link is talking to the node
        self.poll_stage = not second_link
        try:
            summary = run_measurement(opts, reporter=self.report,
                                      should_stop=self.stop_event.is_set, **kwargs)
        except KeyboardInterrupt:
            with self.lock:
                self.state.record_status = "incomplete: stopped by the operator"
            self.log("warning", f"measurement stopped by the operator; {out} keeps the "
                     "steps done so far")
            self._after_measure(url, reopen=second_link and scheme == "serial",
                                safe=not separate_target)
            return
        except BaseException:
            with self.lock:
                self.state.record_status = "incomplete"
            self._after_measure(url, reopen=second_link and scheme == "serial",
                                safe=not separate_target)
            raise
        self._after_measure(url, reopen=second_link and scheme == "serial", safe=False)
        self.summary = summary
        self._show_summary(summary, out)

    def map(self, site: str | None, grid: str | None, size: str | None, out: str | None,
            resume: bool) -> None:
        """Job: a broadband map (spmdaq.maps.acquire.run_map) on the connected target, with
        a live coarse map of the instantaneous modulus; `s` stops it between messages and
        `map resume OUT.h5` finishes it later."""
        from spmdaq.maps.acquire import MapOptions, run_map
        from spmdaq.maps.grid import parse_grid, parse_size

        dev = self.require_device()
        if resume:
            opts = MapOptions(resume=out)
        else:
            try:
                nx_ny, lx_ly = parse_grid(grid or ""), parse_size(size or "")
            except ValueError as exc:
                raise ConsoleError(str(exc)) from None
            out = out or _dt.datetime.now().strftime("map-%Y%m%d-%H%M%S.h5")
            opts = MapOptions(site=site, grid=nx_ny, size=lx_ly, config=self.config_path,
                              out=out)
        with self.lock:
            self.state.map = None
            self.state.record_path = str(Path(out).resolve())
            self.state.record_status = "being written"
        try:
            summary = run_map(opts, reporter=self._report_map, device=dev, live=True,
                              should_stop=self.stop_event.is_set)
        except KeyboardInterrupt:
            with self.lock:
                self.state.record_status = "incomplete: stopped by the operator"
            self.make_safe(dev)
            if dev.stage.status().in_contact:  # off the surface: a map resumes with a move
                d = self.cfg["approach"]["retract_distance"]
                dev.stage.retract(d, timeout=self.cfg["approach"]["timeout"])
                self.log("info", f"retracted by {d * 1e6:g} um")
            self.log("warning", f"map stopped by the operator; finish it with: "
                     f"x resume {out}")
            return
        except BaseException:
            with self.lock:
                self.state.record_status = "incomplete"
            self.make_safe(dev)
            raise
        with self.lock:
            self.state.record_status = "complete"
        self.log("info", f"map done: {summary['pixels_ok']}/{summary['pixels']} pixels ok, "
                 f"{summary['time_per_pixel_s']:.3f} s per pixel; spmdaq analyze {out}")

    def _report_map(self, kind: str, payload: Any) -> None:
        from spmdaq.console.state import MapView

        if kind == "map_start":
            g = payload["grid"]
            with self.lock:
                self.state.map = MapView(g.nx, g.ny, [[math.nan] * g.nx for _ in range(g.ny)],
                                         payload["done"], payload["n"],
                                         self.state.record_path or "")
        elif kind == "pixel":
            with self.lock:
                if self.state.map is not None:
                    self.state.map.done += 1
                self.state.job_step = (f"map: pixel {payload['k'] + 1}, "
                                       f"{payload.get('experiment_s', 0):.3f} s")
        elif kind == "pixel_analysis":
            with self.lock:
                if self.state.map is not None:
                    self.state.map.modulus[payload["j"]][payload["i"]] = float(
                        payload["instantaneous_modulus"])
        else:
            self.report(kind, payload)

    def close_for_exclusive_use(self) -> None:
        """Release a link the measurement must own (a serial port has one client)."""
        dev, self.device = self.device, None
        self.generation += 1
        with self.lock:
            self.state.connection = "disconnected"
            self.state.stage = None
        if dev is not None:
            dev.close()

    def _after_measure(self, url: str, *, reopen: bool, safe: bool) -> None:
        """Resume stage polling, reopen a released link, park the drive after a failure."""
        self.poll_stage = True
        if reopen:
            try:
                self.connect(url)
            except Exception as exc:
                self.fail("reconnecting after the measurement", exc)
                return
        with self.lock:
            connected = self.state.connection == "connected"
        if safe and connected and self.device is not None:
            self.make_safe(self.device)

    def _show_summary(self, summary: dict[str, Any], out: str) -> None:
        miic = summary.get("miic", {})
        cal = summary.get("calibration", {})
        with self.lock:
            self.state.record_status = "complete"
            if cal:
                self.state.spring_constant = cal["spring_constant"]
                self.state.invols_nm_per_volt = cal["invols_nm_per_volt"]
                self.state.calibration_source = f"{cal['source']} by the measurement"
        errors = miic.get("rms_error") or [float("nan")]
        self.log("info", f"measurement done: MIIC {miic.get('iterations', 0)} iterations, "
                 f"in-band error {errors[-1]:.2%} ({miic.get('verdict', '?')}); record {out}")
        self._trace_from_record(out, cal.get("invols_nm_per_volt"))
        view = analysis_view(summary, "last measurement")
        if view is None:
            self.log("warning", "the measurement has no analysis (not available in this "
                     "installation): n RECORD shows a stored one")
        else:
            self._show_analysis(view)

    def _trace_from_record(self, path: str, invols_nm_per_volt: float | None) -> None:
        try:
            from spmdaq.record import open_record

            with open_record(path) as r:
                for site in ("sapphire", "pdms"):
                    if f"capture/{site}" in r:
                        g = r[f"capture/{site}"]
                        break
                else:
                    return
            invols = (invols_nm_per_volt or self._calibration().invols_nm_per_volt) * 1e-9
            defl = np.asarray(g["deflection"])
            with self.lock:
                self.state.trace = decimate(defl * invols)
                fs = self.cfg["measure"]["sample_rate"]
                self.state.trace_source = (f"last capture: measure on {g.attrs.get('site', site)}"
                                           f", {len(defl) / fs:.2f} s")
        except Exception as exc:  # the trace is a nicety; say why it is missing
            self.log("warning", describe(exc, "reading the last capture from the record"))

    def _show_analysis(self, view: AnalysisView) -> None:
        with self.lock:
            self.state.analysis = view
        terms = ", ".join(f"J{i} {j:.3e} (tau {t * 1e3:.3g} ms)"
                          for i, (j, t) in enumerate(zip(view.Ji, view.tau_i, strict=False),
                                                     start=1))
        self.log("info", f"Prony: J0 {view.J0:.4e} 1/Pa; {terms}")
        self.log("info", f"moduli: instantaneous {view.instantaneous / 1e3:.4g} kPa, relaxed "
                 f"{view.relaxed / 1e3:.4g} kPa")

    # ---------------------------------------------------------------- records

    def analyze(self, path: str | None) -> None:
        """Job: the Prony table and moduli of the last measurement or of a record file."""
        if path is None:
            if self.summary is not None:
                view = analysis_view(self.summary, "last measurement")
                if view is not None:
                    self._show_analysis(view)
                    return
            with self.lock:
                path = self.state.record_path
            if path is None:
                raise ConsoleError("no measurement yet: type m to measure, or n RECORD.h5")
        self._show_analysis(self._analysis_from_record(path))

    def _analysis_from_record(self, path: str) -> AnalysisView:
        from spmdaq.record import open_record

        if not Path(path).exists():
            raise ConsoleError(f"no such record {path}")
        with open_record(path) as r:
            for group, name in (("analysis", "result"), ("results", "summary")):
                try:
                    view = analysis_view(r.json(group, name), path)
                except KeyError:
                    continue
                if view is not None:
                    return view
            steps = r.steps
            status = r.status
        last = steps[-1] if steps else "none"
        raise ConsoleError(f"{path} holds no analysis (record {status}, last step {last}); "
                           "only a run that reached the analysis has one")

    def plot(self, path: str | None) -> None:
        """Job: `spmdaq plot RECORD` (in a child process, beside the record)."""
        path = path or self.state.record_path
        if path is None:
            raise ConsoleError("no record yet: type m to measure, or p RECORD.h5")
        proc = subprocess.run([sys.executable, "-m", "spmdaq", "plot", str(path)],
                              capture_output=True, text=True, timeout=600,
                              cwd=str(Path(path).resolve().parent))
        lines = (proc.stdout + proc.stderr).strip().splitlines()
        last = lines[-1] if lines else ""
        if proc.returncode != 0:
            raise ConsoleError(f"spmdaq plot {path} failed (exit {proc.returncode}): {last}")
        self.log("info", f"spmdaq plot {path}: {last or 'done'}")

    def save(self, dest: str | None) -> str:
        """The record path; with `dest` copy the record there (in a helper thread)."""
        with self.lock:
            path, status = self.state.record_path, self.state.record_status
        if path is None:
            raise ConsoleError("no record yet: type m to measure first")
        if dest is None:
            return f"record {path} ({status}): v DEST copies it"
        target = Path(dest)
        if target.is_dir():
            target = target / Path(path).name
        if target.resolve() == Path(path).resolve():
            raise ConsoleError(f"{dest} is the record itself")

        def copy() -> None:
            try:
                # records are committed by atomic rename: the copy is one committed version
                shutil.copy2(path, target)
                self.log("info", f"record copied to {target}")
            except Exception as exc:
                self.log("error", describe(exc, f"copying the record to {target}"))

        threading.Thread(target=copy, name="console-save", daemon=True).start()
        return f"copying {path} to {target}"


def _plan(plan_fn, *args: Any, latency: int):
    """`plan_fn(*args, latency=...)`, or without `latency` if the plan does not take it."""
    if "latency" in inspect.signature(plan_fn).parameters:
        return plan_fn(*args, latency=latency)
    return plan_fn(*args)


def _fault_text(fault) -> str:
    if not fault:
        return ""
    return " | ".join(f.name.lower().replace("_", " ") for f in type(fault)
                      if f and f in fault and f.name)


def _as_lost(exc: BaseException):
    from spmdaq.client import TargetLost

    return TargetLost(str(exc))

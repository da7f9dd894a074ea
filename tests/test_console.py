"""The bench console: command parsing and help, pure rendering, error lines, the status poller,
and the real console driven in a pseudo-terminal (pexpect) against an emulated TCP target."""

from __future__ import annotations

import io
import math
import os
import re
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from spmdaq.console import commands
from spmdaq.console.commands import COMMANDS, CommandError, help_rows, help_text, parse
from spmdaq.console.errors import ConsoleError, describe, is_link_loss
from spmdaq.console.session import Session, analysis_view, decimate, transport_of
from spmdaq.console.state import (
    AnalysisView,
    ConsoleState,
    MiicRow,
    Offer,
    RunView,
    StageView,
    TargetView,
)
from spmdaq.console.view import fmt_si, render, render_text, sparkline

SEED_J0 = 9.11e-6  # 1/Pa
SEED_JI = [-2.08e-6, -1.53e-6, -1.51e-6, -2.37e-6]
SEED_TAU = [25.28e-3, 2.90e-3, 0.47e-3, 0.05e-3]


# ------------------------------------------------------------------------------------ commands

def test_keys_names_and_prefixes_parse_to_the_same_command():
    assert parse("m").name == parse("measure").name == parse("meas").name == "measure"
    assert parse("  L ").name == "learn"
    assert parse("?").name == parse("h").name == "help"
    assert parse("exit").name == "quit"
    assert parse("") is None and parse("   ") is None


def test_arguments_are_split_like_a_shell_line():
    cmd = parse('measure "/tmp/my config.toml" out.h5')
    assert cmd.args == ("/tmp/my config.toml", "out.h5")
    assert parse("c tcp://127.0.0.1:5025").args == ("tcp://127.0.0.1:5025",)


def test_unknown_ambiguous_and_malformed_lines_say_what_to_type():
    with pytest.raises(CommandError, match=r"unknown command 'frobnicate': type h"):
        parse("frobnicate")
    with pytest.raises(CommandError, match=r"ambiguous \(connect, config\)"):
        parse("co")
    with pytest.raises(CommandError, match=r"retract takes no arguments: retract"):
        parse("retract 5")
    with pytest.raises(CommandError, match=r"measure \[CONFIG.toml\] \[OUT.h5\]"):
        parse("measure a.toml b.h5 c")
    with pytest.raises(CommandError, match="cannot read the line"):
        parse('save "unclosed')


def test_every_command_has_a_unique_key_and_a_help_row():
    keys = [c.key for c in COMMANDS]
    names = [c.name for c in COMMANDS]
    assert len(set(keys)) == len(keys) and len(set(names)) == len(names)
    for c in COMMANDS:
        assert parse(c.key).spec is c and parse(c.name).spec is c
    rows = help_rows()
    assert [r[0] for r in rows] == keys
    text = help_text()
    for name in ("connect", "calibrate", "approach", "retract", "swap", "learn", "measure",
                 "analyze", "plot", "save", "quit", "stop"):
        assert name in text
    assert help_text("m").splitlines() == [" m  measure [CONFIG.toml] [OUT.h5]  the whole "
                                           "measurement, record and analysis"]
    with pytest.raises(CommandError):
        help_text("nonsense")


def test_job_commands_are_marked_so_the_app_refuses_a_second_one():
    jobs = {c.name for c in COMMANDS if c.job}
    assert {"learn", "measure", "approach", "retract", "swap", "calibrate"} <= jobs
    assert not {"stop", "quit", "help", "save"} & jobs
    assert commands.lookup("stop").needs_target is False


# ------------------------------------------------------------------------------------ view

def test_fmt_si_and_sparkline():
    assert fmt_si(1.234e-8, "m") == "12.34 nm"
    assert fmt_si(620.7e3, "Pa") == "620.7 kPa"
    assert fmt_si(-2e-5, "m") == "-20 µm"
    assert fmt_si(0.0, "V") == "0 V"
    assert fmt_si(float("nan"), "m") == "-" and fmt_si(None, "m") == "-"
    rising = sparkline(list(range(100)), width=8)
    assert len(rising) == 8 and rising[0] == "▁" and rising[-1] == "█"
    assert list(rising) == sorted(rising)
    assert sparkline([3.0] * 5) == "▅▅▅▅▅"
    assert sparkline([]) == ""


def realistic_state() -> ConsoleState:
    s = ConsoleState(connection="connected")
    s.target = TargetView("tcp://127.0.0.1:40123", "spmdaq-sim", "SIM-0001", "0.1.0",
                          "TCP 127.0.0.1:40123", "set by the target", (1e4, 2e5), 2,
                          "socketcand://127.0.0.1:29536/can0")
    s.run = RunView("RUNNING", 602_598, 289e-6, 335e-6, 452e-6, 3, "", -10.0, 10.0, 1.0, 8.0,
                    0.0123)
    s.stage = StageView("pdms", -18.5e-6, True, False, 0)
    s.trace = [10e-9 + 2e-9 * math.sin(i / 9) for i in range(200)]
    s.trace_source = "last capture: learn run 3, 1.55 s"
    s.trace_time, s.trace_in_contact = "16:40:12", True
    s.actual_rate = 50e3
    s.record_path = "/data/run-1.h5"
    s.record_status = "being written"
    s.config_path = "bench.toml"
    s.job, s.job_step, s.job_elapsed = "learn", "MIIC iteration 1: in-band error 4.43%", 7.0
    s.miic_max_iterations = 3
    s.miic_title = "learn · MIIC on pdms"
    s.miic_rows = [MiicRow(0, 0.9512, 1.0006, 1.1546, -0.0621, 2251, "continue"),
                   MiicRow(1, 0.0443, 0.0699, 0.0893, -0.0106, 2251, "continue")]
    return s


def test_status_view_shows_every_field_the_operator_needs():
    text = render_text(realistic_state(), width=120)
    for needle in ("tcp://127.0.0.1:40123", "connected", "spmdaq-sim SIM-0001",
                   "TCP 127.0.0.1:40123", "50 kS/s configured", "last run 50,000 S/s",
                   "counter 602,598 (12.05 s)", "RUNNING", "TET min/mean/max 289/335/452 µs",
                   "overruns 3", "AO [-10, 10] V", "slew 1 V/sample", "deflection 8 V",
                   "fault none", "+0.012 V held", "pdms", "z -18.5 µm", "in contact",
                   "last capture: learn run 3", "setpoint 10 nm = 650 pN",
                   "k 0.065 N/m", "invols 85 nm/V", "/data/run-1.h5 (being written)",
                   "bench.toml", "learn · MIIC on pdms", "2/4", "s stops it"):
        assert needle in text, needle
    # the deflection is the last trace value, the load k times the mean deflection
    s = realistic_state()
    assert f"deflection   {fmt_si(s.trace[-1], 'm')}" in text
    mean = sum(s.trace) / len(s.trace)
    # ... and says which capture it comes from, and when it was taken
    assert (f"normal load  {fmt_si(0.065 * mean, 'N')} = k x mean deflection "
            f"{fmt_si(mean, 'm')} of learn run 3, 1.55 s at 16:40:12") in text
    rows = [line for line in text.splitlines() if "continue" in line]
    assert re.search(r"0\s+95\.12%\s+100\.06%\s+115\.46%\s+-6\.21%\s+2251", rows[0])
    assert re.search(r"1\s+4\.43%\s+6\.99%\s+8\.93%\s+-1\.06%\s+2251", rows[1])


def test_a_capture_out_of_contact_gives_no_load_and_the_calibration_its_origin():
    s = realistic_state()
    s.trace_source = "last capture: calibrate run 2, 2.00 s"
    s.trace_in_contact = False  # the free cantilever's thermal noise: no load on the tip
    s.spring_constant, s.invols_nm_per_volt = 0.0642, 86.1
    s.calibration_source, s.calibration_time = "calibrated by k", "16:39:01"
    s.spring_constant_rel_std, s.invols_rel_std = 0.031, 0.004
    text = render_text(s, width=140)
    assert ("normal load  none from calibrate run 2, 2.00 s at 16:40:12: the tip was out of "
            "contact") in text
    assert "pN = k x mean" not in text
    assert ("k 0.0642 N/m +/- 3.1% · invols 86.1 nm/V +/- 0.4% (calibrated by k at "
            "16:39:01)") in text
    assert f"setpoint 10 nm = {fmt_si(0.0642 * 10e-9, 'N')}" in text


def test_moduli_are_shown_with_their_uncertainty():
    from spmdaq.console.view import fmt_pm

    assert fmt_pm(617.3e3, 4.1e3, "Pa") == "617.3 +/- 4.1 kPa"
    assert fmt_pm(109.8e3, 0.62e3, "Pa") == "109.80 +/- 0.62 kPa"
    assert fmt_pm(2.5e6, 0.3e6, "Pa") == "2.50 +/- 0.30 MPa"  # two digits of the std
    assert fmt_pm(617.3e3, None, "Pa") == "617.3 kPa"
    summary = {"prony": {"J0": SEED_J0, "Ji": SEED_JI, "tau_i": SEED_TAU, "J0_std": 2e-8,
                         "Ji_std": [1e-8] * 4, "tau_std": [1e-4, 2e-5, 3e-6, 1e-6]},
               "moduli": {"instantaneous": 617.3e3, "relaxed": 109.8e3,
                          "instantaneous_std": 4.1e3, "relaxed_std": 0.62e3}}
    s = realistic_state()
    s.analysis = analysis_view(summary, "run-1.h5")
    text = render_text(s, width=140)
    assert re.search(r"instantaneous modulus 1/J\(0\)\s+617\.3 \+/- 4\.1 kPa", text)
    assert re.search(r"relaxed modulus 1/J0\s+109\.80 \+/- 0\.62 kPa", text)
    assert re.search(r"J0\s+9\.1100e-06\s+2\.0e-08", text)
    assert re.search(r"J1\s+-2\.0800e-06\s+1\.0e-08\s+25\.28\s+0\.1\b", text)


def test_the_live_map_shows_noise_as_noise_and_contrast_as_contrast():
    from spmdaq.console.state import MapView
    from spmdaq.console.view import MAP_SHADES, map_panel

    rng = __import__("numpy").random.default_rng(1)
    # a uniform sample: 1.6 % spread about 620 kPa stays in the middle shades
    flat = (620e3 * (1 + 0.016 * rng.standard_normal((4, 4)))).tolist()
    text = render_text_of(map_panel(MapView(4, 4, flat, 16, 16, "m.h5")))
    cells = "".join(line.strip("│ ") for line in text.splitlines()[1:5])
    levels = {MAP_SHADES.index(ch) for ch in cells if ch in MAP_SHADES[1:]}
    assert levels and max(levels) - min(levels) <= 2, text
    # two phases 3.2x apart use the ends of the scale
    two = [[200e3, 200e3, 640e3, 640e3]] * 4
    text = render_text_of(map_panel(MapView(4, 4, two, 16, 16, "m.h5")))
    body = [line[2:10] for line in text.splitlines()[1:5]]  # inside "│ "
    assert body == [MAP_SHADES[0] * 4 + MAP_SHADES[-1] * 4] * 4, text
    # pixels not analysed yet are "?", a map with none analysed waits
    nan = float("nan")
    text = render_text_of(map_panel(MapView(2, 1, [[nan, 5e5]], 1, 2, "m.h5")))
    middle = MAP_SHADES[round(0.5 * (len(MAP_SHADES) - 1))]  # one value: mid-range
    assert text.splitlines()[1][2:6] == "??" + middle * 2, text
    text = render_text_of(map_panel(MapView(2, 1, [[nan, nan]], 0, 2, "m.h5")))
    assert "????" in text and "instantaneous modulus: waiting for pixels" in text


def render_text_of(renderable) -> str:
    from rich.console import Console

    c = Console(width=100, file=io.StringIO(), record=True, color_system=None)
    c.print(renderable)
    return c.export_text()


def test_prony_table_and_moduli_come_from_the_analysis():
    s = realistic_state()
    j_at_0 = SEED_J0 + sum(SEED_JI)
    s.analysis = AnalysisView(SEED_J0, SEED_JI, SEED_TAU, 1 / j_at_0, 1 / SEED_J0, "run-1.h5")
    text = render_text(s, width=120)
    assert re.search(r"J0\s+9\.1100e-06", text)
    for i, (j, tau) in enumerate(zip(SEED_JI, SEED_TAU, strict=True), start=1):
        assert re.search(rf"J{i}\s+{j:.4e}\s+{tau * 1e3:.4g}\b", text), i
    assert re.search(r"J\(0\)\s+1\.6200e-06", text)
    assert re.search(r"instantaneous modulus 1/J\(0\)\s+617\.3 kPa", text)
    assert re.search(r"relaxed modulus 1/J0\s+109\.8 kPa", text)


def test_faults_lost_links_offers_and_alerts_are_visible():
    s = realistic_state()
    s.run.fault = "deflection limit"
    s.stage.fault, s.stage.fault_text = 0x20, "z motor stall"
    s.add_log("error", "measure failed: lost the target (closed). Type c to reconnect.")
    text = render_text(s)
    assert "fault deflection limit" in text and "fault 0x20 z motor stall" in text
    assert "error: measure failed: lost the target (closed). Type c to reconnect." in text
    assert text.count("lost the target") == 1  # the alert is not repeated as a log line
    lost = ConsoleState(connection="lost", offers=[Offer("tcp://127.0.0.1:1", "sim A"),
                                                   Offer("emu://", "embedded emulator")])
    text = render_text(lost)
    assert "lost" in text and "1)  tcp://127.0.0.1:1" in text and "2)  emu://" in text
    assert "no capture yet" in text


def test_view_fits_the_terminal_by_dropping_help_first():
    s = realistic_state()
    s.miic_rows = [MiicRow(k, 0.1 / (k + 1), 0.1, 0.1, 0.0, 10, "continue") for k in range(10)]
    s.show_help = True
    s.add_log("error", "something failed")
    from rich.console import Console

    def lines(renderable, width=100):
        c = Console(width=width, file=io.StringIO(), color_system=None)
        return len(c.render_lines(renderable, c.options, pad=False))

    assert lines(render(s)) > 40
    for height in (30, 40, 60):
        screen = render(s, height=height, width=100)
        assert lines(screen) <= height - 1
        c = Console(width=100, file=io.StringIO(), record=True, color_system=None)
        c.print(screen)
        text = c.export_text()
        assert "error: something failed" in text and "> ▏" in text and "counter" in text


# ------------------------------------------------------------------------------------ errors

def test_error_lines_name_what_failed_and_what_to_do():
    from spmdaq import LimitError, TargetLost, TargetTimeout
    from spmdaq.driver.stage import StageError, StageFault
    from spmdaq.measure.config import MeasureConfigError

    lost = describe(TargetLost("target closed the TCP connection"), "measure")
    assert lost.startswith("measure failed: lost the target (target closed the TCP")
    assert "type c to reconnect" in lost
    assert "type c to reconnect" in describe(TargetTimeout("no reply"), "approach").lower()
    fault = describe(StageFault(0x20, "z motor stall", 0x04), "approach")
    assert "z motor stall" in fault and "latched" in fault
    assert "Retract (r)" in describe(StageFault(0x04, "stage busy", 0x04), "swap")
    assert "Type c to reconnect" in describe(StageError("link down"), "retract")
    assert "excitation.rms" in describe(LimitError("AO sample 3"), "learn")
    assert "Fix the config" in describe(MeasureConfigError("unknown key 'x.y'"), "measure")
    assert describe(ConsoleError("approach first"), "learn") == "learn: approach first"
    assert describe(ValueError("bad"), "analyze") == "analyze failed: bad"  # no class name
    assert describe(RuntimeError(), "peek") == "peek failed: runtime error"
    assert "no such file" in describe(FileNotFoundError(2, "No such file", "x.h5"), "analyze")
    assert is_link_loss(TargetLost("x")) and is_link_loss(StageError("x"))
    assert not is_link_loss(StageFault(0x04, "busy")) and not is_link_loss(ValueError())


# ------------------------------------------------------------------------------------ session

def test_helpers_decimate_transport_and_analysis_view():
    import numpy as np

    assert decimate(np.arange(10.0), 100) == list(np.arange(10.0))
    d = decimate(np.arange(1000.0), 10)
    assert len(d) == 10 and d[0] == pytest.approx(49.5) and d[-1] == pytest.approx(949.5)
    assert transport_of("emu://?clock=realtime") == (
        "embedded emulator (spawned process, shared-memory ring)", "realtime")
    assert transport_of("tcp://10.0.0.2:5025")[0] == "TCP 10.0.0.2:5025"
    assert transport_of("serial:///dev/pts/4")[0] == "serial /dev/pts/4"
    summary = {"prony": {"J0": SEED_J0, "Ji": SEED_JI, "tau_i": SEED_TAU},
               "moduli": {"instantaneous": 6e5, "relaxed": 1.1e5}}
    view = analysis_view(summary, "x")
    assert view.J0 == SEED_J0 and view.tau_i == SEED_TAU and view.relaxed == 1.1e5
    assert analysis_view({"miic": {}}, "x") is None


class _Step:
    class metrics:  # noqa: N801 - mimics spmdaq.miic.Step.metrics
        in_band, full_band, max_error, dc_error = 0.0443, 0.0699, 0.0893, -0.0106

    iteration = 1
    verdict = "continue"

    def __init__(self):
        import numpy as np

        self.update_mask = np.array([True, False, True])


def test_reporter_fills_the_miic_table_and_the_log():
    state, lock = ConsoleState(), threading.RLock()
    s = Session(state, lock)
    s.report("step", "approach on PDMS")
    s.report("miic", _Step())
    s.report("warning", "MIIC stopped: AO limit")
    assert state.miic_rows == [MiicRow(1, 0.0443, 0.0699, 0.0893, -0.0106, 2, "continue")]
    assert "in-band error 4.43%" in state.job_step
    assert [e.text for e in state.log] == ["approach on PDMS", "MIIC stopped: AO limit"]
    assert state.alert.level == "warning"


class _DeadTarget:
    ao_range = (-10.0, 10.0)

    def __init__(self, exc: BaseException):
        self.exc = exc

    def status(self):
        raise self.exc


def test_a_lost_target_found_by_the_poller_is_reported_in_the_view():
    from spmdaq import TargetLost

    state, lock = ConsoleState(connection="connected"), threading.RLock()
    s = Session(state, lock)
    s.device = _DeadTarget(TargetLost("target closed the TCP connection"))
    s.poll_once()
    assert state.connection == "lost"
    assert state.alert.level == "error"
    text = render_text(state)
    assert "lost the target (target closed the TCP connection)" in text and "type c" in text
    with pytest.raises(ConsoleError, match="no target connected: type c"):
        s.require_device()


def test_an_unexpected_error_in_the_poller_thread_surfaces_in_the_view():
    state, lock = ConsoleState(connection="connected"), threading.RLock()
    s = Session(state, lock)
    s.device = _DeadTarget(RuntimeError("status decoder broke"))
    s.start()
    try:
        deadline = time.monotonic() + 5.0
        while state.alert is None and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        s.close()
    assert state.alert is not None
    assert state.alert.text == "status poller failed: status decoder broke"


def test_analyze_explains_a_record_without_analysis(tmp_path):
    from spmdaq.record import RunRecord

    path = tmp_path / "partial.h5"
    with RunRecord.create(path, config={"measurement": {}}, seeds={"measure": 0},
                          device={}, software_version="test") as rec:
        rec.complete_step("calibration")
    s = Session(ConsoleState(), threading.RLock())
    with pytest.raises(ConsoleError, match=r"holds no analysis \(record incomplete, last step "
                                           r"calibration\)"):
        s.analyze(str(path))
    with pytest.raises(ConsoleError, match="no such record"):
        s.analyze(str(tmp_path / "missing.h5"))
    with pytest.raises(ConsoleError, match="no measurement yet"):
        s.analyze(None)


def test_without_a_terminal_commands_run_in_order_and_errors_are_lines(monkeypatch):
    import spmdaq.discovery
    from spmdaq.console.app import ConsoleApp

    monkeypatch.setattr(spmdaq.discovery, "discover", lambda timeout=2.0: [])
    out = io.StringIO()
    app = ConsoleApp(None, stdin=io.StringIO("frobnicate\nlearn\nv\nconfig /nonexistent.toml\n"
                                             "c 7\nstatus\nhelp\n"), stdout=out)
    assert app.run() == 0  # stdin ended: the console leaves by itself
    text = out.getvalue()
    assert "[info] found 0 targets: type c N to connect" in text
    assert "[error] unknown command 'frobnicate': type h for the list of commands" in text
    assert "[error] learn: no target connected: type c to connect" in text
    assert "[error] save: no record yet: type m to measure first" in text
    assert "[error] config failed: cannot read config file /nonexistent.toml" in text
    assert "[error] connect: no offer 7: type d to look for targets again" in text
    assert "1)  emu://" in text  # the status print shows the offers
    assert " m  measure [CONFIG.toml] [OUT.h5]" in text
    assert "Traceback" not in text


# ------------------------------------------------------------------------------------ pty

ANSI = re.compile(r"\x1b\[[0-9;?]*[ -/]*[@-~]|\x1b\][^\x07]*\x07|\x1b[()][0-9A-Za-z]|\r")


class Screen:
    """The console's terminal output as text (escape sequences removed)."""

    def __init__(self, child, pexpect):
        self.child = child
        self.pexpect = pexpect
        self.raw = io.StringIO()
        child.logfile_read = self.raw
        self.mark = 0

    def text(self) -> str:
        return ANSI.sub("", self.raw.getvalue())

    def wait(self, pattern: str, timeout: float = 30.0) -> re.Match:
        """Wait until `pattern` appears in the output after the last `wait`."""
        deadline = time.monotonic() + timeout
        while True:
            text = self.text()
            m = re.search(pattern, text[self.mark:])
            if m:
                self.mark += m.end()
                return m
            if time.monotonic() > deadline or not self.child.isalive():
                raise AssertionError(f"{pattern!r} never appeared; the screen ended with:\n"
                                     f"{text[-3000:]}")
            try:
                self.child.read_nonblocking(65536, timeout=0.2)
            except (self.pexpect.TIMEOUT, self.pexpect.EOF):
                pass

    def send(self, line: str) -> None:
        self.mark = len(self.text())
        self.child.sendline(line)


def spawn_console(url: str, cwd: Path):
    pexpect = pytest.importorskip("pexpect")
    env = {k: v for k, v in os.environ.items() if k not in ("COLUMNS", "LINES")}
    env.update(TERM="xterm-256color", NO_COLOR="1",
               PYTHONPATH=os.pathsep.join([str(Path(__file__).parents[1]),
                                           env.get("PYTHONPATH", "")]))
    child = pexpect.spawn(sys.executable, ["-m", "spmdaq.console", "--device", url],
                          cwd=str(cwd), env=env, dimensions=(60, 130), encoding="utf-8",
                          codec_errors="replace", timeout=30)
    return child, Screen(child, pexpect)


def quit_console(child, screen: Screen) -> None:
    screen.send("q")
    child.expect(screen.pexpect.EOF, timeout=30)
    child.close()
    assert child.exitstatus == 0, screen.text()[-3000:]
    assert "Traceback" not in screen.text()


def test_console_in_a_pty_learns_stops_safely_and_reports_a_lost_target(emulated, tmp_path):
    config = tmp_path / "learn.toml"
    # a target error no run reaches keeps MIIC iterating until it is stopped
    config.write_text("[excitation]\nduration = 0.5\n[miic]\nmax_iterations = 10\n"
                      "target_error = 1e-9\n")
    # realtime: each 1.5 s trial is on screen for longer than a frame, so the stop key lands
    with emulated("--tcp", "127.0.0.1:0", "--clock", "realtime") as (url, proc):
        child, screen = spawn_console(url, tmp_path)
        try:
            screen.wait(r"connected to tcp://127\.0\.0\.1:\d+: spmdaq-sim")
            screen.wait(r"run\s+IDLE · TET")  # the poller has read the status
            screen.send("h")
            screen.wait(r"m\s+measure \[CONFIG\.toml\] \[OUT\.h5\]")
            screen.send("h")  # help off again
            screen.send("frobnicate")
            screen.wait(r"error: unknown command 'frobnicate': type h for the list")
            screen.send("l")
            screen.wait(r"error: learn: the tip is not in contact: type a to approach first")
            screen.send("a")
            screen.wait(r"in contact on pdms at the 10 nm setpoint")
            screen.wait(r"stage\s+pdms · z -?[\d.]+ µm · in contact")
            screen.send(f"config {config}")
            screen.wait(r"MIIC <= 10\s+iterations")
            screen.send("l")
            screen.wait(r"MIIC iteration [01]: in-band error", timeout=60)
            screen.mark = len(screen.text())
            child.send("s")  # the hot key: no Enter needed while a job runs
            m = screen.wait(r"learning stopped by the operator after (\d+) iterations?", 60)
            assert 1 <= int(m.group(1)) <= 3
            screen.wait(r"stage answers: pdms, in contact \(r retracts\)")
            screen.wait(r"drive\s+\+0\.000 V held between runs")
            screen.send("r")
            screen.wait(r"retracted by 2 µm")
            screen.wait(r"stage\s+pdms · z -?[\d.]+ µm · retracted")
            proc.kill()
            proc.wait(10)
            screen.wait(r"error: reading the target status failed: lost the target")
            screen.wait(r"· lost")
            screen.send("c")
            screen.wait(r"error: connect failed: .*(refused|lost the target)")
            quit_console(child, screen)
        finally:
            if child.isalive():
                child.terminate(force=True)


def test_console_in_a_pty_measures_and_shows_the_prony_table(emulated, tmp_path):
    from spmdaq.record import open_record

    config = tmp_path / "reduced.toml"
    # the host's [analysis] defaults describe the default (realistic) bench: spherical tip,
    # tip-scanning piezo, oscillator cantilever; on a TCP target the host cannot read these
    # from the emulator's configuration as `spmdaq measure` does for emu://
    config.write_text("[excitation]\nduration = 0.5\n[miic]\nmax_iterations = 3\n"
                      "[calibration]\nthermal_duration = 2.0\n")
    out = tmp_path / "bench.h5"
    with emulated("--tcp", "127.0.0.1:0", "--clock", "freerun") as (url, proc):
        child, screen = spawn_console(url, tmp_path)
        try:
            screen.wait(r"connected to tcp://")
            screen.send(f"m {config} {out}")
            screen.wait(r"measure · MIIC on pdms")
            m = screen.wait(r"measurement done: MIIC (\d) iterations|measure failed: .*", 600)
            assert m.group(0).startswith("measurement done"), m.group(0)
            j0 = float(screen.wait(r"J0\s+(\d\.\d{4}e-\d\d)").group(1))
            inst = screen.wait(r"instantaneous modulus 1/J\(0\)\s+([\d.]+) \+/- [\d.]+ kPa")
            relax = screen.wait(r"relaxed modulus 1/J0\s+([\d.]+) \+/- [\d.]+ kPa")
            screen.wait(rf"record\s+{re.escape(str(out))} \(complete\)")
            with open_record(out) as rec:
                assert rec.complete
                result = rec.json("analysis", "result")
            # the screen shows what the analysis wrote to the record ...
            assert j0 == pytest.approx(result["prony"]["J0"], rel=1e-4)
            assert float(inst.group(1)) * 1e3 == pytest.approx(
                result["moduli"]["instantaneous"], rel=1e-3)
            assert float(relax.group(1)) * 1e3 == pytest.approx(
                result["moduli"]["relaxed"], rel=1e-3)
            # ... and that is the emulated PDMS (the seed's Prony table), measured: 1/J(0) =
            # 617.3 kPa and 1/J0 = 109.8 kPa from the table. This reduced run (0.5 s copies)
            # reads 1/J(inf) ~5 % low on the as-built bench since the force curve after the
            # PDMS capture (issue 21, open: it changes the piezo's drive history before the
            # sapphire capture)
            assert float(inst.group(1)) * 1e3 == pytest.approx(1 / (SEED_J0 + sum(SEED_JI)),
                                                                rel=0.05)
            assert float(relax.group(1)) * 1e3 == pytest.approx(1 / SEED_J0, rel=0.10)
            assert j0 == pytest.approx(SEED_J0, rel=0.10)
            proc.kill()
            proc.wait(10)
            screen.wait(r"lost the target")
            quit_console(child, screen)
        finally:
            if child.isalive():
                child.terminate(force=True)


def test_library_log_records_reach_the_log_as_one_line_without_traceback():
    """python-can's socketcand puts a formatted traceback into its error text when the
    target drops the link: the operator sees the first line only, no 'Traceback'."""
    import logging

    from spmdaq.console.app import _LogToConsole

    got = []
    handler = _LogToConsole(type("S", (), {"log": lambda self, lv, t: got.append((lv, t))})())
    log = logging.getLogger("can.interfaces.socketcand.test")
    log.addHandler(handler)
    log.propagate = False
    try:
        log.error("Failed to receive: [Errno 104] Connection reset by peer  Traceback (most "
                  "recent call last):\n  File \"socketcand.py\", line 285\nConnectionResetError")
        log.info("not shown")
    finally:
        log.removeHandler(handler)
    assert got == [("error", "can.interfaces.socketcand.test: Failed to receive: [Errno 104] "
                             "Connection reset by peer")]


def test_an_exception_text_with_a_library_traceback_reads_as_its_first_part():
    """python-can's socketcand raises CanOperationError(f"Failed to receive: {exc}
    {traceback.format_exc()}"); the stage wraps it (StageError "stage link failed: ..."):
    the console's and the CLI's one line stops before the traceback."""
    import can

    from spmdaq.driver.stage import StageError
    from spmdaq.error_text import one_line

    tb = ('Traceback (most recent call last):\n  File "socketcand.py", line 285, in '
          '_recv_internal\n    chunk = self.__socket.recv(1024)\nConnectionResetError: '
          '[Errno 104] Connection reset by peer\n')
    inner = can.CanOperationError(f"Failed to receive: [Errno 104] Connection reset by peer "
                                  f" {tb}")
    got = one_line(StageError(f"stage link failed: {inner}"))
    # lower(): under pytest "Failed" is also an exception class's name (pytest's), in words
    assert got.lower() == ("stage link failed: failed to receive: [errno 104] connection "
                           "reset by peer")
    assert "Traceback" not in got and "\n" not in got


# ------------------------------------------------------------------------ the operator's day

# cheap settings: these tests check the console's guidance, reuse, resume and records, not
# the physics (test_console_in_a_pty_measures_and_shows_the_prony_table checks the moduli)
DAY_CONFIG = ("[excitation]\nduration = 0.25\n[miic]\nmax_iterations = 2\n"
              "[calibration]\nthermal_duration = 1.0\n")
REPO = Path(__file__).parents[1]


def spawn_console_logged(args: list[str], cwd: Path):
    """The console in a pty with its stderr kept apart, in `cwd/stderr.txt`."""
    import shlex

    pexpect = pytest.importorskip("pexpect")
    env = {k: v for k, v in os.environ.items() if k not in ("COLUMNS", "LINES")}
    env.update(TERM="xterm-256color", NO_COLOR="1",
               PYTHONPATH=os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]))
    line = " ".join(shlex.quote(a) for a in [sys.executable, "-m", "spmdaq", "console", *args])
    child = pexpect.spawn("/bin/sh", ["-c", f"exec {line} 2>stderr.txt"], cwd=str(cwd),
                          env=env, dimensions=(70, 160), encoding="utf-8",
                          codec_errors="replace", timeout=30)
    return child, Screen(child, pexpect)


def words_of(text: str, n: int = 6) -> str:
    """A pattern for the first `n` words of `text` as the console wraps them in a panel."""
    return r"[\s│]+".join(re.escape(w) for w in text.split()[:n])


def quit_cleanly(child, screen: Screen, cwd: Path) -> None:
    screen.send("q")
    child.expect(screen.pexpect.EOF, timeout=120)
    child.close()
    assert child.exitstatus == 0, screen.text()[-3000:]
    assert (cwd / "stderr.txt").read_text() == ""  # no "not properly shut down" either
    assert "Traceback" not in screen.text()


def test_console_guides_the_operators_day_reuses_what_it_did_and_resumes(tmp_path):
    from spmdaq.console.commands import DETAILS
    from spmdaq.plots import build_figures
    from spmdaq.record import open_record

    (tmp_path / "day.toml").write_text(DAY_CONFIG)
    child, screen = spawn_console_logged(["--device", "emu://", "--config", "day.toml"],
                                         tmp_path)
    try:
        screen.wait(r"connected to emu://: spmdaq-sim .*\(emulator tables of day\.toml\)", 120)
        screen.wait(r"· next: k calibrates the cantilever on sapphire")
        # h COMMAND explains every command, more than its one-line summary
        for spec in COMMANDS:
            screen.send(f"h {spec.key}")
            screen.wait(rf"h {spec.name}[─ ]")
            screen.wait(words_of(DETAILS[spec.name]))
        screen.send("h")  # the explanation off again
        screen.send("k")
        k = screen.wait(r"calibrated: k = ([\d.]+) N/m \+/- [\d.]+%, invols = ([\d.]+) nm/V", 300)
        screen.wait(r"· next: a approaches PDMS to the setpoint")
        screen.wait(r"calibration\s+k [\d.]+ N/m \+/- [\d.]+% · invols [\d.]+ nm/V \+/- "
                    r"[\d.]+% \(calibrated by k at \d\d:\d\d:\d\d\)")
        screen.send("a")
        screen.wait(r"in contact on pdms at the 10 nm setpoint", 120)
        screen.wait(r"· next: l learns the drive on this contact")
        screen.send("l")
        screen.wait(r"MIIC \w+ after \d iterations", 300)
        screen.wait(r"· next: m measures \(it reuses this drive\)")
        screen.wait(r"normal load\s+[\d.]+ [pn]N = k x mean deflection [\d.]+ nm of park run 1")
        screen.send("m day.h5")
        screen.wait(r"measure reuses the calibration of k at \d\d:\d\d:\d\d")
        screen.wait(r"measure redoes the approaches and force curves")
        screen.wait(r"measure reuses the drive learned by l at \d\d:\d\d:\d\d \(\d iterations")
        screen.wait(r"MIIC: going on from trial \d of the console session", 300)
        m = screen.wait(r"measurement done: MIIC \d iterations|measure failed: .*", 600)
        assert m.group(0).startswith("measurement done"), m.group(0)
        screen.wait(r"instantaneous modulus 1/J\(0\)\s+[\d.]+ \+/- [\d.]+ kPa")
        screen.wait(r"· next: n shows the analysis, p draws the figures, v DEST copies day\.h5")
        screen.send("n")
        screen.wait(r"moduli: instantaneous [\d.]+ \+/- [\d.]+ kPa, relaxed [\d.]+ \+/- "
                    r"[\d.]+ kPa \(1 sigma\)")
        screen.wait(r"· next: p draws the figures of day\.h5")
        screen.send("p")
        screen.wait(r"5 figures in \S+figures: fig2_deflection, fig3_spectra, fig4_creep", 300)
        screen.wait(r"· next: open the PNG files in")
        screen.send("v copy")
        screen.wait(r"record copied to \S*copy\.h5")
        # a stopped measurement says how to go on, and u makes the record complete
        screen.send("m stop.h5")
        screen.wait(r"approach on PDMS", 300)
        child.send("s")  # the hot key
        screen.wait(r"measure stopped by the operator; stop\.h5 keeps what was done: u "
                    r"\(resume\) continues it \(or spmdaq measure --resume stop\.h5\)", 300)
        screen.wait(r"· next: u continues stop\.h5")
        with open_record(tmp_path / "stop.h5") as rec:
            assert not rec.complete and "calibration" in rec.steps
        screen.send("u")
        screen.wait(r"resuming stop\.h5")
        m = screen.wait(r"measurement done: MIIC \d iterations|measure failed: .*", 600)
        assert m.group(0).startswith("measurement done"), m.group(0)
        quit_cleanly(child, screen, tmp_path)
    finally:
        if child.isalive():
            child.terminate(force=True)
    assert (tmp_path / "copy.h5").is_file()
    with open_record(tmp_path / "stop.h5") as rec:
        assert rec.complete and {"capture_pdms", "capture_sapphire"} <= set(rec.steps)
    with open_record(tmp_path / "day.h5") as rec:
        assert rec.complete
        cal = rec["calibration"].attrs
        emulator = rec.config["emulator"]
        result = rec.json("analysis", "result")
    # the measurement used the calibration of k (the console printed 4 digits of it)
    assert float(cal["spring_constant"]) == pytest.approx(float(k.group(1)), rel=1e-3)
    assert float(cal["invols_nm_per_volt"]) == pytest.approx(float(k.group(2)), rel=1e-3)
    # the record knows it was made on the emulator: fig4_creep draws the true J(t) of the
    # emulator's PDMS table (computed here from the seed's table), next to the 1-sigma band
    assert emulator is not None and emulator["samples.pdms.J0"] == pytest.approx(SEED_J0)
    figures, _ = build_figures(tmp_path / "day.h5")
    ax = figures["fig4_creep"].axes[0]
    truth = next(line for line in ax.get_lines()
                 if line.get_label().startswith("emulator truth"))
    t = np.asarray(truth.get_xdata())
    expected = SEED_J0 + sum(j * np.exp(-t / tau) for j, tau in zip(SEED_JI, SEED_TAU,
                                                                      strict=True))
    np.testing.assert_allclose(truth.get_ydata(), expected, rtol=1e-9)
    assert np.allclose(t, result["creep"]["t"])
    assert any("uncertainty" in c.get_label() for c in ax.collections)


def test_console_maps_a_composite_site_and_analyses_the_map(tmp_path):
    child, screen = spawn_console_logged(
        ["--device", "emu://", "--config", str(REPO / "examples/maps/two_phase.toml")],
        tmp_path)
    try:
        screen.wait(r"connected to emu://: spmdaq-sim", 120)
        screen.send("x nowhere 2x2 1e-6 bad.h5")  # refused before a record exists ...
        screen.wait(r"error: map failed: site 'nowhere' is not one the stage offers", 120)
        screen.wait(r"record\s+none yet")  # ... and the status names no record
        assert not (tmp_path / "bad.h5").exists()
        screen.send("x blend 4x4 16e-6 blend.h5")
        screen.wait(r"map 4x4 · \d+/16 pixels", 300)
        screen.wait(r"map done: \d+/16 pixels ok", 1200)
        screen.wait(r"· next: n analyses every pixel of blend\.h5")
        screen.send("n")
        m = screen.wait(r"map 4x4 of \S+blend\.h5: (\d+) pixels analysed|analyze failed.*", 900)
        assert m.group(0).startswith("map 4x4"), m.group(0)
        assert int(m.group(1)) >= 12
        screen.wait(r"instantaneous modulus [\d.]+ [kM]Pa \.\. [\d.]+ [kM]Pa, median [\d.]+ \+/- "
                    r"[\d.]+ [kM]Pa")
        screen.wait(r"instantaneous modulus \(n: analysed\)")
        screen.wait(r"· next: p draws the figures of blend\.h5")
        quit_cleanly(child, screen, tmp_path)
    finally:
        if child.isalive():
            child.terminate(force=True)
    import h5py

    with h5py.File(tmp_path / "blend.h5", "r") as f:
        e0 = f["analysis/maps/instantaneous_modulus"][()]
    # the blend is two phases 3.2x apart in 1/J(0) (the example's tables): both are seen
    soft = 1 / (9.11e-6 - 7.49e-6)
    stiff = 1 / (2.5e-6 - 2.0e-6)
    assert np.nanmin(e0) < 1.6 * soft and np.nanmax(e0) > 0.6 * stiff


def test_measure_reuses_the_sessions_calibration_and_drive_only_while_valid():
    from spmdaq.plans.broadband import Calibration

    s = Session(ConsoleState(), threading.RLock())
    reuse, lines = s._reuse_state()
    assert reuse is None
    assert lines[0] == "calibrates on sapphire (no k in this session)"
    assert lines[-1] == "learns the drive (no l in this session)"
    s.url, s.generation = "emu://", 3
    s.calibration = Calibration(0.0606, 89.86, "calibrated", uncertainty={
        "spring_constant_rel_std": 0.028})
    s.calibration_key = s._validity("calibration")
    s.state.calibration_time = "16:53:57"
    drive = np.linspace(-1, 1, 8)
    s.learned = {"drive": drive, "probe": ({"drive": drive, "response": drive * 1e-8},
                                           {"alpha": 0.5, "dc_input": 0.1, "dc_gain": 2.0,
                                            "peak_gain": 3.0}),
                 "iterations": 2, "verdict": "converged", "in_band": 0.031, "time": "16:55:02",
                 "calibration": s.calibration.record_attrs(),
                 "metrics": [{"rms_error": 0.9, "rms_error_full_band": 1.0, "max_error": 1.1,
                              "dc_error": 0.0}, {"rms_error": 0.031, "rms_error_full_band":
                              0.05, "max_error": 0.07, "dc_error": 0.0}],
                 "key": s._validity("measure", "excitation", "miic", "calibration")}
    reuse, lines = s._reuse_state()
    assert lines == [
        "reuses the calibration of k at 16:53:57 (k 0.0606 N/m, invols 89.86 nm/V)",
        "redoes the approaches and force curves: the measurement resets the target, so its "
        "record is seeded and reproducible",
        "reuses the drive learned by l at 16:55:02 (2 iterations, in-band error 3.10%): MIIC "
        "goes on from it"]
    assert reuse.recorded is False and reuse.origin == "console session"
    assert reuse.calibration["spring_constant"] == 0.0606
    assert reuse.calibration["spring_constant_rel_std"] == 0.028
    np.testing.assert_array_equal(reuse.last_drive, drive)
    assert reuse.next_iteration == 2 and len(reuse.miic_metrics) == 2
    assert reuse.probe["alpha"] == 0.5 and set(reuse.probe_data) == {"drive", "response"}
    # a changed excitation invalidates the drive, not the calibration
    s.cfg["excitation"]["duration"] = 2.0
    reuse, lines = s._reuse_state()
    assert lines[0].startswith("reuses the calibration") and reuse.probe is None
    assert lines[-1] == "learns the drive again: the target or the config changed since l"
    # a reconnect invalidates both
    s.generation += 2
    reuse, lines = s._reuse_state()
    assert reuse is None
    assert lines[0] == ("redoes the calibration: the target or the [calibration] table "
                        "changed since k")


def test_save_adds_h5_resume_needs_a_stop_and_h_explains_without_a_terminal(tmp_path,
                                                                            monkeypatch):
    import spmdaq.discovery
    from spmdaq.console.app import ConsoleApp
    from spmdaq.console.commands import DETAILS, explain
    from spmdaq.console.session import _with_suffix

    assert _with_suffix(str(tmp_path / "copy")) == tmp_path / "copy.h5"
    assert _with_suffix(str(tmp_path / "copy.hdf5")) == tmp_path / "copy.hdf5"
    assert _with_suffix(str(tmp_path)) == tmp_path  # a directory stays one
    assert explain("m").startswith("m  measure [CONFIG.toml] [OUT.h5]: the whole measurement")
    assert DETAILS["measure"] in explain("measure")
    assert set(DETAILS) == {c.name for c in COMMANDS}  # every command has an explanation
    s = Session(ConsoleState(), threading.RLock())
    with pytest.raises(ConsoleError, match="nothing was stopped in this session: u RECORD"):
        s.resume(None)
    with pytest.raises(ConsoleError, match="no such record"):
        s.resume(str(tmp_path / "missing.h5"))
    monkeypatch.setattr(spmdaq.discovery, "discover", lambda timeout=2.0: [])
    out = io.StringIO()
    app = ConsoleApp(None, stdin=io.StringIO("h resume\nh frobnicate\n"), stdout=out)
    assert app.run() == 0
    text = out.getvalue()
    assert DETAILS["resume"] in text
    assert "[error] help: unknown command 'frobnicate': type h for the list" in text

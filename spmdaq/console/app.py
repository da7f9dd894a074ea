"""The console loop: keys and command lines in, the rich live view out.

Threads: the main thread renders (rich Live, at most REFRESH_HZ, plus an immediate redraw
per keystroke) and dispatches commands; an input thread reads the keyboard; the session's
poller reads status; one worker runs the current job. Without a terminal on stdout the
console prints its log lines instead of the live view and reads whole lines from stdin.
"""

from __future__ import annotations

import codecs
import logging
import os
import queue
import sys
import threading
import warnings
from typing import TextIO

from rich.console import Console
from rich.live import Live
from rich.text import Text

from spmdaq.console.commands import (
    CommandError,
    ParsedCommand,
    explain,
    help_text,
    lookup,
    parse,
)
from spmdaq.console.errors import ConsoleError, describe
from spmdaq.console.session import EMU_URL, Session
from spmdaq.console.state import ConsoleState
from spmdaq.console.view import render, render_text
from spmdaq.error_text import TRACEBACK, scrub, words

REFRESH_HZ = 4.0
CTRL_C, CTRL_D, CTRL_U = "\x03", "\x04", "\x15"


class ConsoleApp:
    """`ConsoleApp(url).run()` runs the console until quit; returns the exit code."""

    def __init__(self, device_url: str | None, *, stdin: TextIO | None = None,
                 stdout: TextIO | None = None, config: str | None = None):
        self.device_url = device_url
        self.stdin = stdin or sys.stdin
        self.stdout = stdout or sys.stdout
        self.state = ConsoleState()
        self.lock = threading.RLock()
        self.events: queue.Queue[tuple] = queue.Queue()
        self.tty = _isatty(self.stdout)
        self.keys = self.tty and _isatty(self.stdin)
        self.state.interactive_keys = self.keys
        self.session = Session(self.state, self.lock, on_log=self._on_log)
        if config is not None:
            self.session.set_config(config)  # checked before anything starts
        self.quit_requested = False
        self.force_quit = False  # leave even if the running job has not ended
        self._print_lock = threading.Lock()
        self._term_saved = None
        self._display_error = False
        self._log_drawn = 0  # log lines the live view has drawn

    # ---------------------------------------------------------------- output

    def _on_log(self, level: str, text: str) -> None:
        if not self.tty:
            with self._print_lock:
                print(f"[{level}] {text}", file=self.stdout, flush=True)

    def _frame(self, console: Console):
        self.session.tick()
        with self.lock:
            try:
                # one new log line per frame: a burst of lines is drawn line by line
                # (frames follow at once while some wait), so none scrolls by unseen
                self._log_drawn = min(self.state.log_total, self._log_drawn + 1)
                return render(self.state, height=console.size.height,
                              width=console.size.width, log_upto=self._log_drawn)
            except Exception as exc:  # a display bug must not take the console down
                if not self._display_error:
                    self._display_error = True
                    self.state.add_log("error", describe(exc, "drawing the screen"))
                return Text(f"display error: {exc}; type q to quit")

    # ---------------------------------------------------------------- run

    def run(self) -> int:
        handler = _LogToConsole(self.session)
        logging.getLogger().addHandler(handler)
        old_showwarning = warnings.showwarning
        # a library's warning reads as its text (the log line says "warning"), no class name
        warnings.showwarning = lambda message, category, *a, **k: self.session.log(
            "warning", scrub(str(message)) or words(category.__name__))
        try:
            self._start_input()
            self.session.start()
            if self.device_url:
                self._command_line(f"connect {self.device_url}")
            else:
                self._start("discover", self.session.discover)
            if self.tty:
                self._run_live()
            else:
                self._run_plain()
        finally:
            self._restore_terminal()
            # closed while the console's log handler still takes library messages (python-can
            # warns on a bus it tears down): nothing reaches stderr on the way out
            self.session.close()
            warnings.showwarning = old_showwarning
            logging.getLogger().removeHandler(handler)
        return 0

    def _run_live(self) -> None:
        console = Console(file=self.stdout)
        with Live(self._frame(console), console=console, auto_refresh=False,
                  transient=False, redirect_stdout=False, redirect_stderr=False,
                  vertical_overflow="crop") as live:
            while not self._finished():
                with self.lock:
                    backlog = self.state.log_total > self._log_drawn
                self._step(timeout=0.0 if backlog else 1.0 / REFRESH_HZ)
                live.update(self._frame(console), refresh=True)
        with self._print_lock:
            print("spmdaq console: bye", file=self.stdout, flush=True)

    def _run_plain(self) -> None:
        while not self._finished():
            self._step(timeout=1.0 / REFRESH_HZ)
            self.session.tick()

    def _finished(self) -> bool:
        return self.quit_requested and (self.session.busy is None or self.force_quit)

    def _step(self, timeout: float) -> None:
        """Handle the events that arrive within `timeout` s (keys, lines, interrupts).

        Lines read from a pipe or file (no keyboard) wait for the running job to end, so a
        script of commands runs in order."""
        try:
            if not self.keys and self.session.busy is not None:
                self.session.wait_job(timeout)
                return
            event = self.events.get(timeout=timeout)
            while True:
                self._handle(event)
                if not self.keys and self.session.busy is not None:
                    return  # the next line waits for this job
                event = self.events.get_nowait()
        except queue.Empty:
            pass
        except KeyboardInterrupt:  # SIGINT (only without a terminal: keys handle Ctrl-C)
            self._interrupt()

    def _handle(self, event: tuple) -> None:
        kind = event[0]
        if kind == "line":
            self._command_line(event[1])
        elif kind == "interrupt":
            self._interrupt()
        elif kind == "eof":  # scripted input ended: finish the running job, then leave
            self.quit_requested = True

    def _interrupt(self) -> None:
        """Ctrl-C: stop the running job; again while it stops (or when idle): quit."""
        with self.lock:
            stopping = self.state.stopping
        if stopping or self.quit_requested:
            self.quit_requested = self.force_quit = True
            self.session.log("warning", "leaving without waiting for the job to stop")
        elif self.session.stop():
            self.session.log("warning", "stopping at the next safe point (Ctrl-C again to quit)")
        else:
            self.quit_requested = True

    # ---------------------------------------------------------------- commands

    def _command_line(self, line: str) -> None:
        with self.lock:
            self.state.alert = None
        try:
            cmd = parse(line)
        except CommandError as exc:
            self.session.log("error", str(exc))
            return
        if cmd is None:
            return
        try:
            self._dispatch(cmd)
        except (ConsoleError, CommandError) as exc:
            self.session.log("error", f"{cmd.name}: {exc}")
        except Exception as exc:  # one readable line, never a traceback
            self.session.log("error", describe(exc, cmd.name))

    def _dispatch(self, cmd: ParsedCommand) -> None:
        s, args = self.session, cmd.args
        name = cmd.name
        if cmd.spec.needs_target:
            s.require_device()
        if name == "connect":
            self._start("connect", s.connect, self._url_for(args[0] if args else None))
        elif name == "discover":
            self._start("discover", s.discover)
        elif name == "calibrate":
            self._start("calibrate", s.calibrate)
        elif name == "approach":
            self._start("approach", s.approach)
        elif name == "retract":
            self._start("retract", s.retract)
        elif name == "swap":
            self._start("swap", s.swap, args[0] if args else None)
        elif name == "learn":
            self._start("learn", s.learn)
        elif name == "measure":
            config = next((a for a in args if a.endswith(".toml")), None)
            out = next((a for a in args if not a.endswith(".toml")), None)
            if len(args) == 2 and (config is None or out is None):
                raise ConsoleError("usage: m [CONFIG.toml] [OUT.h5]")
            if config is not None:
                s.set_config(config)  # checked now, before the job starts
            self._start("measure", s.measure, None, out)
        elif name == "map":
            if args[:1] == ("resume",) and len(args) == 2:
                self._start("map", s.map, None, None, None, args[1], True)
            elif len(args) in (3, 4) and args[0] != "resume":
                self._start("map", s.map, args[0], args[1], args[2],
                            args[3] if len(args) == 4 else None, False)
            else:
                raise ConsoleError("usage: x SITE NXxNY SIZE [OUT.h5]  or  x resume OUT.h5")
        elif name == "resume":
            self._start("resume", s.resume, args[0] if args else None)
        elif name == "stop":
            if not s.stop():
                s.log("info", "nothing to stop")
        elif name == "analyze":
            self._start("analyze", s.analyze, args[0] if args else None)
        elif name == "plot":
            self._start("plot", s.plot, args[0] if args else None)
        elif name == "save":
            s.log("info", s.save(args[0] if args else None))
        elif name == "config":
            if args:
                s.set_config(args[0])
            cfg = s.cfg
            s.log("info", f"config {s.config_path or 'defaults'}: excitation "
                  f"{cfg['excitation']['duration']:g} s x {cfg['excitation']['copies']}, MIIC "
                  f"<= {cfg['miic']['max_iterations']} iterations, normal load "
                  f"{cfg['measure']['normal_load'] * 1e9:g} nm")
        elif name == "peek":
            self._start("peek", s.peek)
        elif name == "status":
            if self.tty:
                s.log("info", "the status is always on screen")
            else:
                s.poll_once()
                with self.lock, self._print_lock:
                    print(render_text(self.state, width=100), file=self.stdout, flush=True)
        elif name == "help":
            if args:
                text = explain(args[0])  # CommandError for an unknown command
                if self.tty:
                    with self.lock:
                        self.state.help_command = lookup(args[0]).name
                        self.state.show_help = False
                else:
                    with self._print_lock:
                        print(text, file=self.stdout, flush=True)
            elif self.tty:
                with self.lock:
                    shown = self.state.show_help or self.state.help_command is not None
                    self.state.show_help = not shown
                    self.state.help_command = None
            else:
                with self._print_lock:
                    print(help_text(), file=self.stdout, flush=True)
        elif name == "quit":
            if s.stop():
                s.log("warning", "stopping the running job, then quitting")
            self.quit_requested = True

    def _url_for(self, arg: str | None) -> str:
        """connect's argument: an offer number, a URL, or none (reconnect / first offer)."""
        with self.lock:
            offers = list(self.state.offers)
        if arg is None:
            if self.session.url:
                return self.session.url
            return offers[0].url if offers else EMU_URL
        if arg.isdigit():
            i = int(arg)
            if not 1 <= i <= len(offers):
                raise ConsoleError(f"no offer {i}: type d to look for targets again")
            return offers[i - 1].url
        if "://" not in arg:
            raise ConsoleError(f"'{arg}' is not a target URL (tcp://HOST:PORT, serial://PORT, "
                               "emu://) or an offer number")
        return arg

    def _start(self, name: str, fn, *args) -> None:
        self.session.start_job(name, fn, *args)

    # ---------------------------------------------------------------- input

    def _start_input(self) -> None:
        target = self._read_keys if self.keys else self._read_lines
        if self.keys:
            self._raw_terminal()
        threading.Thread(target=target, name="console-input", daemon=True).start()

    def _read_lines(self) -> None:
        try:
            for line in self.stdin:
                self.events.put(("line", line.rstrip("\r\n")))
        except (OSError, ValueError):
            pass
        self.events.put(("eof",))

    def _read_keys(self) -> None:
        """Keys from the terminal (no echo, no line discipline): the view shows the line."""
        fd = self.stdin.fileno()
        decoder = codecs.getincrementaldecoder("utf-8")("replace")
        escape = 0
        while True:
            try:
                data = os.read(fd, 1024)
            except OSError:
                data = b""
            if not data:
                self.events.put(("eof",))
                return
            for ch in decoder.decode(data):
                if escape == 1:  # ESC [ ... final byte: arrow keys and friends are ignored
                    escape = 2 if ch in "[O" else 0
                    continue
                if escape == 2:
                    escape = 0 if "@" <= ch <= "~" else 2
                    continue
                self._key(ch)
                if ch == "\x1b":
                    escape = 1

    def _key(self, ch: str) -> None:
        submit = None
        with self.lock:
            buf = self.state.prompt
            if ch in "\r\n":
                submit, self.state.prompt = buf, ""
            elif ch in ("\x7f", "\b"):
                self.state.prompt = buf[:-1]
            elif ch == CTRL_U:
                self.state.prompt = ""
            elif ch == CTRL_C:
                self.state.prompt = ""
                self.events.put(("interrupt",))
            elif ch == CTRL_D and not buf:
                submit = "quit"
            elif ch == "s" and not buf and self.state.job is not None:
                submit = "stop"  # hot key while a job runs: no Enter needed
            elif ch.isprintable():
                self.state.prompt = buf + ch
        self.events.put(("line", submit) if submit is not None else ("key",))

    def _raw_terminal(self) -> None:
        import termios

        fd = self.stdin.fileno()
        try:
            self._term_saved = termios.tcgetattr(fd)
        except termios.error:
            self._term_saved = None
            return
        mode = termios.tcgetattr(fd)
        # no echo, no line editing, and no signals: Ctrl-C arrives as a key, so it stops the
        # job instead of hitting every process on the terminal (the embedded emulator too)
        mode[3] &= ~(termios.ECHO | termios.ICANON | termios.ISIG)
        mode[6][termios.VMIN] = 1
        mode[6][termios.VTIME] = 0
        termios.tcsetattr(fd, termios.TCSADRAIN, mode)

    def _restore_terminal(self) -> None:
        if self._term_saved is None:
            return
        import termios

        try:
            termios.tcsetattr(self.stdin.fileno(), termios.TCSADRAIN, self._term_saved)
        except (termios.error, OSError, ValueError):
            pass
        self._term_saved = None
        self._display_error = False


class _LogToConsole(logging.Handler):
    """Library warnings (python-can, zeroconf) go to the console's log, not over the view."""

    def __init__(self, session: Session):
        super().__init__(level=logging.WARNING)
        self.session = session

    def emit(self, record: logging.LogRecord) -> None:
        try:
            level = "error" if record.levelno >= logging.ERROR else "warning"
            # one line for the operator: some libraries (python-can's socketcand) put a
            # formatted traceback into the message text itself
            text = record.getMessage().split(TRACEBACK)[0]
            text = " ".join(text.split()) or "(no message)"
            self.session.log(level, f"{record.name}: {text}")
        except Exception:  # logging must never break the console
            pass


def _isatty(stream) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False


def main(device_url: str | None, config: str | None = None) -> int:
    """Run the bench console on `device_url` (None: discover targets, offer the emulator),
    with the measurement config `config` (a TOML file; None: the defaults).

    Returns the exit code: 0 after `quit` (or the end of scripted input), 2 if `config`
    cannot be used (one line on stderr), 1 if the console itself could not run."""
    from spmdaq.measure.config import MeasureConfigError

    try:
        app = ConsoleApp(device_url, config=config)
    except (MeasureConfigError, OSError) as exc:
        print(f"spmdaq console: --config {config}: {describe(exc, 'reading the config')}",
              file=sys.stderr)
        return 2
    try:
        return app.run()
    except Exception as exc:
        print(f"spmdaq console: {describe(exc, 'the console')}", file=sys.stderr)
        return 1

"""The `spmdaq` command line: one subcommand per job."""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys
import threading

EXIT_STATUS_HELP = """exit status:
  0    success
  1    the verb failed (one line on stderr: what failed and what is on disk)
  2    usage or configuration error (a bad flag, key or value; nothing was started)
  130  interrupted (Ctrl-C); a run record keeps its completed steps

global options (before or after the verb): -q/--quiet, -v/--verbose, --log FILE"""


class DefaultsHelpFormatter(argparse.HelpFormatter):
    """Help that shows each option's default, "(default: X)", where it has a real one (not
    None or False) and the help text does not already say it."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if (default not in (None, False, argparse.SUPPRESS) and "default" not in text
                and action.option_strings and action.nargs != 0):
            text += " (default: %(default)s)"
        return text


class CliParser(argparse.ArgumentParser):
    """argparse with one-line errors: `spmdaq VERB: error: WHAT (see spmdaq VERB --help)`.

    Subparsers inherit the class, so every verb's usage errors are one line, exit status 2,
    and every verb's --help shows the defaults (`DefaultsHelpFormatter`).
    """

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", DefaultsHelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {_one_line(message)} (see {self.prog} --help)\n")


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def error_line(exc: BaseException) -> str:
    """One readable line for an exception that ends a command (no traceback, no Python
    exception class name): `spmdaq.error_text.one_line`. Every verb's error goes through
    here, whether the verb prints it or `main` does."""
    from spmdaq.error_text import one_line

    return one_line(exc)


def exit_status(exc: BaseException) -> int:
    """2 for configuration and usage errors (a bad key or value), 1 for everything else."""
    return 2 if type(exc).__name__.endswith("ConfigError") else 1


def _file_state(path: str | None) -> tuple[int, int, int] | None:
    try:
        st = os.stat(path) if path else None
    except OSError:
        return None
    return None if st is None else (st.st_ino, st.st_size, st.st_mtime_ns)


def record_outcome(path: str, before: tuple[int, int, int] | None) -> str:
    """What a failed run left at `path`, compared with the file's state `before` the run."""
    after = _file_state(path)
    if after is None:
        return "no run record was written" if before is None else f"{path} was removed"
    if after == before:
        return f"{path} was not changed"
    from spmdaq.record import open_record

    try:
        with open_record(path) as reader:
            steps, complete = reader.steps, reader.complete
    except Exception as exc:  # noqa: BLE001 - reported, not raised
        return f"the run record {path} could not be read back ({error_line(exc)})"
    if complete:
        return f"the run record {path} is complete"
    last = f" (last: {steps[-1]})" if steps else ""
    return (f"the run record {path} keeps {len(steps)} completed steps{last}, marked "
            f"incomplete; continue it with: spmdaq measure --resume {path}")


def _emulate_nidaqmx(args: argparse.Namespace, config) -> int:
    """`spmdaq emulate --nidaqmx-grpc HOST:PORT`: the emulated NI device (NiDAQmx gRPC)."""
    host, _, port_text = args.nidaqmx_grpc.rpartition(":")
    host = host or "127.0.0.1"
    try:
        port = int(port_text)
    except ValueError:
        print(f"spmdaq emulate: --nidaqmx-grpc wants HOST:PORT, got {args.nidaqmx_grpc!r}",
              file=sys.stderr)
        return 2
    if args.advertise or args.token:
        print("spmdaq emulate: --advertise and --token are for the spmdaq protocol, not "
              "with --nidaqmx-grpc", file=sys.stderr)
        return 2
    from firmware_sim.server.links import is_loopback

    if not is_loopback(host):
        print("spmdaq emulate: the emulated NI device serves gRPC without authentication; "
              "bind a loopback address (127.0.0.1)", file=sys.stderr)
        return 2
    try:
        from firmware_sim.server.nidaqmx_grpc import start_nidaqmx_target
    except ImportError as exc:
        print(f"spmdaq emulate: --nidaqmx-grpc needs nidaqmx[grpc] ({exc}); "
              "pip install 'spmdaq[ni]'", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    target = start_nidaqmx_target(config, host=host, port=port, clock=args.clock)
    print(f"listening {target.url}", flush=True)
    print(f"stage {target.stage.endpoint}  clock {target.core.engine.clock_name}  "
          f"reset seed {config['noise.seed']} unless the client sends one  "
          f"(clients open {target.url}&can=<stage>)",
          flush=True)
    try:
        stop.wait()
    finally:
        target.stop()
    return 0


def _cmd_emulate(args: argparse.Namespace) -> int:
    from firmware_sim import ConfigError, load_config
    from firmware_sim.config import DEFAULT_CONFIG_TEXT

    try:
        config = load_config(args.config)
    except ConfigError as exc:
        print(f"spmdaq emulate: {exc}", file=sys.stderr)
        return 2
    if args.print_config:
        sys.stdout.write(DEFAULT_CONFIG_TEXT if args.config is None else config.to_toml())
        return 0
    if args.print_truth:  # this unit's drawn true values (for tests; the host never reads them)
        from firmware_sim.variation import truth_toml

        sys.stdout.write(truth_toml(config))
        return 0
    if args.nidaqmx_grpc:
        return _emulate_nidaqmx(args, config)
    from firmware_sim.server.run import serve_until_signalled, start_target

    if args.serial and args.tcp:
        print("spmdaq emulate: choose one of --serial and --tcp", file=sys.stderr)
        return 2
    host, port = "127.0.0.1", 0
    if args.tcp:
        host, _, port_text = args.tcp.rpartition(":")
        try:
            port = int(port_text)
        except ValueError:
            print(f"spmdaq emulate: --tcp wants HOST:PORT, got {args.tcp!r}", file=sys.stderr)
            return 2
        host = host or "127.0.0.1"
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    from firmware_sim.server.links import is_loopback

    token = args.token
    if token is None and args.tcp and not is_loopback(host):
        import secrets

        token = secrets.token_urlsafe(16)
    target = start_target(config, link="serial" if args.serial else "tcp", host=host,
                          port=port, clock=args.clock, advertise=args.advertise, token=token)
    print(f"listening {target.url}", flush=True)
    if token is not None:
        print(f"token {token}  (clients open tcp://HOST:PORT?token=...)", flush=True)
    print(f"stage {target.stage.endpoint}  clock {target.core.engine.clock_name}  "
          f"{config['daq.sample_rate']:g} S/s", flush=True)
    serve_until_signalled(target, stop)
    return 0


def reuse_freed_memory() -> None:
    """Ask glibc's allocator to keep freed large blocks for reuse rather than hand them back
    to the kernel (mallopt: M_MMAP_THRESHOLD 32 MiB, its maximum; M_TRIM_THRESHOLD 1 GiB;
    M_TOP_PAD 64 MiB). An analysis makes and drops arrays of 7-30 MB hundreds of times, and
    every fresh mapping of them is zero-filled page by page: ~0.3 s of system time in
    `spmdaq analyze` of a default record, ~0.1 s with the blocks reused. The process keeps
    its peak memory until it ends. A no-op where the C library is not glibc."""
    import ctypes

    try:
        libc = ctypes.CDLL("libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return
    for param, value in ((-3, 32 << 20), (-1, 1 << 30), (-2, 64 << 20)):
        mallopt(ctypes.c_int(param), ctypes.c_int(value))


def busy(args: argparse.Namespace, what: str):
    """A spinner with the elapsed time on stderr while a verb works (a terminal only, not
    with -q): the progress of the verbs that have no count to show."""
    if getattr(args, "quiet", False) or not sys.stderr.isatty():
        return contextlib.nullcontext()
    from rich.console import Console

    return Console(stderr=True).status(f"{what} ...")


class _LazyView:
    """A live view shown from the first progress report on: a run refused by its pre-checks
    prints its one error line and nothing else."""

    def __init__(self, view):
        self._view = view
        self._live = False

    def __enter__(self) -> _LazyView:
        return self

    def __exit__(self, *exc) -> None:
        if self._live:
            self._view.__exit__(*exc)

    def __call__(self, kind: str, payload) -> None:
        if not self._live:
            self._view.__enter__()
            self._live = True
        self._view(kind, payload)


def _cmd_measure(args: argparse.Namespace) -> int:
    from spmdaq.measure.config import MeasureConfigError
    from spmdaq.measure.run import MeasureOptions, build_config, run_measurement
    from spmdaq.measure.view import MeasureView, print_result

    opts = MeasureOptions(device=args.device, config=args.config, out=args.out,
                          json=args.json, seed=args.seed, max_iterations=args.max_iterations,
                          target_error=args.target_error, resume=args.resume,
                          overwrite=args.overwrite)
    target = args.resume or args.out
    before = _file_state(target)
    try:
        cfg, _ = build_config(opts)
        if args.quiet:  # no live view: only the result, or the one error line
            out = run_measurement(opts, reporter=logged(None))
        else:
            with _LazyView(MeasureView(cfg["miic"]["max_iterations"])) as view:
                out = run_measurement(opts, reporter=logged(view))
    except MeasureConfigError as exc:
        print(f"spmdaq measure: {error_line(exc)}; {record_outcome(target, before)}",
              file=sys.stderr)
        return 2
    except (Exception, KeyboardInterrupt) as exc:  # one line: the error, what is on disk
        print(f"spmdaq measure: failed: {error_line(exc)}; "
              f"{record_outcome(target, before)}", file=sys.stderr)
        return 130 if isinstance(exc, KeyboardInterrupt) else 1
    print_result(out)  # the run ends with its result: moduli, model, J(t), record
    return 0


def _cmd_calibrate(args: argparse.Namespace) -> int:
    """`spmdaq calibrate thermal|sensitivity|zsensor|tip`: one calibration alone."""
    import json

    from spmdaq.measure.calibrate import CalibrateOptions, run_calibration
    from spmdaq.measure.config import MeasureConfigError

    opts = CalibrateOptions(args.calibration, device=args.device, config=args.config,
                            out=args.out, json=args.json, seed=args.seed,
                            overwrite=args.overwrite)
    before = _file_state(args.out)
    try:
        out = run_calibration(opts)
    except MeasureConfigError as exc:
        print(f"spmdaq calibrate: {error_line(exc)}; {record_outcome(args.out, before)}",
              file=sys.stderr)
        return 2
    except (Exception, KeyboardInterrupt) as exc:  # one line: the error, what is on disk
        print(f"spmdaq calibrate: failed: {error_line(exc)}; "
              f"{record_outcome(args.out, before)}", file=sys.stderr)
        return 130 if isinstance(exc, KeyboardInterrupt) else 1
    if not args.json:
        from spmdaq.record import json_default

        print(json.dumps(out, indent=2, default=json_default))
    return 0


def _cmd_map(args: argparse.Namespace) -> int:
    from spmdaq.maps.cli import cmd_map

    return cmd_map(args)


def _cmd_analyze(args: argparse.Namespace) -> int:
    import gc

    reuse_freed_memory()
    from spmdaq.formats.cli import vendor_flags_problem
    from spmdaq.formats.readers import is_vendor_file
    from spmdaq.maps.store import is_map_record

    if is_vendor_file(args.record):
        from spmdaq.formats.cli import cmd_analyze_vendor

        return cmd_analyze_vendor(args)
    if vendor_flags_problem(args):
        print(f"spmdaq analyze: {vendor_flags_problem(args)}", file=sys.stderr)
        return 2
    if is_map_record(args.record):
        from spmdaq.formats.vendor_maps import vendor_map_source
        from spmdaq.maps.cli import cmd_analyze_map

        if vendor_map_source(args.record):
            print(f"spmdaq analyze: {args.record} is already the analysis of the vendor file "
                  f"{vendor_map_source(args.record)}: analyse that file again (with --out)",
                  file=sys.stderr)
            return 1
        return cmd_analyze_map(args)
    # A record's analysis is imports and ~1 s of numerics on arrays, with no reference
    # cycles worth collecting: the cyclic collector's passes over the imports' objects cost
    # ~0.1 s of it. Maps and vendor files (long runs, Dask) keep it.
    collecting = gc.isenabled()
    gc.disable()
    try:
        return _analyze_run_record(args)
    finally:
        if collecting:
            gc.enable()


def _analyze_run_record(args: argparse.Namespace) -> int:
    """`spmdaq analyze RECORD` of a run record: the analysis, its tables and --json."""
    import json

    from rich.console import Console
    from rich.table import Table

    from spmdaq.measure.offline import analysis_overrides, analyze_record
    from spmdaq.record import RecordError

    try:
        overrides = analysis_overrides(args.config) if args.config else None
    except ValueError as exc:
        print(f"spmdaq analyze: {error_line(exc)}", file=sys.stderr)
        return 1
    try:
        with busy(args, f"analysing {args.record}"):
            out = analyze_record(args.record, overrides)
    except (OSError, KeyError, ValueError, RecordError) as exc:
        line = error_line(exc)
        print(f"spmdaq analyze: {line if args.record in line else f'{args.record}: {line}'}",
              file=sys.stderr)
        return 1
    prony = out["prony"]
    model = out["model"]
    if model["kind"] != "prony":
        mt = Table(title=f"{model['kind'].upper()} model of {args.record} (chosen)")
        for col in ("parameter", "value"):
            mt.add_column(col, justify="right")
        for key, value in model["params"].items():
            mt.add_row(key, f"{value:.4e}")
        Console().print(mt)
    table = Table(title=f"Prony series of {args.record}")
    for col in ("term", "J (1/Pa)", "+/-", "tau (s)", "+/-"):
        table.add_column(col, justify="right")
    table.add_row("J0", f"{prony['J0']:.4e}", f"{prony['J0_std']:.1e}", "", "")
    for i, (j, dj, t, dt) in enumerate(zip(prony["Ji"], prony["Ji_std"], prony["tau_i"],
                                           prony["tau_std"], strict=True), 1):
        table.add_row(f"J{i}", f"{j:.4e}", f"{dj:.1e}", f"{t:.4e}", f"{dt:.1e}")
    console = Console()
    console.print(table)
    m = out["moduli"]
    def kpa(key: str) -> str:
        std = m.get(f"{key}_std")
        return f"{m[key] / 1e3:.1f}" + (f" +/- {std / 1e3:.1f}" if std is not None else "")

    console.print(f"instantaneous modulus 1/J(0) = {kpa('instantaneous')} kPa, "
                  f"relaxed modulus 1/J(inf) = {kpa('relaxed')} kPa (1 sigma), band "
                  f"{out['band_hz'][0]:g}..{out['band_hz'][1]:g} Hz")
    creep = out["creep"]
    if creep.get("J_std"):
        rel = [s / j for s, j in zip(creep["J_std"], creep["J"], strict=True) if s and j]
        if rel:
            console.print(f"J(t) relative standard uncertainty {min(rel):.1%} .. "
                          f"{max(rel):.1%} over {creep['t'][0]:.3g}..{creep['t'][-1]:.3g} s")
    if out.get("adhesion_force") is not None:
        console.print(f"adhesion (pull-off) force {out['adhesion_force'] * 1e9:.3g} nN, "
                      f"model {model['kind']}, fit residual {out['fit_residual']:.2%}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=2)
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from spmdaq.formats.cli import cmd_export

    return cmd_export(args)


def _cmd_plot(args: argparse.Namespace) -> int:
    from spmdaq.maps.store import is_map_record
    from spmdaq.plots import cli_plot

    if is_map_record(args.record):
        from spmdaq.maps.cli import cmd_plot_map

        return cmd_plot_map(args)
    from spmdaq.formats.readers import is_vendor_file

    if is_vendor_file(args.record):
        from spmdaq.formats.cli import cmd_plot_vendor

        return cmd_plot_vendor(args)

    import io

    messages = io.StringIO()
    with busy(args, f"drawing the figures of {args.record}"), \
            contextlib.redirect_stderr(messages):
        status = cli_plot(args.record, args.out)
    lines = [ln for ln in messages.getvalue().splitlines() if ln.strip()]
    if status == 1 and len(lines) > 1:  # no figure at all: one line, the first reason
        why = lines[0].split(" not written: ", 1)[-1]
        print(f"spmdaq plot: no figure could be drawn from {args.record}: {why} (nor "
              f"{len(lines) - 2} other figures)", file=sys.stderr)
    else:  # partial success: the per-figure notes are warnings, kept as they are
        sys.stderr.write(messages.getvalue())
    return status


def _cmd_console(args: argparse.Namespace) -> int:
    from spmdaq.console.app import main as console_main

    if args.device is not None and not args.device.strip().isdigit():
        problem = device_url_problem(args.device)
        if problem:
            print(f"spmdaq console: --device {args.device!r}: {problem}", file=sys.stderr)
            return 2
    return console_main(args.device, args.config)


def device_url_problem(url: str) -> str | None:
    """Why `url` cannot name a target (no scheme, no backend for it), or None if it might."""
    from spmdaq.backends import available_backends

    scheme = url.split("://", 1)[0] if "://" in url else ""
    if not scheme:
        return "not a device URL (expected scheme://..., e.g. tcp://127.0.0.1:5025)"
    known = available_backends()
    if scheme not in known:
        return f"no spmdaq backend for '{scheme}://' (registered: {', '.join(sorted(known))})"
    return None


def _cmd_discover(args: argparse.Namespace) -> int:
    from spmdaq.discovery import cli_discover

    return cli_discover(args.timeout, args.json)


def _add_manners(parser: argparse.ArgumentParser, *, top: bool) -> None:
    """-q/-v/--log on `parser`; a verb's copies default to SUPPRESS, so that the value given
    before the verb (`spmdaq -q measure`) is not reset by the verb's parser."""
    default = {} if top else {"default": argparse.SUPPRESS}
    group = parser.add_argument_group("output") if top else parser.add_argument_group(
        "output (also before the verb)")
    loud = group.add_mutually_exclusive_group()
    loud.add_argument("-q", "--quiet", action="store_true", help="only the result (or "
                      "nothing) on stdout: no progress bars, no step lines, only errors "
                      "logged to stderr", **default)
    loud.add_argument("-v", "--verbose", action="count", help="more messages on stderr "
                      "(-v info, -vv debug)", **({"default": 0} if top else default))
    group.add_argument("--log", metavar="FILE", help="append a timestamped log of the run "
                       "(steps, warnings, errors, exit status) to FILE", **default)


def build_parser() -> argparse.ArgumentParser:
    from spmdaq import __version__

    parser = CliParser(prog="spmdaq", description=__doc__, epilog=EXIT_STATUS_HELP,
                       formatter_class=_EpilogFormatter)
    parser.add_argument("--version", action="version", version=f"spmdaq {__version__}")
    _add_manners(parser, top=True)
    sub = parser.add_subparsers(dest="command", required=True, metavar="VERB")
    emu = sub.add_parser("emulate", help="run the emulated SPM target (firmware_sim)")
    emu.add_argument("--config", metavar="FILE", help="TOML file overriding any default key")
    emu.add_argument("--print-config", action="store_true",
                     help="print the full configuration and exit")
    emu.add_argument("--print-truth", action="store_true",
                     help="print this unit's true values as built ([variation]) as TOML and "
                          "exit")
    emu.add_argument("--clock", choices=("realtime", "freerun"),
                     help="engine clock (default: engine.clock of the config)")
    link = emu.add_mutually_exclusive_group()
    link.add_argument("--serial", action="store_true",
                      help="serve on a pseudo-terminal (prints listening serial:///dev/pts/N)")
    link.add_argument("--tcp", metavar="HOST:PORT",
                      help="serve on TCP (default 127.0.0.1 with a free port)")
    link.add_argument("--nidaqmx-grpc", metavar="HOST:PORT", dest="nidaqmx_grpc",
                      help="serve as an NI DAQ device over NI's gRPC Device Server protocol "
                      "(prints listening nidaqmx://Dev1?grpc=HOST:PORT)")
    emu.add_argument("--token", help="secret clients must present; required (and generated "
                     "if not given) when --tcp binds an address other than loopback")
    emu.add_argument("--advertise", action="store_true",
                     help="announce the target with zeroconf as _spmdaq._tcp.local. (127.0.0.1)")
    emu.set_defaults(func=_cmd_emulate)
    mea = sub.add_parser("measure", help="the broadband viscoelastic measurement (MIIC, "
                         "PDMS and sapphire); default on the embedded emulator")
    mea.add_argument("--device", metavar="URL", help="target URL (default: emu://, freerun)")
    mea.add_argument("--config", metavar="FILE", help="TOML: measurement and emulator tables")
    mea.add_argument("--out", metavar="run.h5", default="run.h5", help="run record (HDF5)")
    mea.add_argument("--json", metavar="FILE", help="write the summary as JSON")
    mea.add_argument("--seed", type=int, help="excitation and emulator noise seed")
    mea.add_argument("--max-iterations", type=int, dest="max_iterations")
    mea.add_argument("--target-error", type=float, dest="target_error",
                     help="in-band relative RMS tracking error that ends MIIC (e.g. 0.01)")
    mea.add_argument("--resume", metavar="run.h5",
                     help="continue the interrupted run kept in this record")
    mea.add_argument("--overwrite", action="store_true",
                     help="replace an existing file at --out (refused without it)")
    mea.set_defaults(func=_cmd_measure)
    calp = sub.add_parser("calibrate", help="one calibration alone (docs/calibration.md); "
                          "default on the embedded emulator")
    calp.add_argument("calibration", choices=("thermal", "sensitivity", "zsensor", "tip"),
                      help="thermal: k from the free lever's noise; sensitivity: invols on "
                      "sapphire; zsensor: z scale on the step standard; tip: radius (and "
                      "half angle) on the reference elastomer")
    calp.add_argument("--device", metavar="URL", help="target URL (default: emu://, freerun)")
    calp.add_argument("--config", metavar="FILE", help="TOML: measurement and emulator tables")
    calp.add_argument("--out", metavar="calibration.h5", default="calibration.h5",
                      help="calibration record (HDF5)")
    calp.add_argument("--json", metavar="FILE", help="write the result as JSON")
    calp.add_argument("--seed", type=int, help="emulator noise seed")
    calp.add_argument("--overwrite", action="store_true",
                      help="replace an existing file at --out (refused without it)")
    calp.set_defaults(func=_cmd_calibrate)
    mp = sub.add_parser("map", help="a broadband viscoelastic map: a spectrum per pixel "
                        "(docs/maps.md); default on the embedded emulator")
    req = mp.add_argument_group("required (unless --resume map.h5)")
    req.add_argument("--site", metavar="NAME", help="the stage site to map ([samples.NAME])")
    req.add_argument("--grid", metavar="NXxNY", help="pixels, e.g. 32x32")
    req.add_argument("--size", metavar="LX[xLY]", help="map size in m, e.g. 10e-6x10e-6")
    mp.add_argument("--origin", metavar="X,Y", help="map corner in the site's x, y in m "
                    "(default: 0,0)")
    mp.add_argument("--period", type=float, metavar="S",
                    help="per-pixel drive period in s (default map.period = 0.25)")
    mp.add_argument("--device", metavar="URL", help="target URL (default: emu://, freerun)")
    mp.add_argument("--config", metavar="FILE", help="TOML: measurement, map, emulator tables")
    mp.add_argument("--out", metavar="map.h5", default="map.h5", help="map record (HDF5)")
    mp.add_argument("--json", metavar="FILE", help="write the acquisition summary as JSON")
    mp.add_argument("--resume", metavar="map.h5", help="finish the interrupted map in this record")
    mp.add_argument("--overwrite", action="store_true",
                    help="replace an existing file at --out (refused without it)")
    mp.add_argument("--seed", type=int, help="excitation and emulator noise seed")
    mp.set_defaults(func=_cmd_map)
    ana = sub.add_parser("analyze", help="re-analyse a stored run or map record offline, or "
                         "analyse a vendor file (JPK, Asylum, AFM Workshop, NT-MDT, "
                         "afmformats; docs/formats.md)")
    ana.add_argument("record", metavar="FILE",
                     help="a run record, a map record, or a vendor file (.jpk-force, "
                          ".jpk-force-map, .jpk-qi-data, .jpk-qi-series, .ibw, .csv, .txt, "
                          "afmformats .h5)")
    ana.add_argument("--scheduler", metavar="ADDRESS",
                     help="map records: a dask.distributed scheduler address (default: Dask's "
                     "threaded scheduler in this process)")
    ana.add_argument("--workers", type=int, metavar="N",
                     help="map records: threads of the in-process scheduler (default 2)")
    ana.add_argument("--phases", type=int, metavar="K",
                     help="map records: label K phases (0 = softest) and their median J(t)")
    ana.add_argument("--json", metavar="FILE", help="write the results as JSON")
    ana.add_argument("--config", metavar="FILE",
                     help="TOML whose [analysis] / [calibration] keys replace the record's")
    from spmdaq.formats.cli import add_analyze_flags, add_export_parser

    add_analyze_flags(ana)  # vendor files (docs/formats.md)
    ana.set_defaults(func=_cmd_analyze)
    add_export_parser(sub).set_defaults(func=_cmd_export)
    plo = sub.add_parser("plot", help="figures of a run record (the seed's Figs. 2-4 and "
                         "more), of a map record, or of a vendor file's analysis")
    plo.add_argument("record", metavar="FILE",
                     help="a run record, an analysed map record, or a vendor file")
    plo.add_argument("--out", metavar="DIR", default="figures", help="output directory")
    plo.add_argument("--config", metavar="FILE", help="vendor files: TOML with [analysis]")
    from spmdaq.formats.cli import add_vendor_flags

    add_vendor_flags(plo)  # vendor files (docs/formats.md)
    plo.set_defaults(func=_cmd_plot)
    con = sub.add_parser("console", help="the bench console (rich terminal UI)")
    con.add_argument("--device", metavar="URL",
                     help="target URL (default: discover targets, or the embedded emulator)")
    con.add_argument("--config", metavar="FILE",
                     help="TOML measurement config for every command (on emu:// also the "
                     "emulator's tables, e.g. examples/maps/two_phase.toml)")
    con.set_defaults(func=_cmd_console)
    disc = sub.add_parser("discover", help="list targets announced with zeroconf (127.0.0.1)")
    disc.add_argument("--timeout", type=_seconds, default=2.0, metavar="S",
                      help="seconds to listen (default 2)")
    disc.add_argument("--json", action="store_true", help="print a JSON array")
    disc.set_defaults(func=_cmd_discover)
    for verb_parser in sub.choices.values():  # every verb, also those added above later
        _add_manners(verb_parser, top=False)
    return parser


class _EpilogFormatter(DefaultsHelpFormatter):
    """The top-level help: defaults shown, the exit-status epilog kept as written."""

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        return "".join(indent + line for line in text.splitlines(keepends=True))


def _seconds(text: str) -> float:
    """argparse type: a finite duration in seconds, 0 < S <= 3600."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of seconds: {text!r}") from None
    if not 0 < value <= 3600:
        raise argparse.ArgumentTypeError(f"{text!r}: must be > 0 and <= 3600 seconds")
    return value


#: The BLAS thread pools of the command's process (and of the emulator and workers it
#: starts), where the user has not set them: the analysis' linear algebra is small (at most
#: ~700 x 100: fits, least squares, SVDs), where OpenBLAS' threads only add hand-offs and
#: spin on the other core. Effective only before numpy is first imported, as in a command.
BLAS_THREADS = {"OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def main(argv: list[str] | None = None) -> int:
    """Run one verb. Anything a verb does not handle itself ends as one line on stderr,
    `spmdaq VERB: WHAT`, and a non-zero exit status (2 config/usage, 1 other, 130 ^C)."""
    for name, value in BLAS_THREADS.items():
        os.environ.setdefault(name, value)
    args = build_parser().parse_args(argv)
    verb = f"spmdaq {getattr(args, 'command', '') or ''}".strip()
    args.quiet = bool(getattr(args, "quiet", False))
    log = _setup_logging(args, verb)
    if log is None:
        return 2
    log.info("%s started: %s", verb, " ".join(sys.argv[1:] if argv is None else argv))
    status = 1
    try:
        status = args.func(args)
        sys.stdout.flush()  # a full disk or closed pipe under stdout surfaces here, not at exit
        return status
    except KeyboardInterrupt:
        print(f"{verb}: interrupted", file=sys.stderr)
        status = 130
        return status
    except BrokenPipeError:  # stdout closed by the reader (| head): not an error of ours
        _drop_stdout()
        return 1
    except Exception as exc:  # noqa: BLE001 - the one-line rule for every verb
        if isinstance(exc, OSError):
            _drop_stdout()
        print(f"{verb}: {error_line(exc)}", file=sys.stderr)  # the log gets it from stderr
        _traceback_to_log(exc)
        status = exit_status(exc)
        return status
    finally:
        log.info("%s ended with exit status %s", verb, status)
        _close_logging()


LOG_FORMAT = "%(asctime)s.%(msecs)03d %(levelname)-7s %(name)s: %(message)s"
LOG_DATEFMT = "%Y-%m-%dT%H:%M:%S"
_handlers: list = []
_saved_level: list[int] = []


def _setup_logging(args: argparse.Namespace, verb: str):
    """-q/-v on stderr, --log FILE (timestamped, everything from INFO on, DEBUG with -vv);
    the `spmdaq` logger, or None (after one error line) if FILE cannot be opened."""
    import logging

    root = logging.getLogger()
    verbose = int(getattr(args, "verbose", 0) or 0)
    console_level = (logging.ERROR if args.quiet else logging.WARNING if verbose == 0 else
                     logging.INFO if verbose == 1 else logging.DEBUG)
    handlers: list[logging.Handler] = []
    if getattr(args, "command", None) != "console":  # the console shows its own log
        stderr = logging.StreamHandler(sys.stderr)
        stderr.setLevel(console_level)
        stderr.setFormatter(logging.Formatter("%(name)s: %(message)s"))
        handlers.append(stderr)
    path = getattr(args, "log", None)
    if path:
        try:
            fh = logging.FileHandler(path, encoding="utf-8")
        except OSError as exc:
            print(f"{verb}: --log {path}: {error_line(exc)}", file=sys.stderr)
            return None
        fh.setLevel(logging.DEBUG if verbose >= 2 else logging.INFO)
        fh.setFormatter(logging.Formatter(LOG_FORMAT, LOG_DATEFMT))
        handlers.append(fh)
        # a verb that prints its own error line: the log keeps it too
        sys.stderr = _StderrToLog(sys.stderr, fh)
    # only the handlers' levels filter: the loggers pass everything from the lowest on
    _saved_level[:] = [root.level]
    if handlers:
        root.setLevel(min(h.level for h in handlers))
    for h in handlers:
        root.addHandler(h)
        _handlers.append(h)
    return logging.getLogger("spmdaq")


class _StderrToLog:
    """stderr that also hands each complete line written to it to a log handler (ERROR)."""

    def __init__(self, stream, handler):
        self._stream, self._handler, self._buf = stream, handler, ""

    def write(self, text: str) -> int:
        import logging

        n = self._stream.write(text)
        self._buf += text
        *lines, self._buf = self._buf.split("\n")
        for line in lines:
            if line.strip():
                self._handler.handle(logging.LogRecord("spmdaq.stderr", logging.ERROR, "", 0,
                                                       line, None, None))
        return n

    def __getattr__(self, name: str):
        return getattr(self._stream, name)


def _traceback_to_log(exc: BaseException) -> None:
    """The failure's traceback into the --log file only (never on the terminal)."""
    import logging

    if isinstance(sys.stderr, _StderrToLog):
        sys.stderr._handler.handle(logging.LogRecord(
            "spmdaq", logging.INFO, "", 0, "traceback of the failure (for the developers)",
            None, (type(exc), exc, exc.__traceback__)))


def _close_logging() -> None:
    import logging

    if isinstance(sys.stderr, _StderrToLog):
        sys.stderr = sys.stderr._stream
    root = logging.getLogger()
    while _handlers:
        h = _handlers.pop()
        root.removeHandler(h)
        h.close()
    if _saved_level:
        root.setLevel(_saved_level.pop())


def logged(reporter, name: str = "spmdaq.progress"):
    """A plan reporter that also logs its step, warning and analysis lines (for --log and
    -v), then hands every report to `reporter` (None: log only)."""
    import logging

    log = logging.getLogger(name)

    def report(kind: str, payload) -> None:
        if kind in ("step", "analysis"):
            log.info("%s", payload)
        elif kind == "warning":
            log.warning("%s", payload)
        elif kind == "miic":
            m = getattr(payload, "metrics", None)
            if m is not None:
                log.info("MIIC iteration %s: in-band error %.3g", payload.iteration, m.in_band)
        if reporter is not None:
            reporter(kind, payload)

    return report


def _drop_stdout() -> None:
    """If stdout cannot take its pending output (ENOSPC, EPIPE), discard it, so that the
    interpreter does not print a second error about it at exit."""
    try:
        sys.stdout.flush()
    except (OSError, ValueError):
        with contextlib.suppress(OSError, ValueError, AttributeError):
            with open(os.devnull, "w") as null:
                os.dup2(null.fileno(), sys.stdout.fileno())


if __name__ == "__main__":
    raise SystemExit(main())

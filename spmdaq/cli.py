"""The `spmdaq` command line: one subcommand per job."""

from __future__ import annotations

import argparse
import signal
import sys
import threading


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


def _cmd_measure(args: argparse.Namespace) -> int:
    from spmdaq.measure import MeasureOptions, build_config, run_measurement
    from spmdaq.measure_config import MeasureConfigError
    from spmdaq.measure_view import MeasureView

    opts = MeasureOptions(device=args.device, config=args.config, out=args.out,
                          json=args.json, seed=args.seed, max_iterations=args.max_iterations,
                          target_error=args.target_error, resume=args.resume)
    try:
        cfg, _ = build_config(opts)
        with MeasureView(cfg["miic"]["max_iterations"]) as view:
            out = run_measurement(opts, reporter=view)
    except MeasureConfigError as exc:
        print(f"spmdaq measure: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # one readable line; the record says what was kept
        print(f"spmdaq measure: failed: {type(exc).__name__}: {exc}", file=sys.stderr)
        print(f"spmdaq measure: the run record {args.out} keeps everything up to the "
              "failure and is marked incomplete", file=sys.stderr)
        return 1
    miic = out["miic"]
    last = f"{miic['rms_error'][-1]:.2%}" if miic["rms_error"] else "n/a"
    print(f"MIIC: {miic['iterations']} iterations, in-band error "
          f"{last} ({miic['verdict']}); k = "
          f"{out['calibration']['spring_constant']:.4g} N/m, invols = "
          f"{out['calibration']['invols_nm_per_volt']:.4g} nm/V; record {out['record']}")
    return 0


def _cmd_analyze(args: argparse.Namespace) -> int:
    import json

    from rich.console import Console
    from rich.table import Table

    from spmdaq.analysis.pipeline import analyze_record

    try:
        out = analyze_record(args.record)
    except (OSError, KeyError, ValueError) as exc:
        print(f"spmdaq analyze: {args.record}: {exc}", file=sys.stderr)
        return 1
    prony = out["prony"]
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
    console.print(f"instantaneous modulus 1/J(0) = {m['instantaneous'] / 1e3:.1f} kPa, "
                  f"relaxed modulus 1/J0 = {m['relaxed'] / 1e3:.1f} kPa, band "
                  f"{out['band_hz'][0]:g}..{out['band_hz'][1]:g} Hz")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=2)
    return 0


def _cmd_plot(args: argparse.Namespace) -> int:
    from spmdaq.plots import cli_plot

    return cli_plot(args.record, args.out)


def _cmd_console(args: argparse.Namespace) -> int:
    from spmdaq.console.app import main as console_main

    return console_main(args.device)


def _cmd_discover(args: argparse.Namespace) -> int:
    from spmdaq.discovery import cli_discover

    return cli_discover(args.timeout, args.json)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="spmdaq", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    emu = sub.add_parser("emulate", help="run the emulated SPM target (firmware_sim)")
    emu.add_argument("--config", metavar="FILE", help="TOML file overriding any default key")
    emu.add_argument("--print-config", action="store_true",
                     help="print the full configuration and exit")
    emu.add_argument("--clock", choices=("realtime", "freerun"),
                     help="engine clock (default: engine.clock of the config)")
    link = emu.add_mutually_exclusive_group()
    link.add_argument("--serial", action="store_true",
                      help="serve on a pseudo-terminal (prints listening serial:///dev/pts/N)")
    link.add_argument("--tcp", metavar="HOST:PORT",
                      help="serve on TCP (default 127.0.0.1 with a free port)")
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
    mea.set_defaults(func=_cmd_measure)
    ana = sub.add_parser("analyze", help="re-analyse a stored run record offline")
    ana.add_argument("record", metavar="run.h5")
    ana.add_argument("--json", metavar="FILE", help="write the results as JSON")
    ana.set_defaults(func=_cmd_analyze)
    plo = sub.add_parser("plot", help="figures of a run record (the seed's Figs. 2-4 and more)")
    plo.add_argument("record", metavar="run.h5")
    plo.add_argument("--out", metavar="DIR", default="figures", help="output directory")
    plo.set_defaults(func=_cmd_plot)
    con = sub.add_parser("console", help="the bench console (rich terminal UI)")
    con.add_argument("--device", metavar="URL",
                     help="target URL (default: discover targets, or the embedded emulator)")
    con.set_defaults(func=_cmd_console)
    disc = sub.add_parser("discover", help="list targets announced with zeroconf (127.0.0.1)")
    disc.add_argument("--timeout", type=float, default=2.0, metavar="S",
                      help="seconds to listen (default 2)")
    disc.add_argument("--json", action="store_true", help="print a JSON array")
    disc.set_defaults(func=_cmd_discover)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    raise SystemExit(main())

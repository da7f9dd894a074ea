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
    from firmware_sim.engine import Engine

    clock = args.clock or config["engine.clock"]
    engine = Engine(config, clock=clock)
    engine.hold(config["engine.block_size"])  # compile and settle before serving
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    print(f"target ready: {clock} clock, {config['daq.sample_rate']:g} S/s, "
          f"site {engine.plant.site}", flush=True)
    stop.wait()
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="spmdaq", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    emu = sub.add_parser("emulate", help="run the emulated SPM target (firmware_sim)")
    emu.add_argument("--config", metavar="FILE", help="TOML file overriding any default key")
    emu.add_argument("--print-config", action="store_true",
                     help="print the full configuration and exit")
    emu.add_argument("--clock", choices=("realtime", "freerun"),
                     help="engine clock (default: engine.clock of the config)")
    emu.set_defaults(func=_cmd_emulate)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    raise SystemExit(main())

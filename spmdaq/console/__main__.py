"""`python -m spmdaq.console [--device URL]`: the bench console."""

from __future__ import annotations

import argparse

from spmdaq.console.app import main

if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="python -m spmdaq.console",
                                     description="spmdaq bench console")
    parser.add_argument("--device", metavar="URL",
                        help="target URL (tcp://HOST:PORT, serial://PORT, emu://); "
                             "without it: discover targets and offer the embedded emulator")
    raise SystemExit(main(parser.parse_args().device))

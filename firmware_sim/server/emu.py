"""Entry point of the target process that `spmdaq.open("emu://")` spawns.

    python -m firmware_sim.server.emu --ring NAME [--config FILE] [--clock C] [--seed N]

Commands (protocol frames) arrive on stdin, a pipe from the host; every frame the target
sends (replies and samples) goes into the shared-memory ring NAME that the host created.
The target ends when the host closes the pipe.
"""

from __future__ import annotations

import argparse
import os
import select
import threading
from multiprocessing import resource_tracker

from firmware_sim.config import load_config
from firmware_sim.server.core import Connection, Identity, TargetCore
from firmware_sim.server.links import serve_stream
from firmware_sim.server.stage_backend import EngineStage
from firmware_sim.stage_node import StageService
from spmdaq.transports.shm_ring import ShmRing


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="firmware_sim.server.emu")
    ap.add_argument("--ring", required=True)
    ap.add_argument("--config")
    ap.add_argument("--clock", default="freerun", choices=("realtime", "freerun"))
    ap.add_argument("--seed", type=int)
    ap.add_argument("--serial", default="EMU-0001")
    args = ap.parse_args(argv)
    ring = ShmRing(args.ring, create=False)
    # The host owns the ring; keep this process's resource tracker from unlinking it.
    resource_tracker.unregister(ring.shm._name, "shared_memory")
    core = TargetCore(load_config(args.config), clock=args.clock, seed=args.seed,
                      identity=Identity(serial=args.serial))
    stage = StageService(EngineStage(core)).start()
    core.identity.can_endpoint = stage.endpoint
    stop = threading.Event()

    def read() -> bytes | None:
        ready, _, _ = select.select([0], [], [], 0.2)
        if not ready:
            return None
        return os.read(0, 1 << 16)

    try:
        faults = core.faults
        conn = Connection(ring.write, name="emu", close=ring.close,
                          mangle=faults.mangle if faults.mangles_bytes else None)
        serve_stream(core, conn, read, stop)
    finally:
        stage.stop()
        core.shutdown()
        ring.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

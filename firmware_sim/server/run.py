"""A complete emulated target: protocol link, stage CAN node, optional mDNS advert."""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

from firmware_sim.config import Config
from firmware_sim.server.core import Identity, TargetCore
from firmware_sim.server.links import PtyLink, TcpLink
from firmware_sim.server.stage_backend import EngineStage
from firmware_sim.stage_node import StageService


@dataclass
class RunningTarget:
    core: TargetCore
    link: PtyLink | TcpLink
    stage: StageService
    extras: list = field(default_factory=list)

    @property
    def url(self) -> str:
        return self.link.url

    def stop(self) -> None:
        for extra in reversed(self.extras):
            extra.__exit__(None, None, None)
        self.link.stop()
        self.stage.stop()
        self.core.shutdown()


def start_target(config: Config, *, link: str = "tcp", host: str = "127.0.0.1",
                 port: int = 0, clock: str | None = None, advertise: bool = False,
                 serial: str = "SIM-0001", token: str | None = None) -> RunningTarget:
    """Start a target serving on `link` ('tcp' or 'serial'); returns it running."""
    core = TargetCore(config, clock=clock, identity=Identity(serial=serial))
    stage = StageService(EngineStage(core)).start()
    core.identity.can_endpoint = stage.endpoint
    if link == "serial":
        served: PtyLink | TcpLink = PtyLink(core).start()
    elif link == "tcp":
        served = TcpLink(core, host=host, port=port, token=token).start()
    else:
        raise ValueError(f"unknown link {link!r}: expected 'tcp' or 'serial'")
    target = RunningTarget(core, served, stage)
    if advertise:
        from firmware_sim.advertise import Advertiser, TargetAdvert
        from spmdaq.protocol import PROTOCOL_VERSION

        advert = Advertiser(TargetAdvert(
            model=core.identity.model, serial=serial, protocol_version=PROTOCOL_VERSION,
            sample_rate_min=10e3, sample_rate_max=200e3,
            channels=("piezo", "deflection", "zsensor"), can_endpoint=stage.endpoint,
            url=served.url))
        advert.__enter__()
        target.extras.append(advert)
    return target


def serve_until_signalled(target: RunningTarget, stop: threading.Event) -> None:
    try:
        stop.wait()
    finally:
        target.stop()

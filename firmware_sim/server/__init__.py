"""The emulated target's protocol server: state machine (`core`) and links (`links`)."""

from firmware_sim.server.core import Connection, Identity, TargetCore
from firmware_sim.server.links import EmuLink, PtyLink, TcpLink

__all__ = ["Connection", "EmuLink", "Identity", "PtyLink", "TargetCore", "TcpLink"]

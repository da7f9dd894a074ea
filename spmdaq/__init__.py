"""spmdaq: broadband nanoscale viscoelasticity with a scanning probe microscope.

    import spmdaq
    with spmdaq.open("emu://") as dev:          # or serial:///dev/pts/N, tcp://host:port
        cap = dev.acquire(ao_volts, sample_rate=50e3)
"""

from spmdaq.client import TargetError, TargetLost, TargetTimeout
from spmdaq.device import (
    Capture,
    Device,
    LimitError,
    RunFault,
    SampleGapError,
    StreamRead,
    Task,
    open,
)
from spmdaq.protocol import Limits, ProtocolError

__version__ = "0.1.0"

__all__ = [
    "Capture", "Device", "LimitError", "Limits", "ProtocolError", "RunFault", "SampleGapError",
    "StreamRead", "TargetError", "TargetLost", "TargetTimeout", "Task", "__version__", "open",
]

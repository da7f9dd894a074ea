"""firmware_sim: the emulated SPM target (plant physics behind a fixed-rate engine).

Public in-process entry points: `load_config(path=None)` and
`simulate(config, ao, *, site, seed)`.

`simulate` and `SimulationResult` load the compiled plant on first use (PEP 562): a host
that only reads a target configuration (`spmdaq measure` on `emu://`, which starts the
target as its own process) does not import numba and the kernel for it.
"""

import importlib
from typing import Any

from firmware_sim.config import Config, ConfigError, load_config, parse_config

__all__ = ["Config", "ConfigError", "SimulationResult", "load_config", "parse_config",
           "simulate"]

_LAZY = ("SimulationResult", "simulate")


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        module = importlib.import_module("firmware_sim.simulate")
        # the submodule's import bound its name here; the function takes it back, as before
        globals().update({n: getattr(module, n) for n in _LAZY})
        return globals()[name]
    raise AttributeError(f"module 'firmware_sim' has no attribute {name!r}")

"""firmware_sim: the emulated SPM target (plant physics behind a fixed-rate engine).

Public in-process entry points: `load_config(path=None)` and
`simulate(config, ao, *, site, seed)`.
"""

from firmware_sim.config import Config, ConfigError, load_config, parse_config
from firmware_sim.simulate import SimulationResult, simulate

__all__ = ["Config", "ConfigError", "SimulationResult", "load_config", "parse_config",
           "simulate"]

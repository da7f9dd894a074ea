"""In-process entry point: run the compiled plant over an AO waveform, no engine process."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from firmware_sim.config import Config


@dataclass(frozen=True)
class SimulationResult:
    """Outputs of `simulate`. `deflection` is what the AI channel reads (volts, quantised)."""

    deflection: np.ndarray  # AI volts, same length as the AO input
    ai_codes: np.ndarray  # int16 converter codes behind `deflection`
    z_sensor: np.ndarray  # AI volts of the z position sensor (channel 1)
    z_piezo: np.ndarray  # m, truth: piezo displacement
    force: np.ndarray  # N, truth: tip-sample force
    indentation: np.ndarray  # m, truth
    true_deflection: np.ndarray  # m, truth: deflection before sensor noise and drift
    ao_clipped: int  # AO samples outside the converter range
    ai_clipped: int  # AI samples outside the converter range
    sample_rate: float  # S/s
    latency_samples: int  # AI sample n + latency is the first to answer AO sample n
    site: str


def simulate(config: Config, ao: np.ndarray, *, site: str = "pdms",
             seed: int | None = None) -> SimulationResult:
    """Play AO volts `ao` on the plant at rest with the tip just touching `site` at 0 V.

    Positive AO volts move the sample up into the tip (more deflection). The same compiled
    plant as the engine's, stepped in the engine's block size. `seed` defaults to
    `noise.seed` of the config. The configuration runs as given (the plant's laws); the
    target runs the unit as built, `simulate(firmware_sim.variation.as_built(config), ...)`
    here.
    """
    ao = np.asarray(ao, dtype=np.float64)
    if ao.ndim != 1:
        raise ValueError("ao must be a one-dimensional array of volts")
    # the compiled plant loads here, not with the package: a host that only reads a target
    # configuration (`spmdaq measure` on emu://, whose target is its own process) does not
    # import numba and the kernel for it
    from firmware_sim.plant import Plant
    from firmware_sim.plant.model import concat_outputs

    plant = Plant(config, site=site, seed=seed, stage_z=0.0)
    plant.state[:] = 0.0
    plant.state[7] = -plant.params.scalars[13]  # stage z so the surface meets the tip at 0 V
    block = config["engine.block_size"]
    parts = [plant.run(ao[i:i + block]) for i in range(0, max(len(ao), 1), block)]
    out = concat_outputs(parts)
    lsb = plant.params.scalars[3]
    return SimulationResult(
        deflection=out.ai_codes.astype(np.float64) * lsb, ai_codes=out.ai_codes,
        z_sensor=out.zsensor_codes.astype(np.float64) * lsb,
        z_piezo=out.z_piezo, force=out.force, indentation=out.indentation,
        true_deflection=out.deflection, ao_clipped=out.ao_clipped, ai_clipped=out.ai_clipped,
        sample_rate=plant.sample_rate, latency_samples=plant.params.latency, site=site,
    )

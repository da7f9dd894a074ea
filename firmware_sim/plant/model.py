"""The plant as an object: coefficients, state and one seeded noise generator.

`Plant.run()` advances it over any number of samples; the result does not depend on how the
samples are split into calls, so the engine's block size and clock never change a capture.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from firmware_sim.config import Config
from firmware_sim.plant import kernel as K
from firmware_sim.plant.contact_mdr import glob_size
from firmware_sim.plant.params import P_SITE_HEIGHT, PlantParams, plant_params
from firmware_sim.sites import check_site, surface_at

NOISE_CHANNELS = 5  # sensor, thermal (2), drift, z sensor; + one per oscillator sub-step


@dataclass
class PlantOutput:
    """Per-sample outputs of a run. AI in converter codes; the rest are the plant's truth (SI)."""

    ai_codes: np.ndarray  # int16, AI channel 0: deflection
    zsensor_codes: np.ndarray  # int16, AI channel 1: z sensor
    z_piezo: np.ndarray  # m, piezo displacement
    force: np.ndarray  # N, tip-sample force
    indentation: np.ndarray  # m
    deflection: np.ndarray  # m, true cantilever deflection (before sensor noise)
    ao_clipped: int
    ai_clipped: int
    stage_stop: int  # sample index where the stage motor stopped, -1 if it did not
    contact_samples: int


class Plant:
    """SPM plant (DAQ, piezo, cantilever, contact, sensor, stage) stepping sample by sample."""

    def __init__(self, config: Config, site: str = "pdms", seed: int | None = None,
                 stage_z: float | None = None):
        self.config = config
        self._params: dict[str, PlantParams] = {}
        self.rng = np.random.Generator(np.random.PCG64(config["noise.seed"] if seed is None
                                                       else seed))
        self.state = np.zeros(K.N_STATE)
        self.state[K.S_STAGE_Z] = config["stage.z_start"] if stage_z is None else stage_z
        self.site = site
        self.xy = (0.0, 0.0)  # m, lateral position in the site's own coordinates
        self.material, self.surface_height = surface_at(config, site, 0.0, 0.0)
        p = self.params
        self.hyst_y = np.zeros(p.hyst_r.shape[0])
        self.mode_x = np.zeros((p.mode_weight.shape[0], 2))
        self.delay = np.zeros(max(p.latency - 1, 0))
        self.prony_x = np.zeros(p.prony_a.shape[0])
        self.filt_x = np.zeros((2, p.filt_c.shape[0]))  # AI anti-alias filter, two channels
        # the lever's modes: (y, y', y_prev, y'_prev) with the oscillator, (q, q') quasi-static
        self.beam_x = np.zeros((p.beam.shape[0], 4))
        self._reset_mdr()
        self.samples = 0  # 64-bit sample counter: samples stepped since power-up

    def _reset_mdr(self) -> None:
        """Unilateral contact state (contact_mdr): every element untouched, no contact."""
        p = self.params
        n = p.mdr_mat.shape[1]
        self.mdr_el = np.zeros((p.mdr_g.shape[1], 1 + n))
        self.mdr_el[:, 0] = -1.0
        self.mdr_glob = np.zeros(glob_size(n))
        self.mdr_glob[[3 + 2 * n, 4 + 3 * n]] = -1.0  # no boundary element cached
        self.mdr_scratch = np.zeros(3 * n + 1)  # the kernel's MDR work space (zeroed per run)

    def _site_params(self, site: str) -> PlantParams:
        """Coefficients of material table `site` (any [samples.<name>] table)."""
        check_site(self.config, site)
        if site not in self._params:
            self._params[site] = plant_params(self.config, site)
        return self._params[site]

    @property
    def params(self) -> PlantParams:
        """Coefficients of the material under the tip, with the surface height under it."""
        p = self._site_params(self.material)
        if p.scalars[P_SITE_HEIGHT] != self.surface_height:
            key = f"{self.material}@{self.surface_height!r}"
            if key not in self._params:
                scalars = p.scalars.copy()
                scalars[P_SITE_HEIGHT] = self.surface_height
                self._params[key] = dataclasses.replace(p, scalars=scalars)
            p = self._params[key]
        return p

    @property
    def sample_rate(self) -> float:
        return self.config["daq.sample_rate"]

    @property
    def stage_z(self) -> float:
        """Coarse stage z position, m."""
        return float(self.state[K.S_STAGE_Z])

    @property
    def in_contact(self) -> bool:
        return bool(self.state[K.S_CONTACT])

    def set_site(self, site: str) -> None:
        """Put the tip over another site, at its origin (x, y = 0). The caller retracts
        first; contact memory is cleared."""
        material, height = surface_at(self.config, site, 0.0, 0.0)
        self.site = site
        self.xy = (0.0, 0.0)
        self.set_surface(material, height)

    def set_xy(self, x: float, y: float) -> None:
        """Move the tip to (x, y) m on the current site (caller retracts first)."""
        material, height = surface_at(self.config, self.site, x, y)
        self.xy = (float(x), float(y))
        self.set_surface(material, height)

    def set_surface(self, material: str, surface_height: float) -> None:
        """Material table under the tip and the surface height (m) there; contact memory is
        cleared (the tip is off the surface when it moves)."""
        self._site_params(material)
        self.material, self.surface_height = material, float(surface_height)
        self.prony_x = np.zeros(self.params.prony_a.shape[0])
        self._reset_mdr()
        self.state[[K.S_FORCE, K.S_FORCE_PREV, K.S_INDENT, K.S_CONTACT, K.S_EX_K, K.S_EX_F,
                    K.S_EX_GAP, K.S_EX_GD]] = 0.0
        self.state[K.S_EX_W:K.S_EX_W + K.P.EXACT_ARMS] = 0.0

    def run(self, ao: np.ndarray, *, stage_velocity: float = 0.0,
            stage_target: float = 0.0, stop_deflection: float = np.inf,
            abort_volts: float = np.inf) -> PlantOutput:
        """Step len(ao) samples with AO volts `ao`.

        The coarse stage moves at `stage_velocity` (m/s, signed) towards `stage_target` (m),
        stopping early when moving up and the measured deflection reaches `stop_deflection`.
        A deflection reading beyond +/- `abort_volts` ends the run after that sample: the
        output is then shorter than `ao`.
        """
        ao = np.ascontiguousarray(ao, dtype=np.float64)
        n = ao.shape[0]
        p = self.params
        noise = self.rng.standard_normal((n, NOISE_CHANNELS + p.thermal_channels))
        out = PlantOutput(np.empty(n, np.int16), np.empty(n, np.int16), np.empty(n),
                          np.empty(n), np.empty(n), np.empty(n), 0, 0, -1, 0)
        flags = np.zeros(K.N_FLAGS, np.int64)
        self.mdr_scratch[:] = 0.0
        flags[K.F_STAGE_STOP] = -1
        K.step_block(ao, noise, p.scalars, p.hyst_r, p.hyst_w, p.mode_phi, p.mode_gamma,
                     p.mode_weight, p.cant_phi, p.cant_chol, p.prony_a, p.prony_b, p.prony_c,
                     p.prony_j, p.sub_prony_a, p.sub_prony_b, p.sub_prony_c,
                     p.filt_phi, p.filt_g1, p.filt_g2, p.filt_c, p.filt_xss,
                     p.beam, p.beam_phi, p.beam_chol, p.mdr_g, p.mdr_gcum, p.mdr_mat, p.mdr_v,
                     p.mdr_vinv, p.ex_tab, p.ex_kc, p.ex_pz, p.ex_out,
                     p.ex_zf,
                     self.state, self.hyst_y, self.mode_x, self.prony_x, self.delay, self.filt_x,
                     self.beam_x, self.mdr_el, self.mdr_glob, self.mdr_scratch,
                     stage_velocity / self.sample_rate, stage_target, stop_deflection,
                     min(abort_volts / p.scalars[3], 1e9),
                     out.ai_codes, out.zsensor_codes, out.z_piezo, out.force, out.indentation,
                     out.deflection,
                     flags)
        out.ao_clipped, out.ai_clipped = int(flags[K.F_AO_CLIPPED]), int(flags[K.F_AI_CLIPPED])
        out.stage_stop, out.contact_samples = int(flags[K.F_STAGE_STOP]), int(
            flags[K.F_CONTACT_SAMPLES])
        stepped = int(flags[K.F_STEPPED])
        if stepped < n:
            for name in ("ai_codes", "zsensor_codes", "z_piezo", "force", "indentation",
                         "deflection"):
                setattr(out, name, getattr(out, name)[:stepped])
        self.samples += stepped
        return out


def concat_outputs(parts: list[PlantOutput]) -> PlantOutput:
    """Join consecutive block outputs into one."""
    stops = [i0 + p.stage_stop for i0, p in zip(np.cumsum([0] + [len(p.ai_codes) for p in parts]),
                                                   parts, strict=False) if p.stage_stop >= 0]
    return PlantOutput(
        np.concatenate([p.ai_codes for p in parts]),
        np.concatenate([p.zsensor_codes for p in parts]),
        np.concatenate([p.z_piezo for p in parts]),
        np.concatenate([p.force for p in parts]),
        np.concatenate([p.indentation for p in parts]),
        np.concatenate([p.deflection for p in parts]),
        sum(p.ao_clipped for p in parts), sum(p.ai_clipped for p in parts),
        int(stops[0]) if stops else -1, sum(p.contact_samples for p in parts),
    )

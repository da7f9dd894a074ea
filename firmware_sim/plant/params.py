"""Discrete-time plant coefficients derived from a configuration (pure, no I/O).

Everything the per-sample kernel needs is computed here once, in SI units:
exact zero-order-hold discretisations of the piezo modes, the exact stochastic
discretisation of the free cantilever, the Prandtl-Ishlinskii play operators sized to the
configured loop width, and the per-sample Prony recursion coefficients for a force that is
linear between samples.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from firmware_sim.config import Config

BOLTZMANN = 1.380649e-23  # J/K
SITES = ("pdms", "sapphire")

# Indices into the scalar parameter vector handed to the kernel.
P_AO_LSB, P_AO_CODE_MIN, P_AO_CODE_MAX = 0, 1, 2
P_AI_LSB, P_AI_CODE_MIN, P_AI_CODE_MAX = 3, 4, 5
P_GAIN, P_CREEP_FRACTION, P_CREEP_DECAY = 6, 7, 8
P_SPRING, P_INVOLS, P_SENSOR_NOISE, P_DRIFT_STEP = 9, 10, 11, 12
P_SITE_HEIGHT, P_C1, P_JEFF = 13, 14, 15
P_LATENCY, P_HYST_LINEAR = 16, 17
P_ZSENSOR_GAIN, P_ZSENSOR_NOISE = 18, 19
N_SCALARS = 20


@dataclass(frozen=True)
class Material:
    """Prony creep compliance J(t) = J0 + sum Ji exp(-t/tau_i) (1/Pa, s) and Poisson ratio."""

    J0: float
    Ji: np.ndarray
    tau_i: np.ndarray
    poisson: float
    surface_height: float

    @property
    def instantaneous_compliance(self) -> float:
        """J(0) = J0 + sum Ji, 1/Pa."""
        return float(self.J0 + self.Ji.sum())


def site_material(config: Config, site: str) -> Material:
    """The contact material of stage site `site` ('pdms' viscoelastic, 'sapphire' elastic)."""
    if site == "pdms":
        return Material(
            J0=config["samples.pdms.J0"],
            Ji=np.asarray(config["samples.pdms.Ji"], dtype=float),
            tau_i=np.asarray(config["samples.pdms.tau_i"], dtype=float),
            poisson=config["samples.pdms.poisson"],
            surface_height=config["samples.pdms.surface_height"],
        )
    if site == "sapphire":
        return Material(
            J0=1.0 / config["samples.sapphire.youngs_modulus"],
            Ji=np.zeros(0),
            tau_i=np.zeros(0),
            poisson=config["samples.sapphire.poisson"],
            surface_height=config["samples.sapphire.surface_height"],
        )
    raise ValueError(f"unknown site {site!r}: expected one of {SITES}")


def contact_constant(tip_radius: float, poisson: float) -> float:
    """Lee-Radok C1 = 3 (1 - nu^2) / (4 sqrt(R)), in 1/sqrt(m)."""
    return 3.0 * (1.0 - poisson**2) / (4.0 * np.sqrt(tip_radius))


def zoh_second_order(freq_hz: float, damping: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH discretisation of y'' + 2 z w y' + w^2 y = w^2 u: (Phi 2x2, Gamma 2)."""
    w = 2 * np.pi * freq_hz
    a = np.array([[0.0, 1.0], [-(w**2), -2 * damping * w]])
    b = np.array([0.0, w**2])
    aug = np.zeros((3, 3))
    aug[:2, :2] = a * dt
    aug[:2, 2] = b * dt
    e = expm(aug)
    return e[:2, :2], e[:2, 2]


def play_operators(n: int, half_stroke: float, width: float) -> tuple[np.ndarray, np.ndarray,
                                                                       float]:
    """Prandtl-Ishlinskii thresholds r_i (m) and weights w_i plus the linear weight w0.

    Thresholds are spread evenly over (0, half_stroke). The weights are sized so that a
    triangle over the full stroke traces a loop whose widest vertical opening is `width`
    times the output stroke, and normalised so that this full-range stroke equals the input
    stroke (the configured static gain is the full-range gain). Small excursions engage
    fewer operators, so their loops are relatively narrower, as in real piezo stacks.
    """
    if width == 0.0:
        return np.zeros(0), np.zeros(0), 1.0
    a = half_stroke
    r = a * np.arange(1, n + 1) / (n + 1)
    x = np.linspace(-a, a, 4001)
    # Loop opening at input x for a triangle -a..a: per operator, descending minus ascending.
    opening = np.array([_operator_opening(x, a, ri) for ri in r])
    per_weight_width = opening.sum(axis=0).max()  # widest opening with unit weights
    per_weight_stroke = np.sum(2 * (a - r))
    # width * (2 a w0 + w * stroke_ops) = w * width_ops, solved for w with w0 = 1.
    w = width * 2 * a / (per_weight_width - width * per_weight_stroke)
    if w <= 0:
        raise ValueError("piezo.hysteresis_width too large for the operator count")
    total_stroke = 2 * a * 1.0 + w * per_weight_stroke
    scale = 2 * a / total_stroke
    return r, np.full(n, w * scale), 1.0 * scale


def _operator_opening(x: np.ndarray, a: float, r: float) -> np.ndarray:
    """Descending minus ascending branch of one unit play operator on a -a..a triangle."""
    ascending = np.maximum(x - r, -a + r)
    descending = np.minimum(x + r, a - r)
    return descending - ascending


@dataclass(frozen=True)
class PlantParams:
    """Everything the kernel needs, as arrays. Build with `plant_params(config, site)`."""

    scalars: np.ndarray  # float64[N_SCALARS], indices P_*
    hyst_r: np.ndarray  # play thresholds, m
    hyst_w: np.ndarray  # play weights
    mode_phi: np.ndarray  # (M, 2, 2)
    mode_gamma: np.ndarray  # (M, 2)
    mode_weight: np.ndarray  # (M,)
    cant_phi: np.ndarray  # (2, 2) free cantilever transition
    cant_chol: np.ndarray  # (2, 2) Cholesky factor of the thermal noise covariance
    prony_a: np.ndarray  # exp(-dt/tau_i)
    prony_b: np.ndarray  # tau_i (1 - a_i) / dt
    prony_c: np.ndarray  # weight of the second difference (parabolic force over a sample)
    prony_j: np.ndarray  # Ji, 1/Pa
    sample_rate: float
    site: str

    @property
    def latency(self) -> int:
        return int(self.scalars[P_LATENCY])


def plant_params(config: Config, site: str) -> PlantParams:
    """Derive the kernel coefficients for `config` with the tip on stage site `site`."""
    fs = config["daq.sample_rate"]
    dt = 1.0 / fs
    bits = config["daq.bits"]
    s = np.zeros(N_SCALARS)
    for prefix, lsb_i, lo_i, hi_i in (("ao", P_AO_LSB, P_AO_CODE_MIN, P_AO_CODE_MAX),
                                      ("ai", P_AI_LSB, P_AI_CODE_MIN, P_AI_CODE_MAX)):
        s[lsb_i] = 2 * config[f"daq.{prefix}_range"] / 2**bits
        s[lo_i], s[hi_i] = -(2 ** (bits - 1)), 2 ** (bits - 1) - 1

    gain = config["piezo.gain_nm_per_volt"] * 1e-9
    s[P_GAIN] = gain
    s[P_CREEP_FRACTION] = config["piezo.creep_fraction"]
    s[P_CREEP_DECAY] = 1.0 - np.exp(-dt / config["piezo.creep_tau"])
    r, w, w0 = play_operators(config["piezo.hysteresis_operators"],
                              gain * config["daq.ao_range"], config["piezo.hysteresis_width"])
    s[P_HYST_LINEAR] = w0

    freqs = [config["piezo.resonance_hz"], *config["piezo.higher_modes_hz"]]
    damps = [config["piezo.damping_ratio"], *config["piezo.higher_modes_damping"]]
    higher = config["piezo.higher_modes_weight"]
    weights = [1.0 - sum(higher), *higher]
    phis, gammas = zip(*(zoh_second_order(f, z, dt) for f, z in zip(freqs, damps, strict=True)),
                       strict=True)

    k = config["cantilever.spring_constant"]
    s[P_SPRING] = k
    s[P_INVOLS] = config["cantilever.invols_nm_per_volt"] * 1e-9
    s[P_SENSOR_NOISE] = config["noise.deflection_rms"]
    s[P_DRIFT_STEP] = config["noise.drift_rate_rms"] * np.sqrt(dt)
    s[P_LATENCY] = config["daq.latency_samples"]
    s[P_ZSENSOR_GAIN] = config["piezo.z_sensor_nm_per_volt"] * 1e-9
    s[P_ZSENSOR_NOISE] = config["noise.z_sensor_rms"]
    cant_phi, cant_chol = free_cantilever(k, config["cantilever.free_resonance_hz"],
                                          config["cantilever.quality_factor"],
                                          config["cantilever.temperature"], dt)

    mat = site_material(config, site)
    a = np.exp(-dt / mat.tau_i)
    tau = mat.tau_i
    b = tau * (1.0 - a) / dt
    # (1/dt) * integral_0^dt exp(-(dt - t)/tau) (t/dt - 1/2) dt, in closed form
    c = (tau * (1.0 - a) / 2 - tau**2 * (1.0 - a) / dt + tau * a) / dt
    s[P_SITE_HEIGHT] = mat.surface_height
    s[P_C1] = contact_constant(config["cantilever.tip_radius"], mat.poisson)
    s[P_JEFF] = mat.J0 + float(np.sum(mat.Ji * (b + c)))
    return PlantParams(
        scalars=s, hyst_r=r, hyst_w=w,
        mode_phi=np.array(phis), mode_gamma=np.array(gammas), mode_weight=np.array(weights),
        cant_phi=cant_phi, cant_chol=cant_chol,
        prony_a=a, prony_b=b, prony_c=c, prony_j=mat.Ji.copy(), sample_rate=fs, site=site,
    )


def free_cantilever(k: float, f0: float, q: float, temperature: float,
                    dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact discretisation of the thermally driven free cantilever (deflection m, velocity m/s).

    x' = A x + noise with stationary covariance diag(kT/k, kT/m); the per-step noise
    covariance is Sigma - Phi Sigma Phi^T, so the sampled deflection variance is exactly kT/k.
    Returns (Phi, L) with L the lower Cholesky factor of that covariance.
    """
    w0 = 2 * np.pi * f0
    m = k / w0**2
    a = np.array([[0.0, 1.0], [-(w0**2), -w0 / q]])
    phi = expm(a * dt)
    if temperature == 0.0:
        return phi, np.zeros((2, 2))
    sigma = np.diag([BOLTZMANN * temperature / k, BOLTZMANN * temperature / m])
    cov = sigma - phi @ sigma @ phi.T
    cov = 0.5 * (cov + cov.T)
    return phi, np.linalg.cholesky(cov)

"""Discrete-time plant coefficients derived from a configuration (pure, no I/O).

Everything the per-sample kernel needs is computed here once, in SI units:
exact zero-order-hold discretisations of the piezo modes, the exact stochastic
discretisation of the free cantilever, the Prandtl-Ishlinskii play operators sized to the
configured loop width, and the per-sample Prony recursion coefficients for a force that is
linear between samples.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, fields

import numpy as np
from scipy.linalg import expm

from firmware_sim.config import Config
from firmware_sim.plant.beam import beam_modes
from firmware_sim.plant.contact_mdr import element_grid, jkr_stretch, mdr_tables, tabor_jkr_fraction
from firmware_sim.plant.materials import kww_prony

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
# twin physics (issue 10): dynamics, tip shape, adhesion, anti-alias filter
P_OSCILLATOR, P_ACTUATES_TIP, P_SHAPE, P_TIP_RADIUS, P_ADHESION = 20, 21, 22, 23, 24
P_SUBSTEPS, P_MASS, P_DAMPING, P_THERMAL_FORCE, P_JEFF_SUB, P_FILTER = 25, 26, 27, 28, 29, 30
P_SUBSTEP_DT = 31
# BDF2 mass and damping fitted so the scheme's free oscillator has the exact poles, and the
# number of sub-steps the thermal force is held over (one standard normal per group)
P_MASS_BDF, P_DAMPING_BDF, P_THERMAL_HOLD = 32, 33, 34
# the lever (issue 20): 1 = beam; the base's rigid remainder 1 - sum gamma_n; the dropped
# modes' static end compliance and detected compliance (m/N)
P_BEAM, P_BEAM_RIGID, P_BEAM_RES, P_BEAM_RES_SLOPE = 35, 36, 37, 38
# blunted cone: transition contact radius b = R cos(alpha) (m) and cot(alpha)
P_TIP_B, P_TIP_COT = 39, 40
# unilateral viscoelastic contact (contact_mdr): on, first element's width (m), step modulus
# E_eff (Pa)
P_MDR, P_MDR_DX, P_MDR_EEFF = 41, 42, 43
# piezo and drift (issue 20): logarithmic creep per decade and its reference sum S(t_ref), the
# per-sample lag of each decade's term, tip-sample drift per sample (m) and random-walk step
# (m per standard normal), the z sensor's quadratic nonlinearity (1/m)
LOG_CREEP_TERMS = 7  # decades 1 ms .. 1000 s
LOG_CREEP_TAU0 = 1e-3  # s, the first decade's time constant
P_LOG_CREEP, P_LOG_CREEP_REF = 44, 45
P_LOG_CREEP_DECAY = 46  # .. 46 + LOG_CREEP_TERMS - 1
P_Z_DRIFT_RATE = P_LOG_CREEP_DECAY + LOG_CREEP_TERMS
P_Z_DRIFT_STEP, P_ZSENSOR_NONLIN = P_Z_DRIFT_RATE + 1, P_Z_DRIFT_RATE + 2
# the exact lever integrator (cantilever.integrator = "exact", `exact_tables`): on, remainder
# sub-steps per sample in contact, standard normals per sub-step
P_EXACT, P_EXACT_M, P_EXACT_NL = P_Z_DRIFT_RATE + 3, P_Z_DRIFT_RATE + 4, P_Z_DRIFT_RATE + 5
# and the material's instantaneous compliance J(0) (1/Pa) and plane-strain modulus E*(0) (Pa)
P_EXACT_J0, P_EXACT_E0 = P_Z_DRIFT_RATE + 6, P_Z_DRIFT_RATE + 7
N_SCALARS = P_Z_DRIFT_RATE + 8
# Columns of the lever's mode table (beam_table), one row per mode: end stiffness k_n (N/m),
# k_n gamma_n (base drive, N/m), BDF2-fitted mass (kg) and damping (N s/m), thermal force
# amplitude per standard normal (N), 1/k_eff of the BDF2 step (m/N), base participation
# gamma_n, optical-lever factor sigma_n (detected / end deflection).
B_K, B_KGAMMA, B_MASS, B_DAMP, B_THERMAL, B_INV_KEFF, B_GAMMA, B_SIGMA = 0, 1, 2, 3, 4, 5, 6, 7
N_BEAM_COLS = 8
# the scalar vector is followed by the piezo table: for each oscillator sub-step j and piezo
# mode m, (A0, A1, C) with the piezo z at the sub-step end = sum_m A0 p0_m + A1 p1_m + C u
# (p the mode state at the sample's end, u the input held over the sample), see piezo_substeps
P_PIEZO_TABLE = N_SCALARS
SHAPES = {"paraboloid": 0, "sphere": 1, "cone": 2, "sphero_cone": 3}
FILTER_ORDER = 4  # the AI anti-alias filter: Butterworth of this order
# oscillator sub-steps: the free resonance advances at most this many radians per sub-step
# (20 sub-steps at 10 kHz, 50 kS/s)
SUBSTEP_PHASE = 0.063
# the thermal force is held over equal sub-step groups of at most this duration (s): white
# far above every resonance of the tip (sinc^2 roll-off < 4e-4 at 14 kHz)
THERMAL_HOLD = 2.5e-6


@dataclass(frozen=True)
class Material:
    """Prony creep compliance J(t) = J0 + sum Ji exp(-t/tau_i) (1/Pa, s) and Poisson ratio."""

    J0: float
    Ji: np.ndarray
    tau_i: np.ndarray
    poisson: float
    surface_height: float
    adhesion_force: float = 0.0  # N, DMT pull-off force
    work_of_adhesion: float = 0.0  # J/m^2, split into JKR and DMT by the Tabor parameter

    @property
    def instantaneous_compliance(self) -> float:
        """J(0) = J0 + sum Ji, 1/Pa."""
        return float(self.J0 + self.Ji.sum())


def site_material(config: Config, site: str) -> Material:
    """The contact material of the [samples.<site>] table as a Prony series (a KWW creep,
    `model = "kww"`, realised as a dense Prony series, `materials.kww_prony`), with its DMT
    adhesion force (N)."""
    mat = _table_material(config, site)
    key = f"samples.{site}"
    if config.get(f"{key}.model", "prony") == "kww":
        j0, ji, tau_i, _ = kww_prony(config[f"{key}.Jg"], config[f"{key}.Je"],
                                     config[f"{key}.tau"], config[f"{key}.beta"])
        mat = dataclasses.replace(mat, J0=j0, Ji=ji, tau_i=tau_i)
    return dataclasses.replace(mat, adhesion_force=float(config.get(f"{key}.adhesion_force",
                                                                    0.0)),
                               work_of_adhesion=float(config.get(f"{key}.work_of_adhesion",
                                                                 0.0)))


def _table_material(config: Config, site: str) -> Material:
    """The contact material of the [samples.<site>] table: a Prony table (J0, Ji, tau_i) or,
    with `youngs_modulus`, elastic ('pdms' viscoelastic, 'sapphire' elastic by default)."""
    if site not in ("pdms", "sapphire") and f"samples.{site}.poisson" in config:
        key = f"samples.{site}"
        elastic = f"{key}.youngs_modulus" in config
        return Material(
            J0=1.0 / config[f"{key}.youngs_modulus"] if elastic else config[f"{key}.J0"],
            Ji=np.zeros(0) if elastic else np.asarray(config[f"{key}.Ji"], dtype=float),
            tau_i=np.zeros(0) if elastic else np.asarray(config[f"{key}.tau_i"], dtype=float),
            poisson=config[f"{key}.poisson"],
            surface_height=config[f"{key}.surface_height"],
        )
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

    scalars: np.ndarray  # float64[N_SCALARS], indices P_*, then the piezo table (P_PIEZO_TABLE)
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
    sub_prony_a: np.ndarray  # the Prony coefficients per oscillator sub-step (dt / substeps)
    sub_prony_b: np.ndarray
    sub_prony_c: np.ndarray
    filt_phi: np.ndarray  # (F, F) AI anti-alias filter, exact first-order-hold discretisation
    filt_g1: np.ndarray  # (F,) weight of the input at the start of the step
    filt_g2: np.ndarray  # (F,) weight of the input at the end of the step
    filt_c: np.ndarray  # (F,) output row
    filt_xss: np.ndarray  # (F,) filter state at rest for a unit constant input
    beam: np.ndarray  # (B, N_BEAM_COLS) the lever's modes (beam_table)
    beam_phi: np.ndarray  # (B, 2, 2) free mode transition per sample (quasi-static lever)
    beam_chol: np.ndarray  # (B, 2, 2) Cholesky factor of its thermal noise covariance
    mdr_g: np.ndarray  # (2, N) MDR equivalent profile at the element centres, widths (m)
    mdr_gcum: np.ndarray  # (2, N + 1) cumulative sums of the widths and of width * profile
    mdr_mat: np.ndarray  # (contact_mdr.N_MAT_ROWS, n) element law per (sub-)step
    mdr_v: np.ndarray  # (n, n) creep <-> relaxation state conversion
    mdr_vinv: np.ndarray  # (n, n)
    ex_tab: np.ndarray  # exact lever integrator (ExactTables.tab; empty for "bdf2")
    ex_kc: np.ndarray  # ExactTables.kc
    ex_pz: np.ndarray  # ExactTables.pz
    ex_out: np.ndarray  # ExactTables.out
    ex_zf: np.ndarray  # ExactTables.zf

    def __post_init__(self) -> None:
        # every table C-contiguous, so every site calls the kernel with one signature: a
        # Fortran-ordered one (PDMS's mdr_v, from a LAPACK inverse) compiled step_block a
        # second time, ~1 min on a fresh install, inside a stage move the host times out
        # after 60 s
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, np.ndarray) and not value.flags.c_contiguous:
                object.__setattr__(self, f.name, np.ascontiguousarray(value))

    @property
    def latency(self) -> int:
        return int(self.scalars[P_LATENCY])

    @property
    def thermal_channels(self) -> int:
        """Standard normals per sample for the oscillator's thermal force (one per group of
        P_THERMAL_HOLD sub-steps)."""
        modes = self.beam.shape[0]
        drift = 1 if self.scalars[P_Z_DRIFT_STEP] != 0.0 else 0  # the last column
        if not self.scalars[P_OSCILLATOR]:
            return 2 * (modes - 1) + drift  # quasi-static: two per mode beyond the first
        if self.scalars[P_EXACT]:  # per sample; the first two in the quasi-static columns
            return int(self.scalars[P_EXACT_NL]) - 2 + drift
        hold = int(self.scalars[P_THERMAL_HOLD])
        return modes * ((int(self.scalars[P_SUBSTEPS]) + hold - 1) // hold) + drift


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
    s[P_LOG_CREEP], s[P_LOG_CREEP_REF], decays = log_creep_terms(
        config["piezo.creep_per_decade"], config["piezo.creep_reference_s"], dt)
    s[P_LOG_CREEP_DECAY:P_LOG_CREEP_DECAY + LOG_CREEP_TERMS] = decays
    s[P_Z_DRIFT_RATE] = config["noise.z_drift_rate"] * dt
    s[P_Z_DRIFT_STEP] = config["noise.z_drift_random_walk"] * np.sqrt(dt)
    s[P_ZSENSOR_NONLIN] = config["piezo.z_sensor_nonlinearity"] / (
        config["piezo.gain_nm_per_volt"] * 1e-9 * config["daq.ao_range"])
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
    a, b, c = prony_coefficients(mat.tau_i, dt)
    s[P_SITE_HEIGHT] = mat.surface_height
    shape = config["cantilever.tip_shape"]
    s[P_SHAPE] = SHAPES[shape]
    s[P_TIP_RADIUS] = config["cantilever.tip_radius"]
    s[P_C1] = shape_constant(shape, config["cantilever.tip_radius"],
                             config["cantilever.tip_half_angle_deg"], mat.poisson)
    s[P_JEFF] = mat.J0 + float(np.sum(mat.Ji * (b + c)))
    s[P_ADHESION] = mat.adhesion_force
    alpha_tip = np.radians(config["cantilever.tip_half_angle_deg"])
    s[P_TIP_B] = config["cantilever.tip_radius"] * np.cos(alpha_tip)
    s[P_TIP_COT] = 1.0 / np.tan(alpha_tip)

    # oscillator dynamics: tip mass, air damping, thermal force, sub-steps
    s[P_OSCILLATOR] = 1.0 if config["cantilever.dynamics"] == "oscillator" else 0.0
    exact = bool(s[P_OSCILLATOR]) and config.get("cantilever.integrator", "bdf2") == "exact"
    s[P_ACTUATES_TIP] = 1.0 if config["piezo.actuates"] == "tip" else 0.0
    w0 = 2 * np.pi * config["cantilever.free_resonance_hz"]
    mass = k / w0**2
    damping = mass * w0 / config["cantilever.quality_factor"]
    n_sub = max(1, int(np.ceil(w0 * dt / SUBSTEP_PHASE))) if s[P_OSCILLATOR] else 1
    hs = dt / n_sub
    s[P_SUBSTEPS], s[P_MASS], s[P_DAMPING], s[P_SUBSTEP_DT] = n_sub, mass, damping, hs
    # (the BDF2 fits only for that integrator)
    s[P_MASS_BDF], s[P_DAMPING_BDF] = (mass, damping) if exact else bdf2_fitted_inertia(
        mass, damping, k, hs)
    # the largest divisor of the sub-step count within THERMAL_HOLD: equal groups
    hold = max(d for d in range(1, n_sub + 1)
               if n_sub % d == 0 and (d == 1 or d * hs <= THERMAL_HOLD * (1 + 1e-9)))
    s[P_THERMAL_HOLD] = hold
    # white force of two-sided PSD 2 kT c, held over `hold` sub-steps: variance 2 kT c / (hold hs),
    # times the correction that makes the scheme's free variance exactly kT / k
    s[P_THERMAL_FORCE] = np.sqrt(2 * BOLTZMANN * config["cantilever.temperature"] * damping
                                 / (hold * hs)) * (1.0 if exact else bdf2_thermal_correction(
        s[P_MASS_BDF], s[P_DAMPING_BDF], k, hs, n_sub, hold, 2 * damping / (hold * hs)))
    btable, b_phi, b_chol, rigid, res, res_slope = beam_table(config, hs, n_sub, hold, dt,
                                                              fit=not exact)
    s[P_BEAM] = 1.0 if config["cantilever.model"] == "beam" else 0.0
    s[P_BEAM_RIGID], s[P_BEAM_RES], s[P_BEAM_RES_SLOPE] = rigid, res, res_slope
    s[P_MDR] = 1.0 if config["contact.model"] == "mdr" else 0.0
    g, gcum = element_grid(shape, config["cantilever.tip_radius"],
                           config["cantilever.tip_half_angle_deg"],
                           config["contact.mdr_elements"], config["contact.mdr_max_depth"])
    s[P_EXACT] = 1.0 if exact else 0.0
    h_contact = dt / EXACT_CONTACT_SUBSTEPS if exact else hs  # the contact's (sub-)step
    m_mat, m_v, m_vinv, _, e_eff = mdr_tables(mat.J0, mat.Ji, mat.tau_i, mat.poisson,
                                              h_contact if s[P_OSCILLATOR] else dt)
    s[P_MDR_DX], s[P_MDR_EEFF] = g[1, 0], e_eff
    # adhesion: the work of adhesion splits by the Tabor parameter (relaxed modulus) into a
    # JKR part (the MDR's attached elements) and a DMT part (a constant force 2 pi R w)
    e_relaxed = 1.0 / ((1.0 - mat.poisson**2) * mat.J0)
    _, jkr = tabor_jkr_fraction(config["cantilever.tip_radius"], mat.work_of_adhesion,
                                e_relaxed, config["contact.tabor_z0"])
    if not s[P_MDR]:
        jkr = 0.0  # the creep-form law has no attached edge: all of it acts as DMT
    g = jkr_stretch(g, gcum, jkr * mat.work_of_adhesion, e_relaxed, e_eff)
    s[P_ADHESION] = mat.adhesion_force + (2 * np.pi * config["cantilever.tip_radius"]
                                          * (1.0 - jkr) * mat.work_of_adhesion)
    sa, sb, scc = prony_coefficients(mat.tau_i, h_contact)
    s[P_JEFF_SUB] = mat.J0 + float(np.sum(mat.Ji * (sb + scc)))
    if exact:
        # the stiffest contact the tables cover: 2 a E*(0) at the element row's edge, in
        # series with the dropped modes' compliance
        kc_max = 2.0 * gcum[0, -1] / ((1.0 - mat.poisson**2) * mat.instantaneous_compliance)
        kc_max = kc_max / (1.0 + kc_max * res)
        ex = exact_tables(config, dt, kc_max, config["daq.ai_filter_hz"] > 0,
                          relaxation_spectrum(mat, dt))
        s[P_EXACT_M], s[P_EXACT_NL] = ex.substeps, ex.noise_columns
        s[P_EXACT_J0] = mat.instantaneous_compliance
        s[P_EXACT_E0] = 1.0 / ((1.0 - mat.poisson**2) * mat.instantaneous_compliance)
        ex_arrays = (ex.tab, ex.kc, ex.pz, ex.out, ex.zf)
    else:
        ex_arrays = (np.zeros((1, 1, 1)), np.zeros((1, 7)), np.zeros((3, 1, 2)),
                     np.zeros((8, 1)), np.zeros((1, 2)))

    fc = config["daq.ai_filter_hz"]
    s[P_FILTER] = 1.0 if fc > 0 else 0.0
    f_phi, f_g1, f_g2, f_c, f_xss = anti_alias_filter(fc if fc > 0 else 1.0, hs)
    # the BDF2 sub-steps' piezo path (the exact integrator has the piezo in its tables)
    table = (piezo_substeps(freqs, damps, weights, dt, n_sub) if s[P_OSCILLATOR] and not exact
             else np.zeros(3 * n_sub * len(freqs)))
    return PlantParams(
        scalars=np.concatenate([s, table]), hyst_r=r, hyst_w=w,
        mode_phi=np.array(phis), mode_gamma=np.array(gammas), mode_weight=np.array(weights),
        cant_phi=cant_phi, cant_chol=cant_chol,
        prony_a=a, prony_b=b, prony_c=c, prony_j=mat.Ji.copy(), sample_rate=fs, site=site,
        sub_prony_a=sa, sub_prony_b=sb, sub_prony_c=scc,
        filt_phi=f_phi, filt_g1=f_g1, filt_g2=f_g2, filt_c=f_c, filt_xss=f_xss,
        beam=btable, beam_phi=b_phi, beam_chol=b_chol,
        mdr_g=g, mdr_gcum=gcum, mdr_mat=m_mat, mdr_v=m_v, mdr_vinv=m_vinv,
        ex_tab=ex_arrays[0], ex_kc=ex_arrays[1], ex_pz=ex_arrays[2], ex_out=ex_arrays[3],
        ex_zf=ex_arrays[4],
    )


def beam_table(config: Config, hs: float, n_sub: int, hold: int, dt: float,
               fit: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float,
                                         float]:
    """The lever's modes for the kernel (`cantilever.model`).

    "point_mass": one mode, the point mass of stiffness k = `cantilever.spring_constant` at
    `cantilever.free_resonance_hz` with `cantilever.quality_factor`, read at its end.
    "beam": the first three flexural modes of the Euler-Bernoulli lever (firmware_sim.plant.beam):
    end stiffness k_n = (lambda_n^4/12) k, frequency f1 (lambda_n/lambda_1)^2, quality factors
    `cantilever.quality_factor` and `cantilever.higher_modes_quality_factor`, one generalised
    mass k_1 / w_1^2 for all, base participation gamma_n, optical-lever factor sigma_n.
    Each mode's BDF2 mass and damping are refitted to its exact poles at sub-step hs
    (`bdf2_fitted_inertia`) and its thermal force (PSD 2 kB T c_n, one draw per `hold`
    sub-steps) corrected so its stationary variance is kB T / k_n (`bdf2_thermal_correction`).
    `fit` False (the exact integrator, which uses only k_n, gamma_n, sigma_n and the free
    modes' discretisation): the physical mass and damping, no correction.

    Returns (table (B, N_BEAM_COLS), Phi (B, 2, 2) and L (B, 2, 2) of each free mode's
    exact per-sample thermal discretisation (`free_cantilever`), 1 - sum gamma_n (the base's
    rigid remainder at the tip), the dropped modes' static end compliance and their static
    detected compliance (m/N)).
    """
    k = config["cantilever.spring_constant"]
    f1 = config["cantilever.free_resonance_hz"]
    temp = config["cantilever.temperature"]
    if config["cantilever.model"] == "beam":
        bm = beam_modes()
        ks = k * bm.stiffness_ratio
        fs_ = f1 * bm.freq_ratio
        qs = [config["cantilever.quality_factor"],
              *config["cantilever.higher_modes_quality_factor"]]
        gam, sig = bm.participation, bm.slope_factor
        rigid = float(1.0 - gam.sum())
        res, res_slope = bm.residual / k, bm.residual_slope / k
    else:
        ks, fs_ = np.array([k]), np.array([f1])
        qs = [config["cantilever.quality_factor"]]
        gam, sig = np.ones(1), np.ones(1)
        rigid, res, res_slope = 0.0, 0.0, 0.0
    mass = ks[0] / (2 * np.pi * fs_[0]) ** 2  # the generalised mass, one for every mode
    alpha = 1.5 / hs
    table = np.zeros((len(ks), N_BEAM_COLS))
    phis = np.zeros((len(ks), 2, 2))
    chols = np.zeros((len(ks), 2, 2))
    for m, (km, fm, qm) in enumerate(zip(ks, fs_, qs, strict=True)):
        damping = mass * 2 * np.pi * fm / qm
        m_fit, c_fit = bdf2_fitted_inertia(mass, damping, km, hs) if fit else (mass, damping)
        thermal = np.sqrt(2 * BOLTZMANN * temp * damping / (hold * hs)) * (
            bdf2_thermal_correction(m_fit, c_fit, km, hs, n_sub, hold,
                                    2 * damping / (hold * hs)) if fit else 1.0)
        table[m, B_K], table[m, B_KGAMMA] = km, km * gam[m]
        table[m, B_MASS], table[m, B_DAMP], table[m, B_THERMAL] = m_fit, c_fit, thermal
        table[m, B_INV_KEFF] = 1.0 / (m_fit * alpha**2 + c_fit * alpha + km)
        table[m, B_GAMMA], table[m, B_SIGMA] = gam[m], sig[m]
        phis[m], chols[m] = free_cantilever(km, fm, qm, temp, dt)
    return table, phis, chols, rigid, res, res_slope


def log_creep_terms(per_decade: float, t_ref: float, dt: float) -> tuple[float, float,
                                                                         np.ndarray]:
    """Logarithmic piezo creep: after a step D the displacement is
    D (1 + g (S(t) - S(t_ref))), S(t) = sum_k (1 - exp(-t / tau_k)), tau_k = 1 ms 10^k
    (k = 0 .. LOG_CREEP_TERMS - 1): one first-order lag per decade, so S(t) ~ log10(t) +
    const between ~3 ms and ~300 s, the configured gain holding t_ref after the step
    (datasheets: D(t) = D(0.1 s) (1 + g log10(t / 0.1 s))).
    Returns (g, S(t_ref), per-sample lags 1 - exp(-dt/tau_k))."""
    tau = LOG_CREEP_TAU0 * 10.0 ** np.arange(LOG_CREEP_TERMS)
    s_ref = float(np.sum(1.0 - np.exp(-t_ref / tau)))
    return float(per_decade), s_ref, 1.0 - np.exp(-dt / tau)


def bdf2_fitted_inertia(mass: float, damping: float, k: float, hs: float) -> tuple[float, float]:
    """Mass (kg) and damping (N s/m) for the BDF2 discretisation of m x'' + c x' + k x = F with
    step hs (s) such that the scheme's principal roots are exactly exp(lam hs), lam the
    continuous poles: m' mu^2 + c' mu + k = 0 at mu = (3 - 4/z + 1/z^2) / (2 hs), z = exp(lam hs)
    (mu is BDF2's derivative operator at z). The static response (k) is untouched, the
    stiff limit stays L-stable (m' > 0). Overdamped oscillators keep (m, c).

    A mode too fast for the step (BDF2's own dissipation above the physical damping: roughly
    zeta < (w hs)^3 / 4, the beam's 2nd and 3rd modes at 1 us sub-steps) would need c' < 0,
    and a negatively damped mode destabilises the pinned lever in stiff contact (the coupled
    modes' BDF2 roots leave the unit circle). There c' = 0 and m' is fitted so the principal
    root keeps the exact frequency (arg z = w_d hs): the mode rings at its true frequency with
    the scheme's larger damping (`bdf2_effective_q`)."""
    disc = 4.0 * mass * k - damping**2
    if disc <= 0.0:
        return float(mass), float(damping)
    lam = complex(-0.5 * damping / mass, 0.5 * np.sqrt(disc) / mass)
    z = np.exp(lam * hs)
    mu = (3.0 - 4.0 / z + 1.0 / z**2) / (2.0 * hs)
    m_fit = k / abs(mu) ** 2
    c_fit = -2.0 * mu.real * m_fit
    if c_fit >= 0.0:
        return float(m_fit), float(c_fit)
    target = lam.imag * hs
    lo, hi = 1e-6 * m_fit, 1e3 * m_fit  # arg of the principal root falls as m' grows
    for _ in range(200):
        mid = np.sqrt(lo * hi)
        if np.angle(bdf2_principal_root(mid, 0.0, k, hs)) > target:
            lo = mid
        else:
            hi = mid
    return float(np.sqrt(lo * hi)), 0.0


def bdf2_principal_root(mass: float, damping: float, k: float, hs: float) -> complex:
    """The principal root z (Im z > 0, largest |z|) of BDF2 applied to m x'' + c x' + k x = 0
    with step hs: m (3 z^2 - 4 z + 1)^2 + 2 hs c (3 z^2 - 4 z + 1) z^2 + 4 hs^2 k z^4 = 0."""
    p = np.array([3.0, -4.0, 1.0])
    poly = (mass * np.convolve(p, p) + 2 * hs * damping * np.concatenate([p, [0.0, 0.0]])
            + np.array([4 * hs**2 * k, 0.0, 0.0, 0.0, 0.0]))
    roots = np.roots(poly)
    roots = roots[roots.imag > 0]
    return complex(roots[np.argmax(np.abs(roots))])


def bdf2_effective_q(mass_bdf: float, damping_bdf: float, k: float, hs: float) -> float:
    """Quality factor of the scheme's free oscillation (from its principal root)."""
    lam = np.log(bdf2_principal_root(mass_bdf, damping_bdf, k, hs)) / hs
    return float(abs(lam) / (-2.0 * lam.real))


def bdf2_thermal_correction(mass_bdf: float, damping_bdf: float, k: float, hs: float,
                            n_sub: int, hold: int, force_var_per_kt: float) -> float:
    """Factor on the thermal force amplitude so that the kernel's free BDF2 tip (mass_bdf kg,
    damping_bdf N s/m, spring k N/m, sub-step hs s, the force held over `hold` of the n_sub
    sub-steps of a sample, variance force_var_per_kt * kT per draw) has the stationary
    deflection variance kT / k at the sample instants, as the continuous oscillator has
    (equipartition). Without it the scheme's gain to the held force leaves it 0.5-1 % low.
    Stationary covariance of the sample-to-sample map from the discrete Lyapunov equation."""
    from scipy.linalg import solve_discrete_lyapunov

    alpha = 1.5 / hs
    k_eff = mass_bdf * alpha**2 + damping_bdf * alpha + k
    # state (x, x_prev, v, v_prev) of the kernel's free sub-step (base at rest, no contact)
    a = np.zeros((4, 4))
    bx = np.array([4.0, -1.0, 0.0, 0.0]) / (2 * hs)
    bv = np.array([0.0, 0.0, 4.0, -1.0]) / (2 * hs)
    a[0] = (mass_bdf * (alpha * bx + bv) + damping_bdf * bx) / k_eff
    a[1, 0] = 1.0
    a[2] = alpha * a[0] - bx
    a[3, 2] = 1.0
    b = np.array([1.0 / k_eff, 0.0, alpha / k_eff, 0.0])
    scale = np.array([k_eff, k_eff, k_eff * hs, k_eff * hs])  # O(1) state per unit force
    a = a * scale[:, None] / scale[None, :]
    b = b * scale
    phi = np.eye(4)
    gain = np.zeros((4, n_sub // hold))
    for j in range(n_sub):
        phi = a @ phi
        gain = a @ gain
        gain[:, j // hold] += b
    cov = solve_discrete_lyapunov(phi, gain @ gain.T)  # unit force variance
    var_per_kt = force_var_per_kt * cov[0, 0] / k_eff**2  # deflection variance / kT
    return float(np.sqrt(1.0 / (k * var_per_kt)))


def piezo_substeps(freqs: list, damps: list, weights: list, dt: float,
                   n_sub: int) -> np.ndarray:
    """The piezo's exact position at the end of each oscillator sub-step of a sample (s),
    as weights on the mode states at the sample's END and the input held over it.

    Mode m (y'' + 2 z w y' + w^2 y = w^2 u, state p = (y, y')) with u held over the sample
    reaches p1 = Phi p0 + Gamma u; at fraction th of it p(th) = Phi(th - 1) (p1 - Gamma u)
    + Gamma(th) u. Returned flat, index (j * M + m) * 3: (w_m Phi(th_j - 1)[0, 0],
    w_m Phi(th_j - 1)[0, 1], w_m (Gamma(th_j) - Phi(th_j - 1) Gamma)[0]), th_j = (j + 1) / S;
    the last sub-step (th = 1) is (w_m, 0, 0) exactly."""
    out = np.zeros((n_sub, len(freqs), 3))
    for m, (f, z, w) in enumerate(zip(freqs, damps, weights, strict=True)):
        _, gamma = zoh_second_order(f, z, dt)
        for j in range(n_sub):
            th = (j + 1) / n_sub
            if j == n_sub - 1:
                out[j, m] = (w, 0.0, 0.0)
                continue
            om = 2 * np.pi * f
            back = expm(np.array([[0.0, 1.0], [-(om**2), -2 * z * om]]) * (th - 1.0) * dt)
            _, gamma_th = zoh_second_order(f, z, th * dt)
            out[j, m] = (w * back[0, 0], w * back[0, 1], w * (gamma_th - back @ gamma)[0])
    return out.ravel()


def prony_coefficients(tau: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-step Prony recursion coefficients (a_i, b_i, c_i) for retardation times tau (s)
    and step dt (s), exact for a force that is the parabola through the last three steps."""
    a = np.exp(-dt / tau)
    b = tau * (1.0 - a) / dt
    # (1/dt) * integral_0^dt exp(-(dt - t)/tau) (t/dt - 1/2) dt, in closed form
    c = (tau * (1.0 - a) / 2 - tau**2 * (1.0 - a) / dt + tau * a) / dt
    return a, b, c


def shape_constant(shape: str, tip_radius: float, half_angle_deg: float,
                   poisson: float) -> float:
    """Constant C1 of the creep-form contact law per tip shape (Sneddon), such that

    paraboloid: h^1.5 = C1 * integral J dP, C1 = 3 (1-nu^2) / (4 sqrt R);
    cone:       h^2 = C1 * integral J dP, C1 = pi (1-nu^2) / (2 tan alpha);
    sphere:     G(a) = C1 * integral J dP, C1 = 1 - nu^2, with
                G(a) = ((a^2 + R^2) ln((R+a)/(R-a)) - 2 a R) / 2 and h = (a/2) ln((R+a)/(R-a));
    sphero_cone: G(a) = C1 * integral J dP, C1 = 1 - nu^2, G and h of Briscoe's blunted cone
                (kernel._spherocone_g).
    """
    if shape == "paraboloid":
        return float(contact_constant(tip_radius, poisson))
    if shape == "cone":
        return float(np.pi * (1.0 - poisson**2) / (2.0 * np.tan(np.radians(half_angle_deg))))
    if shape in ("sphere", "sphero_cone"):
        return float(1.0 - poisson**2)
    raise ValueError(f"unknown tip shape {shape!r}: expected one of {tuple(SHAPES)}")


def butterworth_lowpass_ss(order: int, cutoff_rad_s: float) -> tuple[np.ndarray, ...]:
    """(A, B, C) of the analog Butterworth low-pass of `order` with its -3 dB point at
    `cutoff_rad_s` (rad/s), DC gain 1, in controllable canonical form (the form of
    scipy.signal.tf2ss): A's first row -a_1 .. -a_n of the denominator s^n + a_1 s^(n-1) +
    ... + a_n, ones below the diagonal, B = e_1, C = (0, ..., 0, cutoff^n). The poles are
    -cutoff exp(j pi m / (2 n)), m = -n+1, -n+3, .. n-1 (the left half of the circle).
    Written out rather than taken from scipy.signal, whose import (~0.5 s, scipy.stats with
    it) the target would otherwise pay at every start; tests/test_twin_physics.py checks it
    against scipy.signal.butter and zpk2ss."""
    n, wc = int(order), float(cutoff_rad_s)
    if n < 1 or not (np.isfinite(wc) and wc > 0):
        raise ValueError(f"need order >= 1 and a cutoff > 0 rad/s, got {order!r}, {cutoff_rad_s!r}")
    poles = wc * -np.exp(1j * np.pi * np.arange(-n + 1, n, 2) / (2 * n))
    den = np.poly(poles).real  # conjugate pairs (and -wc for odd n): a real polynomial
    a = np.zeros((n, n))
    a[0] = -den[1:]
    a[np.arange(1, n), np.arange(n - 1)] = 1.0
    b = np.zeros((n, 1))
    b[0, 0] = 1.0
    c = np.zeros((1, n))
    c[0, -1] = wc**n
    return a, b, c


def anti_alias_filter(cutoff_hz: float, step: float) -> tuple[np.ndarray, ...]:
    """Butterworth low-pass of order FILTER_ORDER at `cutoff_hz` (analog prototype), exactly
    discretised for an input linear between steps of `step` s (first-order hold).

    Returns (Phi, G1, G2, C, x_ss): x <- Phi x + G1 u_start + G2 u_end, y = C x; x_ss the state
    at rest for a unit constant input (DC gain 1).
    """
    a, b, c = butterworth_lowpass_ss(FILTER_ORDER, 2 * np.pi * cutoff_hz)
    n = a.shape[0]
    aug = np.zeros((n + 2, n + 2))
    aug[:n, :n] = a * step
    aug[:n, n] = b[:, 0] * step
    aug[n, n + 1] = 1.0
    e = expm(aug)
    phi, ga, gb = e[:n, :n], e[:n, n], e[:n, n + 1]
    xss = -np.linalg.solve(a, b[:, 0])
    return tuple(np.ascontiguousarray(v, dtype=float) for v in (phi, ga - gb, gb, c[0], xss))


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


# ---------------------------------------------------------------- exact lever integration
# (cantilever.integrator = "exact"): the lever's modes, the contact's linear part and the
# deflection channel's AI filter are one linear system, integrated exactly per (sub-)step by a
# matrix exponential precomputed for a geometric grid of contact stiffnesses; only the
# contact's remainder (its deviation from that linear spring) is sub-stepped.
EXACT_K_RATIO = 1.1  # ratio of neighbouring contact stiffnesses in the table grid
EXACT_K_MIN = 1e-3  # smallest tabulated contact stiffness, in units of the lever's k
EXACT_ARMS = 8  # at most this many (the fastest) relaxation terms in the linear contact
EXACT_CONTACT_SUBSTEPS = 2  # remainder sub-steps per sample in contact (or touching)


@dataclass(frozen=True)
class ExactTables:
    """Tables of the exact integrator (see `exact_tables`)."""

    tab: np.ndarray  # (G + 1, L, 2 L + Q + 6) per stiffness entry; the last: free, whole sample
    kc: np.ndarray  # (G + 1, 5 + A): the entry's static spring k_inf (N/m), dashpot c'
    # (N s/m), the tip's response to the remainder's end value: position c1 (m/N), velocity
    # c1v (m/(N s)); beta (the linear force's response to it), the stiffness band (N/m) the
    # entry is kept for, the A arms' k_i (N/m)
    pz: np.ndarray  # (3, Q, Q + 1): piezo map over a sub-step, over a sample, and back
    out: np.ndarray  # (8, max(L, Q)): rows X~ and X~' over Y; z, b, z', b' over q; [6]:
    # first arm index in Y, number of arms
    zf: np.ndarray  # (F, F + Q + 1): the z channel's filter over a sample (exact)
    substeps: int  # M, remainder sub-steps per sample in contact
    noise_columns: int  # standard normals per sub-step (L)


def _lever_physics(config: Config) -> tuple[np.ndarray, ...]:
    """The lever's modes as `beam_table` builds them, physical (not BDF2-fitted): end
    stiffness k_n (N/m), the one generalised mass (kg), damping c_n (N s/m), gamma_n, sigma_n,
    and (rigid, residual, residual_slope)."""
    k = config["cantilever.spring_constant"]
    f1 = config["cantilever.free_resonance_hz"]
    if config["cantilever.model"] == "beam":
        bm = beam_modes()
        ks, fs_ = k * bm.stiffness_ratio, f1 * bm.freq_ratio
        qs = np.array([config["cantilever.quality_factor"],
                       *config["cantilever.higher_modes_quality_factor"]])
        gam, sig = bm.participation, bm.slope_factor
        extra = (float(1.0 - gam.sum()), bm.residual / k, bm.residual_slope / k)
    else:
        ks, fs_ = np.array([k]), np.array([f1])
        qs = np.array([config["cantilever.quality_factor"]])
        gam, sig = np.ones(1), np.ones(1)
        extra = (0.0, 0.0, 0.0)
    mass = ks[0] / (2 * np.pi * fs_[0]) ** 2
    damp = mass * 2 * np.pi * fs_ / qs
    return ks, mass, damp, gam, sig, extra


def _piezo_modes_into(a: np.ndarray, i0: int, iu: int, freqs, damps) -> None:
    """Write the piezo's modes (position, rate; natural frequencies `freqs` Hz, damping ratios
    `damps`, unit static gain from the held input) into the system matrix `a`: mode m's
    states at i0 + 2m, i0 + 2m + 1, the input's state at iu."""
    for m in range(len(freqs)):
        w = 2 * np.pi * freqs[m]
        iq = i0 + 2 * m
        a[iq, iq + 1] = 1.0
        a[iq + 1, iq] = -w * w
        a[iq + 1, iq + 1] = -2 * damps[m] * w
        a[iq + 1, iu] = w * w


def exact_tables(config: Config, dt: float, k_max: float, filtered: bool,
                 relaxation: tuple[float, np.ndarray, np.ndarray]) -> ExactTables:
    """The exact lever integrator's tables for sample interval dt (s).

    Continuous system, state Y = (y_n, y_n' per lever mode (absolute modal coordinates, m),
    the deflection channel's filter states, the contact's fast relaxation states w_i (m))
    driven by the piezo's modes q (exact path, the input u held) and the inputs: stage height
    s (m, linear over a step), the contact remainder R (N, linear over a step), the
    deflection drift d (m, held). The tip force is F = F_lin + R with the linear
    viscoelastic contact of the table entry on the gap g = s_full - X~ (X~ = sum y_n +
    rigid b; b = -z tip-scanning, or s_full = s + z sample-scanning):
        F_lin = k_inf g + c' g' + sum_i k_i w_i,   w_i' = -w_i / rho_i + g',
    i.e. a disc of contact radius a: k = 2 a E (the relaxation modulus E*(t) = E_inf +
    sum E_i exp(-t/rho_i); relaxation times beyond 20 samples count as springs here, their
    slow relaxation is left to the remainder), in series with the dropped modes' compliance;
        M y_n'' + c_n y_n' + k_n y_n = k_n gamma_n b + F + thermal force (PSD 2 kB T c_n),
        filter input det + d, det = sum sigma_n (y_n - gamma_n b) + residual_slope F.
    `relaxation` = (E_inf, E_i, rho_i) (Pa, Pa, s; plane-strain moduli).
    Per entry (column blocks of `tab`): Phi_YY, Phi_Yq, the responses to u, s at the step's
    start and end, R at its start and end, d, then S (its significant columns) with S S^T
    the thermal noise covariance over a whole sample (Van Loan; added at the sample's end).
    Grid: instantaneous stiffness 0, then k_lever EXACT_K_MIN EXACT_K_RATIO^i up to k_max;
    step dt / EXACT_CONTACT_SUBSTEPS;
    the last entry k = 0 over the whole sample (out of contact)."""
    ks, mass, damp, gam, sig, (rigid, res, res_slope) = _lever_physics(config)
    nb = ks.size
    freqs = np.array([config["piezo.resonance_hz"], *config["piezo.higher_modes_hz"]])
    damps = np.array([config["piezo.damping_ratio"], *config["piezo.higher_modes_damping"]])
    higher = config["piezo.higher_modes_weight"]
    wts = np.array([1.0 - sum(higher), *higher])
    npz = freqs.size
    nq = 2 * npz
    tip_side = config["piezo.actuates"] == "tip"
    if filtered:
        fa, fb, _ = butterworth_lowpass_ss(FILTER_ORDER, 2 * np.pi * config["daq.ai_filter_hz"])
        nf = fa.shape[0]
    else:
        nf = 0
    e_inf, e_i, rho_i = relaxation
    fast = rho_i < 20 * dt
    if np.sum(fast) > EXACT_ARMS:  # the slower ones count as springs
        fast = fast & (rho_i <= np.sort(rho_i[fast])[EXACT_ARMS - 1])
    e_static = e_inf + float(np.sum(e_i[~fast]))
    e_arm, rho_arm = e_i[fast], rho_i[fast]
    e0 = e_inf + float(np.sum(e_i))  # E*(0)
    na = e_arm.size
    ia = 2 * nb + nf  # first arm state
    nl = ia + na
    temp = config["cantilever.temperature"]
    zrow = np.zeros(nq)
    zrow[0::2] = wts
    brow = -zrow if tip_side else np.zeros(nq)  # base b from q
    srow = np.zeros(nq) if tip_side else zrow  # piezo part of the surface
    xrow = np.zeros(nl)
    xrow[0:2 * nb:2] = 1.0
    xvrow = np.zeros(nl)
    xvrow[1:2 * nb:2] = 1.0

    def gains(kp: float) -> tuple[float, np.ndarray]:
        """(k_inf, k_i) of the entry of instantaneous stiffness kp (series included)."""
        kc = kp / (1.0 - kp * res)  # the contact alone
        a2 = kc / e0 / (1.0 + kc * res)  # 2 a, scaled for the series compliance
        return a2 * e_static, a2 * e_arm

    def dashpot(kp: float, h: float) -> float:
        """Damping (N s/m) in parallel with the contact spring: none while the coupled contact
        mode is resolved by the step (omega h <= pi), critical from omega h = 2 pi on (a
        stiff contact, e.g. sapphire's ~2 MHz mode at 10 us steps, then follows quasi-
        statically, as the BDF2 kernel's L-stability made it; its ringing is not resolved)."""
        om = np.sqrt((kp + ks[0]) / mass)
        zeta = float(np.clip((om * h - np.pi) / np.pi, 0.0, 1.0))
        return 2.0 * zeta * np.sqrt(kp * mass)

    def augmented(kp: float, cd: float, h: float) -> tuple[np.ndarray, np.ndarray]:
        """The system over a step of h, as one matrix on the augmented state
        (Y, q, u, d, s, R, s rate, R rate); s and R ramp from their start values by their
        rates (the step's differences, / h). And the Van Loan matrix of the thermal noise."""
        n = nl + nq
        nn = n + 6
        iu, i_d, i_s, i_r, i_sr, _ = range(n, nn)
        aug = np.zeros((nn, nn))
        grow = np.zeros(nn)  # the gap g = s_full - X~
        grow[:nl] -= xrow
        grow[nl:n:2] += (srow - rigid * brow)[0::2]
        grow[i_s] += 1.0
        gdrow = np.zeros(nn)  # its rate
        gdrow[:nl] -= xvrow
        gdrow[nl + 1:n:2] += (srow - rigid * brow)[0::2]
        gdrow[i_sr] += 1.0 / h
        k_inf, k_arm = gains(kp)
        frow = k_inf * grow + cd * gdrow
        frow[ia:nl] += k_arm
        frow[i_r] += 1.0
        for m in range(nb):
            iy, iv = 2 * m, 2 * m + 1
            aug[iy, iv] = 1.0
            aug[iv, iy] -= ks[m] / mass
            aug[iv, iv] -= damp[m] / mass
            aug[iv, nl:n:2] += ks[m] * gam[m] * brow[0::2] / mass
            aug[iv] += frow / mass
        if nf:
            # det = sum sigma (y - gamma b) + res_slope F, into the filter
            drow = res_slope * frow
            drow[0:2 * nb:2] += sig
            drow[nl:n:2] -= float(np.sum(sig * gam)) * brow[0::2]
            drow[i_d] += 1.0
            sl = slice(2 * nb, ia)
            aug[sl, sl] += fa
            aug[sl] += np.outer(fb[:, 0], drow)
        for i in range(na):
            aug[ia + i] = gdrow
            aug[ia + i, ia + i] -= 1.0 / rho_arm[i]
        _piezo_modes_into(aug, nl, iu, freqs, damps)
        aug[i_s, i_sr] = 1.0 / h
        aug[i_r, i_r + 2] = 1.0 / h
        # thermal noise covariance of Y over the step (Van Loan), W = diag(2 kB T c_n)
        al = aug[:nl, :nl]
        g = np.zeros((nl, nb))
        for m in range(nb):
            g[2 * m + 1, m] = 1.0 / mass
        vl = np.zeros((2 * nl, 2 * nl))
        vl[:nl, :nl] = -al
        vl[:nl, nl:] = g @ np.diag(2 * BOLTZMANN * temp * damp) @ g.T
        vl[nl:, nl:] = al.T
        return aug, vl

    def entries(kps: np.ndarray, h: float, noise: bool) -> tuple[np.ndarray, ...]:
        """Per stiffness: the table block without S, the noise factors (eigenvalues, vectors
        of the covariance), the kc rows; the piezo's (Phi, Gamma u) over h."""
        n = nl + nq
        cds = np.array([dashpot(kp, h) for kp in kps])
        mats = [augmented(kp, cd, h) for kp, cd in zip(kps, cds, strict=True)]
        e = _expm_batch(np.array([m[0] for m in mats]) * h)
        lam = vec = None
        if noise:
            # Van Loan over h / 64 (its exp(-A h) block stays finite for a stiff contact),
            # then doubled: Q(2 t) = Q(t) + Phi(t) Q(t) Phi(t)^T
            hv = h / 64
            ev = _expm_batch(np.array([m[1] for m in mats]) * hv)
            cov = np.swapaxes(ev[:, nl:, nl:], 1, 2) @ ev[:, :nl, nl:]
            phi_v = np.swapaxes(ev[:, nl:, nl:], 1, 2)
            for _ in range(6):
                cov = cov + phi_v @ cov @ np.swapaxes(phi_v, 1, 2)
                phi_v = phi_v @ phi_v
            cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
            lam, vec = np.linalg.eigh(cov)
        gu, gd, gs, gr, gsd, grd = (e[:, :n, n + i] for i in range(6))
        tab = np.concatenate([e[:, :nl, :nl], e[:, :nl, nl:n], gu[:, :nl, None],
                              (gs - gsd)[:, :nl, None], gsd[:, :nl, None],
                              (gr - grd)[:, :nl, None], grd[:, :nl, None], gd[:, :nl, None]],
                             axis=2)
        c1 = grd[:, :nl] @ xrow
        c1v = grd[:, :nl] @ xvrow
        rows = []
        for i, (kp, cd) in enumerate(zip(kps, cds, strict=True)):
            k_inf, k_arm = gains(kp)
            # F_lin at a step's end falls by beta per unit of the remainder's end value
            beta = k_inf * c1[i] + cd * c1v[i] - float(k_arm @ grd[i, ia:nl])
            # kept while the contact's stiffness is within 3/4 of a grid step of the entry's
            lo_b, hi_b = kp * EXACT_K_RATIO**-0.75, kp * EXACT_K_RATIO**0.75
            rows.append([k_inf, cd, c1[i], c1v[i], beta, lo_b, hi_b, *k_arm])
        return tab, lam, vec, np.array(rows), e[0, nl:n, nl:n], gu[0, nl:n]

    m_sub = EXACT_CONTACT_SUBSTEPS
    hc = dt / m_sub
    k = config["cantilever.spring_constant"]
    lo = EXACT_K_MIN * k
    n_grid = max(1, int(np.ceil(np.log(max(k_max, lo) / lo) / np.log(EXACT_K_RATIO)))) + 1
    kps = np.concatenate([[0.0], lo * EXACT_K_RATIO ** np.arange(n_grid)])
    tab_c, _, _, kc_c, pphi, _ = entries(kps, hc, False)
    tab_s, lam_s, vec_s, kc_s, pphi_s, pgu_s = entries(np.concatenate([kps, [0.0]]), dt, True)
    # the thermal noise is added once per sample, with its exact covariance over the sample
    # for the entry in use at its end (the remainder does not act on it within the sample)
    lam, vec = lam_s, vec_s
    # noise: the covariance's significant directions only (std above 1e-6 of the largest)
    keep = max(2, int(np.max(np.sum(lam > 1e-12 * lam.max(axis=1, keepdims=True), axis=1))))
    order = np.argsort(-lam, axis=1)[:, :keep]
    lam_k = np.take_along_axis(lam, order, axis=1)
    vec_k = np.take_along_axis(vec, order[:, None, :], axis=2)
    sq = vec_k * np.sqrt(np.clip(lam_k, 0.0, None))[:, None, :]
    tab = np.concatenate([np.concatenate([tab_c, tab_s[-1:]]), sq], axis=2)
    kc = np.concatenate([kc_c, kc_s[-1:]])
    _, _, _, _, _, pgu = entries(np.zeros(1), hc, False)
    # piezo: over a sub-step, over a sample, and the state at the interval start from its
    # end p and the held input u: q0 = Phi(dt)^-1 (p - Gamma u)
    pz = np.zeros((3, nq, nq + 1))
    pz[0, :, :nq], pz[0, :, nq] = pphi, pgu
    pz[1, :, :nq], pz[1, :, nq] = pphi_s, pgu_s
    back = np.linalg.inv(pphi_s)
    pz[2, :, :nq], pz[2, :, nq] = back, -back @ pgu_s
    # the z channel's AI filter over a sample, driven by the piezo path exactly: its state at
    # the end from its start, the piezo state at the interval start and the held input
    zf = np.zeros((max(nf, 1), max(nf, 1) + nq + 1))
    if nf:
        az = np.zeros((nf + nq + 1, nf + nq + 1))
        az[:nf, :nf] = fa
        az[:nf, nf:nf + nq] = np.outer(fb[:, 0], zrow)
        _piezo_modes_into(az, nf, nf + nq, freqs, damps)
        zf = _expm_batch(az[None] * dt)[0, :nf, :]
    out = np.zeros((8, max(nl, nq)))
    out[0, :nl] = xrow
    out[1, :nl] = xvrow
    out[2, :nq] = zrow
    out[3, :nq] = brow
    out[4, 1:nq:2] = zrow[0::2]  # piezo velocity
    out[5, 1:nq:2] = brow[0::2]  # base velocity
    out[6, 0] = ia  # first relaxation state in Y
    out[6, 1] = na
    return ExactTables(tab=np.ascontiguousarray(tab), kc=np.ascontiguousarray(kc), pz=pz,
                       out=out, zf=np.ascontiguousarray(zf), substeps=m_sub,
                       noise_columns=keep)


def relaxation_spectrum(mat: Material, dt: float) -> tuple[float, np.ndarray, np.ndarray]:
    """The plane-strain relaxation modulus E*(t) = E_inf + sum E_i exp(-t/rho_i) of a Prony
    creep compliance (contact_mdr.mdr_tables): (E_inf Pa, E_i Pa, rho_i s)."""
    from firmware_sim.plant.contact_mdr import M_DECAY, M_E

    m, _, _, e_inf, _ = mdr_tables(mat.J0, mat.Ji, mat.tau_i, mat.poisson, dt)
    return e_inf, m[M_E].copy(), dt / m[M_DECAY]


def _expm_batch(a: np.ndarray) -> np.ndarray:
    """exp of a stack of square matrices (G, n, n): each balanced by its own diagonal
    similarity (scipy.linalg.matrix_balance: lever and piezo velocities are ~1e5 times their
    positions) and scaled by its own power of two, then a degree-18 Taylor polynomial (the
    scaled norm <= 1/2: truncation below 1e-22 relative) and squaring, members of equal
    scaling together."""
    from scipy.linalg import matrix_balance

    g, n = a.shape[0], a.shape[-1]
    scales = np.ones((g, n))
    b = np.empty_like(a)
    for i in range(g):
        _, (sc_i, _) = matrix_balance(a[i], permute=False, separate=True)
        scales[i] = sc_i
        b[i] = a[i] * (1.0 / sc_i)[:, None] * sc_i[None, :]
    norms = np.max(np.sum(np.abs(b), axis=1), axis=1)
    sqs = np.maximum(0, np.ceil(np.log2(np.maximum(norms, 1e-300) / 0.5))).astype(int)
    out = np.empty_like(a)
    for sq in np.unique(sqs):
        idx = np.flatnonzero(sqs == sq)
        x = b[idx] / 2.0**sq
        e = np.broadcast_to(np.eye(n), x.shape).copy()
        for d in range(18, 0, -1):  # Horner: I + x/1 (I + x/2 (I + ...))
            e = np.eye(n) + (x @ e) / d
        for _ in range(sq):
            e = e @ e
        out[idx] = e
    return out * scales[:, :, None] * (1.0 / scales)[:, None, :]

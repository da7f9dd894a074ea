"""The realistic-bench physics of the emulator (issue 10), each checked against an independent
reference: a fine-step ODE solution of the whole chain (scipy), Sneddon's published contact
laws, the KWW formula, the DMT pull-off force, the Butterworth response."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy import signal
from scipy.integrate import solve_ivp
from scipy.interpolate import CubicSpline
from scipy.optimize import brentq

import firmware_sim as fs
from firmware_sim.config import DEFAULT_CONFIG_TEXT, ConfigError
from firmware_sim.plant import kernel as K
from firmware_sim.plant.params import BOLTZMANN, plant_params, site_material

CONFIGS = Path(fs.__file__).parent / "configs"
FS = 50e3
QUIET = {"cantilever.temperature": 0.0, "noise.deflection_rms": 0.0,
         "noise.drift_rate_rms": 0.0, "noise.z_sensor_rms": 0.0}


# The issue-10 bench these tests check: the realistic bench with the point-mass lever and the
# sphere, exactly nominal (the issue-20 laws beyond it: tests/test_twin_laws.py)
from conftest import ISSUE10  # noqa: E402


@pytest.fixture(scope="module")
def realistic():
    return fs.load_config(CONFIGS / "realistic.toml").replace(**ISSUE10)


def seed_ideal():
    """The seed's idealisation (configs/seed_ideal.toml, emulator tables)."""
    from spmdaq.measure.config import load_measure_config

    return fs.config.parse_config(load_measure_config(CONFIGS / "seed_ideal.toml")[1])


# ---------------------------------------------------------------- independent references

def sneddon_sphere_table(radius):
    """Sphere (Sneddon): h(a) = (a/2) ln((R+a)/(R-a)), P(1-nu^2)/E = G(a) =
    ((a^2+R^2) ln((R+a)/(R-a)) - 2aR)/2, tabulated and splined as log G over log h."""
    a = radius * np.geomspace(1e-4, 0.97, 6000)
    ln = np.log((radius + a) / (radius - a))
    h = 0.5 * a * ln
    g = 0.5 * ((a**2 + radius**2) * ln - 2 * a * radius)
    spline = CubicSpline(np.log(h), np.log(g))

    def geometry(hh):
        if hh < h[0]:
            return 4 * np.sqrt(radius) / 3 * hh**1.5  # a < 1e-4 R: the paraboloid to 1e-8
        return float(np.exp(spline(np.log(hh))))
    return geometry


def reference_chain(cfg, site, ao, stage=(0.0, 0.0)):
    """The plant from AO to deflection, as one ODE integrated by scipy (LSODA, rtol 1e-10)
    over each sample interval: DAC codes and latency, linear piezo modes driven by the held
    AO (hysteresis off in these tests), a point-mass tip with air damping on its absolute
    velocity, DMT adhesion, and the Lee-Radok contact written with states
    w_i' = (P - w_i)/tau_i, for which the creep-form law reads f(h)/(1-nu^2) = J(0) P -
    sum J_i w_i. `stage` = (s0 m, v m/s): the surface (tip-scanning piezo) at s0 + v t, 0
    the height at which it meets the tip at rest at 0 V. Returns deflection and piezo z at
    the sample instants."""
    dt = 1 / cfg["daq.sample_rate"]
    k = cfg["cantilever.spring_constant"]
    w0 = 2 * np.pi * cfg["cantilever.free_resonance_hz"]
    m = k / w0**2
    c = m * w0 / cfg["cantilever.quality_factor"]
    radius = cfg["cantilever.tip_radius"]
    if site == "pdms":
        j0, ji = cfg["samples.pdms.J0"], np.array(cfg["samples.pdms.Ji"])
        tau = np.array(cfg["samples.pdms.tau_i"])
    else:
        j0, ji, tau = 1 / cfg["samples.sapphire.youngs_modulus"], np.zeros(0), np.zeros(0)
    nu = cfg[f"samples.{site}.poisson"]
    adhesion = cfg[f"samples.{site}.adhesion_force"]
    geometry = (sneddon_sphere_table(radius) if cfg["cantilever.tip_shape"] == "sphere"
                else (lambda hh: 4 * np.sqrt(radius) / 3 * hh**1.5))
    tip = cfg["piezo.actuates"] == "tip"
    fr = 2 * np.pi * np.array([cfg["piezo.resonance_hz"], *cfg["piezo.higher_modes_hz"]])
    zeta = np.array([cfg["piezo.damping_ratio"], *cfg["piezo.higher_modes_damping"]])
    wt = np.array([1 - sum(cfg["piezo.higher_modes_weight"]), *cfg["piezo.higher_modes_weight"]])
    lsb = 2 * cfg["daq.ao_range"] / 2 ** cfg["daq.bits"]
    lag = cfg["daq.latency_samples"] - 1
    u = np.concatenate([np.zeros(lag), np.round(ao / lsb) * lsb])[:len(ao)]
    u = u * cfg["piezo.gain_nm_per_volt"] * 1e-9
    nm = len(fr)

    def rhs(t, y, un):
        ym, yv, x, v, w = y[:nm], y[nm:2 * nm], y[2 * nm], y[2 * nm + 1], y[2 * nm + 2:]
        z = wt @ ym
        s, b = (0.0, -z) if tip else (z, 0.0)
        s += stage[0] + stage[1] * t
        h = s - x
        pc = max((geometry(h) / (1 - nu**2) + ji @ w) / (j0 + ji.sum()), 0.0) if h > 0 else 0.0
        f_tip = pc - adhesion if pc > 0 else 0.0
        acc = (-k * (x - b) - c * v + f_tip) / m
        return np.concatenate([yv, fr**2 * (un - ym) - 2 * zeta * fr * yv, [v, acc],
                               (pc - w) / tau])

    y = np.zeros(2 * nm + 2 + tau.size)
    atol = np.concatenate([np.full(nm, 1e-16), np.full(nm, 1e-12), [1e-17, 1e-12],
                           np.full(tau.size, 1e-18)])
    defl, zs = np.empty(len(ao)), np.empty(len(ao))
    for n in range(len(ao)):
        z = wt @ y[:nm]
        zs[n], defl[n] = z, y[2 * nm] + (z if tip else 0.0)
        y = solve_ivp(rhs, (n * dt, (n + 1) * dt), y, method="LSODA", args=(u[n],),
                      rtol=1e-10, atol=atol).y[:, -1]
    return defl, zs


@pytest.mark.parametrize("integrator", ["bdf2", "exact"])
@pytest.mark.parametrize("site, n", [("pdms", 400), ("sapphire", 200)])
def test_oscillator_matches_a_fine_step_reference(realistic, site, n, integrator):
    """Realistic bench (oscillator, tip-scanning, sphere, adhesion): the plant's deflection
    equals the independent ODE solution, with either lever integrator (BDF2 sub-steps; the
    exact one: matrix exponentials and 2 remainder sub-steps). On sapphire the coupled
    contact mode lies near 2 MHz (stiff: 0.05 samples of period); on PDMS near 14 kHz (in
    band)."""
    cfg = realistic.replace(**QUIET, **{"piezo.hysteresis_width": 0.0,
                                        "cantilever.integrator": integrator})
    if site == "sapphire":
        # DMT's force step at h = 0 makes the 2 MHz, Q ~ 5000 contact mode chatter in the
        # reference solver at first touch; adhesion is checked on its own below
        cfg = cfg.replace(**{"samples.sapphire.adhesion_force": 0.0})
    rng = np.random.default_rng(0)
    ao = 0.6 + 0.05 * np.convolve(rng.standard_normal(n), np.ones(3) / 3, "same")
    ao[:150] = np.linspace(0.0, 0.6, 150)
    r = fs.simulate(cfg, ao, site=site)
    ref, z_ref = reference_chain(cfg, site, ao)
    np.testing.assert_allclose(r.z_piezo, z_ref, rtol=0, atol=1e-14)  # same drive
    steady = slice(150, None)
    assert r.force[steady].min() > -cfg[f"samples.{site}.adhesion_force"]  # stays in contact
    err = r.true_deflection[steady] - ref[steady]
    dynamic = np.std(ref[steady])
    assert dynamic > 0.5e-9  # the drive really moves it
    assert np.max(np.abs(err)) / dynamic < 0.02
    assert np.sqrt(np.mean(err**2)) / dynamic < 0.005


@pytest.mark.parametrize("integrator", [
    "bdf2",
    pytest.param("exact", marks=pytest.mark.xfail(
        strict=True, reason="known defect of the opt-in exact integrator: a tip chattering "
        "at the DMT step of an adhesive soft contact gains energy (8.6 nm against the "
        "reference, docs/emulator.md)"))])
def test_adhesive_force_curve_on_pdms_matches_the_fine_step_reference(realistic, integrator):
    """A force curve on PDMS with DMT adhesion (extension through the snap-in, where the tip
    chatters on the surface, to 60 nm of z and 16 nm of deflection, and the retract through
    the pull-off): the plant's deflection equals the independent ODE solution to 1.5 nm
    (max; the DMT force step at h = 0 makes the touch a discontinuity) and 0.2 nm (rms). A
    map pixel's static indentation is read from such curves."""
    cfg = realistic.replace(**QUIET, **{"piezo.hysteresis_width": 0.0,
                                        "cantilever.integrator": integrator})
    n = 3000
    ao = np.concatenate([np.linspace(-0.3, 1.2, n // 2), np.linspace(1.2, -0.6, n - n // 2)])
    r = fs.simulate(cfg, ao, site="pdms")
    ref, _ = reference_chain(cfg, "pdms", ao)
    assert np.ptp(ref) > 10e-9 and np.count_nonzero(r.force) > n // 2  # it really indents
    err = r.true_deflection - ref
    assert np.max(np.abs(err)) < 1.5e-9
    assert np.sqrt(np.mean(err**2)) < 0.2e-9


@pytest.fixture(scope="module")
def stage_approach(realistic):
    """The coarse stage lifts sapphire (no adhesion: see above) into the tip at z_speed from
    4 nm below it, then presses on (0 V on the piezo): the configuration, the start, the
    speed and the reference's deflection (the surface at the sample instant n is the stage's
    after n + 1 steps of the motor)."""
    cfg = realistic.replace(**QUIET, **{"piezo.hysteresis_width": 0.0,
                                        "samples.sapphire.adhesion_force": 0.0})
    n, s0, v = 300, -4e-9, cfg["stage.z_speed"]
    ref, _ = reference_chain(cfg, "sapphire", np.zeros(n),
                             stage=(s0 + v / cfg["daq.sample_rate"], v))
    return cfg, s0, v, ref


@pytest.mark.parametrize("integrator", ["bdf2", "exact"])
def test_stage_approach_onto_a_stiff_surface_matches_the_fine_step_reference(
        stage_approach, integrator):
    """The touch of a moving surface (the coarse approach before every capture; the contact
    mode near 2 MHz, far above the sample rate): either integrator follows the independent
    ODE solution to 0.5 nm (the reference's elastic chatter at the touch is ~0.2 nm) and the
    tip then rides on the surface. An exact integrator that took the surface's rate within a
    sub-step 4x too small kicked the tip off by 50-100 nm here (the DEFLECTION_LIMIT faults
    of full measurements)."""
    cfg, s0, v, ref = stage_approach
    plant = fs.plant.Plant(cfg.replace(**{"cantilever.integrator": integrator}),
                           site="sapphire", stage_z=0.0)
    plant.state[:] = 0.0
    plant.state[K.S_STAGE_Z] = -cfg["samples.sapphire.surface_height"] + s0
    out = plant.run(np.zeros(ref.size), stage_velocity=v, stage_target=1.0)
    assert ref[-1] > 100e-9  # the surface pushed the lever up by > 100 nm
    assert out.contact_samples > 280  # touched after ~10 samples and stayed
    assert np.max(np.abs(out.deflection - ref)) < 0.5e-9


def test_oscillator_differs_from_quasi_static_in_band(realistic):
    """At 4.5 kHz the tip's inertia and damping change the force against k d by several %:
    the twin is not the seed's model (the oscillator really acts)."""
    cfg = realistic.replace(**QUIET, **{"piezo.hysteresis_width": 0.0})
    t = np.arange(20_000) / FS
    ao = 0.6 + 0.04 * np.sin(2 * np.pi * 4500 * t)
    ao[:5000] = np.linspace(0, 0.6, 5000)
    osc = fs.simulate(cfg, ao, site="pdms")
    qs = fs.simulate(cfg.replace(**{"cantilever.dynamics": "quasi_static"}), ao, site="pdms")
    k = cfg["cantilever.spring_constant"]
    tail = slice(10_000, None)
    amp_osc = np.std(osc.force[tail])
    # quasi-static: force = k d exactly; oscillator: force differs from k d
    np.testing.assert_allclose(qs.force[tail] + cfg["samples.pdms.adhesion_force"] * 0,
                               k * qs.true_deflection[tail], rtol=1e-9, atol=1e-18)
    mismatch = np.std(osc.force[tail] - k * osc.true_deflection[tail]) / amp_osc
    assert mismatch > 0.05


@pytest.mark.parametrize("rate", [50e3, 100e3])
def test_free_ringdown_is_the_damped_oscillator(realistic, rate):
    """Free tip (surface 1 um away, no noise, no drive) released from 10 nm at rest: its
    deflection is the damped cosine of m x'' + c x' + k x = 0, written out here, to 1e-4 of
    its envelope over 20 periods (plain BDF2 at these 1 us sub-steps is 16 % off by then: the
    scheme's mass and damping are refitted so its free poles are exact)."""
    cfg = realistic.replace(**QUIET, **{"daq.ai_filter_hz": 0.0, "daq.sample_rate": rate,
                                        "cantilever.model": "point_mass"})
    f0, q = cfg["cantilever.free_resonance_hz"], cfg["cantilever.quality_factor"]
    w0 = 2 * np.pi * f0
    sig, wd = -w0 / (2 * q), w0 * np.sqrt(1 - 1 / (4 * q * q))
    x0 = 10e-9

    def x(t):  # x(0) = x0, x'(0) = 0
        return x0 * np.exp(sig * t) * (np.cos(wd * t) - sig / wd * np.sin(wd * t))

    def v(t):
        return x0 * np.exp(sig * t) * (sig**2 / wd + wd) * -np.sin(wd * t)

    plant = fs.plant.Plant(cfg, site="pdms", stage_z=-cfg["samples.pdms.surface_height"] - 1e-6)
    hs = 1 / rate / plant.params.scalars[25]  # P_SUBSTEPS
    st = plant.state
    st[K.S_OSC_INIT] = 1.0
    st[K.S_ST_PREV] = st[K.S_STAGE_Z] + cfg["samples.pdms.surface_height"]
    plant.beam_x[0] = x(0.0), v(0.0), x(-hs), v(-hs)  # the one mode's BDF2 history
    n = int(20 / f0 * rate)
    out = plant.run(np.zeros(n))
    t = np.arange(1, n + 1) / rate
    assert out.contact_samples == 0
    # relative to the decaying envelope: the error does not grow (exact frequency and decay)
    err = np.abs(out.deflection - x(t)) / (x0 * np.exp(sig * t))
    assert err.max() < 1e-4


def test_piezo_path_between_samples_is_exact():
    """params.piezo_substeps: the piezo position at each sub-step end, from the modes' state at
    the sample's end and the held input, equals scipy's integration of the mode ODE
    y'' + 2 z w y' + w^2 y = w^2 u over the sample (from the state at its start)."""
    from firmware_sim.plant.params import piezo_substeps

    freqs, damps, weights = [3700.0, 9800.0], [0.03, 0.04], [0.92, 0.08]
    dt, n_sub = 1 / FS, 20
    table = piezo_substeps(freqs, damps, weights, dt, n_sub).reshape(n_sub, 2, 3)
    u = 7e-9
    start = [(2e-9, 3e-5), (-1e-9, -4e-5)]
    th = np.arange(1, n_sub + 1) / n_sub
    expected = np.zeros(n_sub)
    end = []
    for (f, z, w), p0 in zip(zip(freqs, damps, weights, strict=True), start, strict=True):
        om = 2 * np.pi * f
        sol = solve_ivp(lambda _, y, om=om, z=z: [y[1], om**2 * (u - y[0]) - 2 * z * om * y[1]],
                        (0, dt), p0, t_eval=th * dt, rtol=1e-12, atol=1e-22)
        expected += w * sol.y[0]
        end.append(sol.y[:, -1])
    got = sum(table[:, m, 0] * end[m][0] + table[:, m, 1] * end[m][1] + table[:, m, 2] * u
              for m in range(2))
    assert np.max(np.abs(got - expected)) < 1e-6 * np.ptp(expected) + 1e-21
    assert np.ptp(expected) > 1e-9  # the piezo really moves within the sample


def test_thermal_force_out_of_and_in_contact(realistic):
    cfg = realistic.replace(**{"noise.deflection_rms": 0.0, "noise.drift_rate_rms": 0.0,
                               "daq.ai_filter_hz": 0.0})
    k = cfg["cantilever.spring_constant"]
    kt_k = BOLTZMANN * cfg["cantilever.temperature"] / k
    ao = np.concatenate([np.linspace(0, -2, 500), np.full(150_000, -2.0)])
    r = fs.simulate(cfg, ao, site="pdms")
    d = r.true_deflection[10_000:]
    assert r.force[10_000:].max() == 0.0
    assert np.var(d) / kt_k == pytest.approx(1.0, abs=0.08)  # equipartition (2.3 % std)
    f, pxx = signal.welch(d, fs=FS, nperseg=4096)
    assert abs(f[np.argmax(pxx)] / cfg["cantilever.free_resonance_hz"] - 1) < 0.05
    # in contact the thermal force still acts: the deflection fluctuates about its mean
    ao_c = np.concatenate([np.linspace(0, 0.6, 5000), np.full(45_000, 0.6)])
    hot = fs.simulate(cfg, ao_c, site="pdms")
    cold = fs.simulate(cfg.replace(**{"cantilever.temperature": 0.0}), ao_c, site="pdms")
    diff = (hot.true_deflection - cold.true_deflection)[20_000:]
    # contact stiffens the tip (k_c ~ 2 E* a, comparable to k on PDMS): 0.1 .. 1 of kT/k
    assert 0.1 * kt_k < np.var(diff) < kt_k
    assert cold.force[20_000:].min() > 0 - cfg["samples.pdms.adhesion_force"]


# ---------------------------------------------------------------- contact laws (Sneddon)

def _elastic(cfg, shape, **extra):
    return cfg.replace(**QUIET, **{"cantilever.tip_shape": shape,
                                   "samples.sapphire.youngs_modulus": 0.5e6,
                                   "samples.sapphire.adhesion_force": 0.0,
                                   "cantilever.dynamics": "quasi_static",
                                   "piezo.hysteresis_width": 0.0, **extra})


@pytest.mark.parametrize("shape", ["paraboloid", "sphere", "cone"])
def test_elastic_contact_follows_sneddon(shape):
    """Soft elastic sample (E = 0.5 MPa on the 'sapphire' site): force vs indentation of the
    plant against the published laws, written out here."""
    cfg = _elastic(seed_ideal(), shape, **{"cantilever.tip_half_angle_deg": 70.0})
    ao = np.linspace(0, 3.0, 4000)  # 150 nm of piezo: indentations beyond R
    r = fs.simulate(cfg, ao, site="sapphire")
    e, nu, radius = 0.5e6, cfg["samples.sapphire.poisson"], cfg["cantilever.tip_radius"]
    estar = e / (1 - nu**2)
    h, p = r.indentation, r.force
    on = h > 2e-9
    assert on.sum() > 1000
    if shape == "paraboloid":
        theory = 4 * e * np.sqrt(radius) * h[on] ** 1.5 / (3 * (1 - nu**2))
    elif shape == "cone":
        alpha = np.radians(70.0)
        theory = 2 * e * np.tan(alpha) * h[on] ** 2 / (np.pi * (1 - nu**2))
    else:
        def a_of(hh):
            return brentq(lambda a: 0.5 * a * np.log((radius + a) / (radius - a)) - hh,
                          1e-15, radius * (1 - 1e-12), xtol=1e-22)
        a = np.array([a_of(hh) for hh in h[on]])
        theory = e / (2 * (1 - nu**2)) * ((a**2 + radius**2)
                                           * np.log((radius + a) / (radius - a))
                                           - 2 * a * radius)
        # the sphere really departs from the paraboloid at these depths (it lies outside
        # the paraboloid: less contact area, less force at the same depth)
        hertz = 4 * estar * np.sqrt(radius) * h[on] ** 1.5 / 3
        assert np.min(theory / hertz) < 0.95
    np.testing.assert_allclose(p[on], theory, rtol=1e-6)


def test_sphere_creep_form_on_pdms():
    """Viscoelastic sphere: hold the force at P0 by prescribing the surface; the indentation
    must follow G(a(t)) = (1-nu^2) J(t) P0 with the seed's Prony J(t)."""
    cfg = fs.load_config().replace(**{"cantilever.tip_shape": "sphere"})
    p = plant_params(cfg, "pdms")
    mat = site_material(cfg, "pdms")
    k, radius, nu = cfg["cantilever.spring_constant"], cfg["cantilever.tip_radius"], mat.poisson
    p0 = 0.65e-9
    dt = 1 / FS
    t = np.arange(1, 30_001) * dt - dt / 2

    def creep(tt):
        return mat.J0 + (mat.Ji * np.exp(-tt[:, None] / mat.tau_i)).sum(-1)

    def h_of_g(g):
        def a_of(gg):
            return brentq(lambda a: 0.5 * ((a**2 + radius**2)
                                           * np.log((radius + a) / (radius - a))
                                           - 2 * a * radius) - gg, 1e-15, radius * (1 - 1e-12),
                          xtol=1e-22)
        a = np.array([a_of(gg) for gg in g])
        return 0.5 * a * np.log((radius + a) / (radius - a))
    h_theory = h_of_g((1 - nu**2) * creep(t) * p0)
    surface = np.concatenate([[0.0], p0 / k + h_theory])
    state = np.zeros(K.N_STATE)
    prony_x = np.zeros(p.prony_a.size)
    force = np.empty(surface.size)
    for i, s in enumerate(surface):
        force[i], _, _ = K._contact_general(s, s, k, 1, p.scalars[14], radius, p.scalars[15],
                                            0.0, p.prony_a, p.prony_b, p.prony_c, p.prony_j,
                                            prony_x, state, 0.0, 0.0)
    window = (t >= 1e-4) & (t <= 0.5)
    np.testing.assert_allclose(force[1:][window], p0, rtol=1e-2)


# ---------------------------------------------------------------- adhesion (DMT)

@pytest.mark.parametrize("dynamics", ["quasi_static", "oscillator"])
@pytest.mark.parametrize("site", ["sapphire", "pdms"])
def test_dmt_pull_off_equals_the_configured_force(realistic, dynamics, site):
    adhesion = 0.4e-9
    cfg = realistic.replace(**QUIET, **{"cantilever.dynamics": dynamics,
                                        f"samples.{site}.adhesion_force": adhesion})
    up = np.linspace(0, 0.3, 5000)
    hold = np.full(5000, 0.3)
    down = np.linspace(0.3, -0.5, 40_000)  # slow retract through pull-off
    r = fs.simulate(cfg, np.concatenate([up, hold, down]), site=site)
    k = cfg["cantilever.spring_constant"]
    retract = slice(10_000, None)
    f = k * r.true_deflection[retract]
    in_contact = r.indentation[retract] > 0
    assert in_contact[0] and not in_contact[-1]
    # the tip-sample force just before the tip lets go is the pull-off force, -adhesion
    assert -r.force[retract].min() == pytest.approx(adhesion, rel=0.02)
    # quasi-static, the deflection (and its AI reading) sees it too; with the oscillator the
    # snap-off is dynamic (the contact stiffness vanishes as P_c -> 0, the tip mass overshoots)
    measured = r.deflection[retract] * cfg["cantilever.invols_nm_per_volt"] * 1e-9 * k
    if dynamics == "quasi_static":
        assert -f.min() == pytest.approx(adhesion, rel=0.03)
        assert -measured.min() == pytest.approx(adhesion, rel=0.04)
    else:  # the snap-off rings: the deflection overshoots the pull-off force
        assert -f.min() > 0.9 * adhesion


# ---------------------------------------------------------------- materials (KWW, Prony)

@pytest.mark.parametrize("jg, je, tau, beta", [(1.62e-6, 9.11e-6, 5e-3, 0.5),
                                               (1e-6, 4e-6, 2e-4, 0.3),
                                               (2e-6, 3e-6, 1.0, 0.8),
                                               (1e-6, 1e-5, 1e-3, 1.0)])
def test_kww_realisation_within_0p1_percent(jg, je, tau, beta):
    cfg = fs.load_config().replace(**{"samples.pdms.model": "kww", "samples.pdms.Jg": jg,
                                      "samples.pdms.Je": je, "samples.pdms.tau": tau,
                                      "samples.pdms.beta": beta})
    mat = site_material(cfg, "pdms")
    t = np.geomspace(1e-5, 100, 3000)
    formula = je - (je - jg) * np.exp(-((t / tau) ** beta))
    realised = mat.J0 + (mat.Ji * np.exp(-t[:, None] / mat.tau_i)).sum(-1)
    assert np.max(np.abs(realised / formula - 1)) < 1e-3
    assert mat.J0 + mat.Ji.sum() == pytest.approx(jg, rel=1e-6)


def test_kww_creep_in_the_plant():
    """Force step on a KWW material: h^1.5 = C1 J_KWW(t) P0 (paraboloid) within 1 %."""
    jg, je, tau, beta = 1.62e-6, 9.11e-6, 3e-3, 0.45
    cfg = seed_ideal().replace(**{"samples.pdms.model": "kww", "samples.pdms.Jg": jg,
                                  "samples.pdms.Je": je, "samples.pdms.tau": tau,
                                  "samples.pdms.beta": beta})
    p = plant_params(cfg, "pdms")
    k = cfg["cantilever.spring_constant"]
    c1 = 3 * (1 - 0.5**2) / (4 * np.sqrt(cfg["cantilever.tip_radius"]))
    p0 = 0.65e-9
    dt = 1 / FS
    t = np.arange(1, 100_001) * dt - dt / 2
    j = je - (je - jg) * np.exp(-((t / tau) ** beta))
    surface = np.concatenate([[0.0], p0 / k + (c1 * j * p0) ** (2 / 3)])
    force, _ = K.contact_response(surface, k, p.scalars[14], p.scalars[15], p.prony_a,
                                  p.prony_b, p.prony_c, p.prony_j, np.zeros(p.prony_a.size),
                                  np.zeros(K.N_STATE))
    window = (t >= 2e-4) & (t <= 2.0)
    np.testing.assert_allclose(force[1:][window], p0, rtol=1e-2)


@pytest.mark.parametrize("terms", [1, 7])
def test_prony_takes_any_number_of_terms(terms):
    tau = list(np.geomspace(1e-4, 0.1, terms))
    ji = [-5e-7] * terms
    cfg = fs.load_config().replace(**{"samples.pdms.Ji": ji, "samples.pdms.tau_i": tau})
    mat = site_material(cfg, "pdms")
    assert mat.Ji.size == terms
    p = plant_params(cfg, "pdms")
    assert p.prony_a.size == terms


# ---------------------------------------------------------------- anti-alias filter

def test_ai_filter_is_a_4th_order_butterworth_on_every_channel():
    """Tones through the quasi-static plant on sapphire, with and without the filter: the
    ratio is the Butterworth |H| = 1/sqrt(1 + (f/fc)^8) times sinc^2(f/fs), the spectrum of
    the linear interpolation between samples the filter integrates (sub-steps in oscillator
    mode make that factor ~1); the same on both AI channels."""
    fc = 6000.0
    base = seed_ideal().replace(**QUIET, **{"piezo.hysteresis_width": 0.0})
    n = 2**15
    t = np.arange(n) / FS
    f = np.fft.rfftfreq(n, 1 / FS)
    bins = [int(np.argmin(np.abs(f - x))) for x in (1000, 3000, 6000, 9000, 12000)]
    ao = 1.0 + sum(0.3 * np.sin(2 * np.pi * f[i] * t + i) for i in bins)
    plain = fs.simulate(base, ao, site="sapphire")
    filt = fs.simulate(base.replace(**{"daq.ai_filter_hz": fc}), ao, site="sapphire")
    for a, b in ((plain.deflection, filt.deflection), (plain.z_sensor, filt.z_sensor)):
        ratio = np.abs(np.fft.rfft(b)[bins] / np.fft.rfft(a)[bins])
        ff = f[bins]
        expected = np.sinc(ff / FS) ** 2 / np.sqrt(1 + (ff / fc) ** 8)
        np.testing.assert_allclose(ratio, expected, rtol=0.01)
        assert ratio[-1] < 0.06  # really a low-pass



@pytest.mark.parametrize("order", [1, 2, 3, 4, 5, 8])
def test_butterworth_state_space_is_scipys(order):
    """The target's own Butterworth design (no scipy.signal at start-up) against
    scipy.signal.butter + zpk2ss, and against the Butterworth magnitude itself:
    |H(j w)|^2 = 1 / (1 + (w / wc)^(2 n)), so 1 at DC and 1/2 at the cutoff."""
    from firmware_sim.plant.params import butterworth_lowpass_ss

    rng = np.random.default_rng(order)
    for wc in (2 * np.pi * 20e3, *(2 * np.pi * rng.uniform(2e3, 5e4, 5))):
        a, b, c = butterworth_lowpass_ss(order, wc)
        ra, rb, rc, rd = signal.zpk2ss(*signal.butter(order, wc, analog=True, output="zpk"))
        np.testing.assert_allclose(a, ra, rtol=1e-13, atol=1e-13 * np.abs(ra).max())
        np.testing.assert_array_equal(b, rb)
        np.testing.assert_allclose(c, rc, rtol=1e-13)
        assert not rd.any()
        for w in (0.0, 0.3 * wc, wc, 3 * wc):
            h = (c @ np.linalg.solve(1j * w * np.eye(order) - a, b))[0, 0]
            assert abs(h) ** 2 == pytest.approx(1 / (1 + (w / wc) ** (2 * order)), rel=1e-9)
    with pytest.raises(ValueError):
        butterworth_lowpass_ss(0, 1.0)

# ---------------------------------------------------------------- configuration

NEW_KEYS = ["cantilever.dynamics", "cantilever.tip_shape", "cantilever.tip_half_angle_deg",
            "piezo.actuates", "daq.ai_filter_hz", "samples.pdms.model", "samples.pdms.Jg",
            "samples.pdms.Je", "samples.pdms.tau", "samples.pdms.beta",
            "samples.pdms.adhesion_force", "samples.sapphire.adhesion_force"]


def test_new_keys_are_printed_with_units_and_checked():
    cfg = fs.load_config()
    for key in NEW_KEYS:
        assert key in cfg
        table, leaf = key.rsplit(".", 1)
        section = DEFAULT_CONFIG_TEXT.split(f"[{table}]")[1].split("\n[")[0]
        assert any(line.startswith(f"{leaf} = ") and "#" in line
                   for line in section.splitlines()), key
    for key, bad in [("cantilever.dynamics", "massless"), ("cantilever.tip_shape", "pyramid"),
                     ("piezo.actuates", "both"), ("daq.ai_filter_hz", -1.0),
                     ("samples.pdms.model", "maxwell"), ("samples.pdms.beta", 1.5),
                     ("samples.pdms.adhesion_force", -1e-9),
                     ("cantilever.tip_half_angle_deg", 90.0)]:
        with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
            cfg.replace(**{key: bad})
    with pytest.raises(ConfigError, match="Je"):
        cfg.replace(**{"samples.pdms.model": "kww", "samples.pdms.Je": 1e-6})


def test_shipped_configs_load_and_the_default_is_the_realistic_bench():
    from spmdaq.measure.config import load_measure_config

    default = fs.load_config()
    real = fs.load_config(CONFIGS / "realistic.toml")
    for key in real:  # the default emulator is the realistic bench
        assert default[key] == real[key], key
    assert (real["cantilever.dynamics"], real["piezo.actuates"], real["cantilever.tip_shape"],
            real["cantilever.model"], real["contact.model"]) == (
        "oscillator", "tip", "sphero_cone", "beam", "mdr")
    # adhesion by a work of adhesion in the JKR-DMT transition (tests/test_twin_laws.py)
    assert real["samples.pdms.adhesion_force"] == 0.0
    assert real["samples.pdms.work_of_adhesion"] > 0
    measure, _ = load_measure_config(CONFIGS / "seed_ideal.toml")
    seed = seed_ideal()
    assert seed["cantilever.dynamics"] == "quasi_static"
    assert seed["cantilever.tip_shape"] == "paraboloid"
    assert (seed["cantilever.model"], seed["contact.model"]) == ("point_mass", "creep_form")
    assert seed["samples.pdms.adhesion_force"] == 0.0
    assert len(seed["samples.pdms.Ji"]) == 4
    assert measure["analysis"]["cantilever_model"] == "quasi_static"
    assert measure["analysis"]["prony_terms"] == 4


def test_realistic_bench_is_deterministic(realistic):
    ao = 0.5 + 0.02 * np.random.default_rng(1).standard_normal(6000)
    a = fs.simulate(realistic, ao, site="pdms", seed=4)
    b = fs.simulate(realistic, ao, site="pdms", seed=4)
    np.testing.assert_array_equal(a.ai_codes, b.ai_codes)
    np.testing.assert_array_equal(a.z_sensor, b.z_sensor)
    c = fs.simulate(realistic, ao, site="pdms", seed=5)
    assert not np.array_equal(a.ai_codes, c.ai_codes)

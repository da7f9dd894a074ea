"""Physics of the emulated plant, checked against theory (not smoke)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

import firmware_sim as fs
from firmware_sim.plant import kernel as K
from firmware_sim.plant.params import BOLTZMANN, contact_constant, plant_params

FS = 50e3
INVOLS = 85e-9


@pytest.fixture(scope="module")
def config():
    """The seed's idealisation (quasi-static, paraboloid, no adhesion, no AI filter): the
    physics these tests check; the realistic default is checked in test_twin_physics.py."""
    from pathlib import Path

    from spmdaq.measure.config import load_measure_config

    path = Path(fs.__file__).parent / "configs" / "seed_ideal.toml"
    return fs.config.parse_config(load_measure_config(path)[1])


def seed_creep(config, t):
    ji = np.asarray(config["samples.pdms.Ji"])
    tau = np.asarray(config["samples.pdms.tau_i"])
    return config["samples.pdms.J0"] + (ji * np.exp(-np.asarray(t)[..., None] / tau)).sum(-1)


def seed_complex(config, omega):
    ji = np.asarray(config["samples.pdms.Ji"])
    tau = np.asarray(config["samples.pdms.tau_i"])
    jwt = 1j * np.asarray(omega)[..., None] * tau
    return config["samples.pdms.J0"] + (ji * jwt / (1 + jwt)).sum(-1)


def multisine(period, lo, hi, seed=1):
    f = np.fft.rfftfreq(period, 1 / FS)
    spec = np.zeros(f.size, complex)
    band = (f >= lo) & (f <= hi)
    spec[band] = np.exp(2j * np.pi * np.random.default_rng(seed).random(band.sum()))
    x = np.fft.irfft(spec, period)
    return x / x.std()


def test_resonance_from_white_noise_on_sapphire(config):
    rng = np.random.default_rng(3)
    n = 400_000
    b, a = signal.butter(4, 8000, fs=FS)
    drive = 1.0 + 0.02 * signal.lfilter(b, a, rng.standard_normal(n)) / 0.35
    r = fs.simulate(config, drive, site="sapphire")
    assert r.ao_clipped == 0 and r.ai_clipped == 0
    f, pxy = signal.csd(drive[20000:], r.deflection[20000:], fs=FS, nperseg=2**14)
    _, pxx = signal.welch(drive[20000:], fs=FS, nperseg=2**14)
    mag = np.abs(pxy / pxx)
    band = (f > 1000) & (f < 7000)
    f_peak = f[band][np.argmax(mag[band])]
    assert abs(f_peak / config["piezo.resonance_hz"] - 1) < 0.02
    # Static gain of the small-signal transfer (V of deflection per V of drive on sapphire):
    # 50 nm/V / 85 nm/V times the Prandtl-Ishlinskii linear weight w0, since a ~1 nm signal
    # never moves a play operator (radii >= 55 nm); 0.784 x 50/85 = 0.461 at the defaults
    from firmware_sim.plant.params import play_operators

    w0 = play_operators(config["piezo.hysteresis_operators"],
                        config["piezo.gain_nm_per_volt"] * 1e-9 * config["daq.ao_range"],
                        config["piezo.hysteresis_width"])[2]
    static = w0 * config["piezo.gain_nm_per_volt"] / config["cantilever.invols_nm_per_volt"]
    assert np.median(mag[(f > 20) & (f < 300)]) == pytest.approx(static, rel=0.03)


@pytest.mark.parametrize("width", [0.10, 0.15])
def test_full_range_triangle_hysteresis_loop(config, width):
    cfg = config.replace(**{"piezo.hysteresis_width": width})
    period = 25_000  # 2 Hz: quasi-static for a 3.7 kHz scanner
    tri = signal.sawtooth(2 * np.pi * np.arange(3 * period) / period + np.pi / 2, 0.5)
    ao = 9.99 * tri
    r = fs.simulate(cfg, ao, site="sapphire")
    last = slice(2 * period, 3 * period)
    z, u = r.z_piezo[last], ao[last]
    rising = np.gradient(u) > 0
    grid = np.linspace(-9, 9, 181)
    up = np.interp(grid, u[rising][np.argsort(u[rising])], z[rising][np.argsort(u[rising])])
    down = np.interp(grid, u[~rising][np.argsort(u[~rising])], z[~rising][np.argsort(u[~rising])])
    stroke = z.max() - z.min()
    assert np.max(down - up) / stroke == pytest.approx(width, rel=0.05)
    # Full-range gain is the configured gain.
    assert stroke / (2 * 9.99) == pytest.approx(cfg["piezo.gain_nm_per_volt"] * 1e-9, rel=0.02)
    # A small excursion has a relatively narrower loop, as in real piezos.
    small = 1.0 * tri
    rs = fs.simulate(cfg, small, site="sapphire")
    zs = rs.z_piezo[last]
    zs_up = np.interp(0.0, small[last][rising][np.argsort(small[last][rising])],
                      zs[rising][np.argsort(small[last][rising])])
    zs_dn = np.interp(0.0, small[last][~rising][np.argsort(small[last][~rising])],
                      zs[~rising][np.argsort(small[last][~rising])])
    assert 0 < (zs_dn - zs_up) / (zs.max() - zs.min()) < 0.5 * width


def test_hertz_on_sapphire_is_elastic(config):
    ao = np.concatenate([np.linspace(0, 4, 50_000), np.linspace(4, 0.5, 50_000)])
    r = fs.simulate(config, ao, site="sapphire")
    c1 = contact_constant(config["cantilever.tip_radius"], config["samples.sapphire.poisson"])
    e = config["samples.sapphire.youngs_modulus"]
    touching = r.force > 1e-11
    theory = r.indentation[touching] ** 1.5 / (c1 / e)
    np.testing.assert_allclose(r.force[touching], theory, rtol=1e-2)
    # Elastic: loading and unloading meet the same curve (no memory).
    assert touching.sum() > 90_000


def test_long_time_pdms_step_reaches_relaxed_hertz(config):
    ao = np.concatenate([np.linspace(0, 1.5, 500), np.full(100_000, 1.5)])
    r = fs.simulate(config, ao, site="pdms")
    c1 = contact_constant(config["cantilever.tip_radius"], config["samples.pdms.poisson"])
    tail = slice(-5000, None)
    lhs = r.indentation[tail] ** 1.5
    rhs = c1 * config["samples.pdms.J0"] * r.force[tail]
    np.testing.assert_allclose(lhs, rhs, rtol=1e-2)


def test_force_step_on_pdms_follows_creep_compliance(config):
    """Hold the force at P0 by prescribing the surface the continuous theory asks for; the
    plant's contact must answer with P0, i.e. h^1.5 = C1 J(t) P0, within 1 %."""
    p = plant_params(config, "pdms")
    k = config["cantilever.spring_constant"]
    c1 = p.scalars[14]
    p0 = 0.65e-9
    dt = 1 / FS
    t = np.arange(1, 60_001) * dt
    since_step = t - dt / 2  # a step between samples 0 and 1 sits half a sample in
    h_theory = (c1 * seed_creep(config, since_step) * p0) ** (2 / 3)
    surface = np.concatenate([[0.0], p0 / k + h_theory])
    state = np.zeros(K.N_STATE)
    force, h = K.contact_response(surface, k, c1, p.scalars[15], p.prony_a, p.prony_b,
                                  p.prony_c, p.prony_j, np.zeros(p.prony_a.size), state)
    window = (since_step >= 1e-4) & (since_step <= 1.0)
    np.testing.assert_allclose(force[1:][window], p0, rtol=1e-2)
    lhs = h[1:][window] ** 1.5
    rhs = c1 * seed_creep(config, since_step[window]) * force[1:][window]
    np.testing.assert_allclose(lhs, rhs, rtol=1e-2)
    assert h[1:][window][-1] > 1.5 * h[1:][window][0]  # it really creeps


def test_plant_obeys_lee_radok_for_its_own_force_history(config):
    """Full plant, AO step: h^1.5 equals C1 * integral J(t-s) dP(s), computed here by direct
    quadrature with the continuous J(t), the force taken as the parabola through each sample
    and the two before it (the plant's stated interpolation)."""
    ao = np.concatenate([np.linspace(0, 1.5, 20), np.full(20_000, 1.5)])
    r = fs.simulate(config, ao, site="pdms")
    c1 = contact_constant(config["cantilever.tip_radius"], config["samples.pdms.poisson"])
    dt = 1 / FS
    p = np.concatenate([[0.0, 0.0], r.force])  # P[m + 2] is the force at sample m
    nodes, weights = np.polynomial.legendre.leggauss(8)
    s = 0.5 * (nodes + 1)  # position inside a sample interval, 0..1
    for n in (30, 100, 1000, 5000, 19_999):
        m = np.arange(n + 1)  # interval ending at sample m
        d1 = p[m + 2] - p[m + 1]
        d2 = p[m + 2] - 2 * p[m + 1] + p[m]
        rate = (d1[:, None] + (s[None, :] - 0.5) * d2[:, None]) / dt  # dP/dt in the interval
        t_src = (m[:, None] - 1 + s[None, :]) * dt
        integrand = seed_creep(config, n * dt - t_src) * rate
        expected = c1 * np.sum(integrand * (0.5 * weights) * dt)
        assert r.indentation[n] ** 1.5 == pytest.approx(expected, rel=1e-6)


def test_complex_compliance_measured_the_seed_way(config):
    """Periodic broadband drive on sapphire and on PDMS; indentation is the difference."""
    period, n_periods = 5000, 12
    x = multisine(period, 10, 5000)
    pre = 1.6 * np.linspace(0, 1, 5000)
    ao = np.concatenate([pre, np.tile(1.6 + 0.04 * x, n_periods)])
    rp = fs.simulate(config, ao, site="pdms")
    rs = fs.simulate(config, ao, site="sapphire")
    d_pdms = rp.deflection * INVOLS
    h = rs.deflection * INVOLS - d_pdms
    force = config["cantilever.spring_constant"] * d_pdms
    steady = slice(len(pre) + 2 * period, None)
    assert h[steady].min() > 0 and force[steady].min() > 0
    q = np.fft.rfft((h[steady] ** 1.5).reshape(-1, period), axis=1).mean(0)
    p = np.fft.rfft(force[steady].reshape(-1, period), axis=1).mean(0)
    c1 = contact_constant(config["cantilever.tip_radius"], config["samples.pdms.poisson"])
    f = np.fft.rfftfreq(period, 1 / FS)
    band = (f >= 100) & (f <= 4500)
    measured = q[band] / (c1 * p[band])
    truth = seed_complex(config, 2 * np.pi * f[band])
    assert np.max(np.abs(np.abs(measured) / np.abs(truth) - 1)) < 0.02
    assert np.max(np.abs(np.angle(measured / truth))) < 0.020
    # The material really is rate dependent over this band (compliance falls ~2x).
    assert np.abs(truth[0]) / np.abs(truth[-1]) > 1.5


def test_free_cantilever_thermal_variance_is_kT_over_k(config):
    ao = np.concatenate([np.linspace(0, -2, 500), np.full(500_000, -2.0)])
    r = fs.simulate(config, ao, site="pdms")
    d = r.deflection[10_000:] * INVOLS
    assert r.force[10_000:].max() == 0.0  # really out of contact
    sensor = config["noise.deflection_rms"] ** 2
    kt_k = BOLTZMANN * config["cantilever.temperature"] / config["cantilever.spring_constant"]
    assert (np.var(d) - sensor) / kt_k == pytest.approx(1.0, abs=0.05)
    # Its spectrum peaks at the configured free resonance.
    f, pxx = signal.welch(d, fs=FS, nperseg=4096)
    assert abs(f[np.argmax(pxx)] / config["cantilever.free_resonance_hz"] - 1) < 0.05


def test_quantisation_and_clipping_are_flagged(config):
    r = fs.simulate(config, np.array([0.0, 12.0, -12.0, 0.1]), site="sapphire")
    assert r.ao_clipped == 2
    lsb = 20 / 2**16
    assert np.all(np.abs(r.deflection / lsb - np.round(r.deflection / lsb)) < 1e-9)
    ramp = np.linspace(0, 9.99, 20_000)
    big = fs.simulate(config, ramp, site="sapphire")
    assert big.ai_clipped == 0  # 500 nm / 85 nm/V < 10 V
    tiny = config.replace(**{"cantilever.invols_nm_per_volt": 20.0})
    assert fs.simulate(tiny, ramp, site="sapphire").ai_clipped > 0


def test_latency_is_the_documented_number_of_samples(config):
    ao = np.zeros(200)
    ao[50:] = 1.0
    r = fs.simulate(config.replace(**{"noise.deflection_rms": 0.0,
                                      "noise.drift_rate_rms": 0.0,
                                      "cantilever.temperature": 0.0}), ao, site="sapphire")
    first = np.flatnonzero(r.ai_codes != 0)[0]
    assert first == 50 + config["daq.latency_samples"] == 50 + r.latency_samples


def test_z_sensor_reads_the_piezo_displacement(config):
    ao = np.linspace(0, 3, 20_000)
    r = fs.simulate(config, ao, site="sapphire")
    gain = config["piezo.z_sensor_nm_per_volt"] * 1e-9
    lsb = 20 / 2**16
    tolerance = 5 * config["noise.z_sensor_rms"] + gain * lsb
    assert np.max(np.abs(r.z_sensor * gain - r.z_piezo)) < tolerance


def test_borrowed_views_alias_their_arrays_and_are_not_counted() -> None:
    """plant.borrow: a compiled borrowed view writes into its array (same data, shape and
    strides, also for a strided 2-D view) and adds no reference to it; interpreted, it is the
    array itself."""
    import sys

    from numba import njit

    from firmware_sim.plant.borrow import borrowed

    @njit
    def fill(a, b):
        v, w = borrowed(a), borrowed(b)
        for i in range(v.shape[0]):
            v[i] = 2.0 * i
        for i in range(w.shape[0]):
            for j in range(w.shape[1]):
                w[i, j] = 10.0 * i + j
        return v.shape[0] + w.shape[0] * w.shape[1], w.strides[0]

    a = np.zeros(5)
    base = np.zeros((4, 6))
    b = base[::2, 1::2]  # not contiguous: the strides must carry over
    refs = sys.getrefcount(a), sys.getrefcount(base)
    count, stride = fill(a, b)
    assert count == 5 + 2 * 3 and stride == b.strides[0]
    np.testing.assert_array_equal(a, [0.0, 2.0, 4.0, 6.0, 8.0])
    expected = np.zeros((4, 6))
    expected[::2, 1::2] = [[0.0, 1.0, 2.0], [10.0, 11.0, 12.0]]
    np.testing.assert_array_equal(base, expected)
    assert (sys.getrefcount(a), sys.getrefcount(base)) == refs
    assert borrowed(a) is a


@pytest.mark.parametrize("overrides", [{}, {"cantilever.integrator": "exact"},
                                       {"contact.model": "creep_form"}])
def test_every_site_calls_the_kernel_with_one_signature(overrides) -> None:
    """The kernel is compiled once per argument signature (dtype, ndim and layout of every
    array): a Fortran-ordered table on one site only (PDMS's MDR state conversion, a LAPACK
    inverse) compiled it a second time in the middle of a measurement, ~1 min on a fresh
    install, inside a stage move the host times out after 60 s. Every site's tables have
    the same numba types."""
    import numba

    from firmware_sim.config import sample_names
    from firmware_sim.sites import is_pattern

    config = fs.load_config().replace(**overrides)
    sites = [s for s in sample_names(config) if not is_pattern(config, s)]
    assert {"pdms", "sapphire", "step_standard", "ref_elastomer"} <= set(sites)
    types = {}
    for site in sites:
        p = plant_params(config, site)
        types[site] = {name: numba.typeof(v) for name, v in vars(p).items()
                       if isinstance(v, np.ndarray)}
        assert all(v.flags.c_contiguous for v in vars(p).values() if isinstance(v, np.ndarray))
    first = types[sites[0]]
    for site in sites[1:]:
        assert types[site] == first, {k: (first[k], t) for k, t in types[site].items()
                                      if first[k] != t}

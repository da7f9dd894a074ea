"""spmdaq.contact: Sneddon's geometry functions, the KWW material, and a conformance test over
every registered tip shape x material model through the Lee-Radok estimator."""

import numpy as np
import pytest
import scipy.integrate
import scipy.signal
from conftest import ISSUE10

from spmdaq.analysis.lee_radok import estimate_complex_compliance_periodic
from spmdaq.contact import MATERIALS, TIP_SHAPES, geometry_function, material, pull_off_force
from spmdaq.contact.geometry import sphere_contact_radius
from spmdaq.contact.materials import kww_creep, kww_series

R = 57e-9


def test_sphere_matches_sneddon_parametric_law():
    # Sneddon (1965): h = (a/2) ln((R+a)/(R-a)), f = ((a^2+R^2)/2) ln((R+a)/(R-a)) - aR,
    # evaluated here directly in a, then looked up by h
    a = np.array([0.01, 0.1, 0.3, 0.5, 0.7, 0.9]) * R
    lg = np.log((R + a) / (R - a))
    h = a / 2 * lg
    f = (a**2 + R**2) / 2 * lg - a * R
    g = geometry_function("sphere", tip_radius=R)
    np.testing.assert_allclose(sphere_contact_radius(h, tip_radius=R), a, rtol=1e-9)
    np.testing.assert_allclose(g(h), f, rtol=1e-9)
    # a = R/2 by hand: h = (R/4) ln 3, f = R^2 (0.625 ln 3 - 0.5) = 0.186633 R^2
    assert g(np.array([R / 4 * np.log(3.0)]))[0] == pytest.approx(0.1866325 * R**2, rel=1e-6)


def test_sphere_tends_to_hertz_and_is_softer_deep():
    g_s = geometry_function("sphere", tip_radius=R)
    g_p = geometry_function("paraboloid", tip_radius=R)
    h = np.array([1e-12, 1e-11])
    np.testing.assert_allclose(g_s(h), 4 * np.sqrt(R) / 3 * h**1.5, rtol=1e-4)
    assert g_s(np.array([30e-9]))[0] < 0.97 * g_p(np.array([30e-9]))[0]


def test_cone_matches_sneddon():
    # P = 2 E tan(alpha) h^2 / (pi (1 - nu^2)); alpha = 35 deg, h = 20 nm, E = 1 MPa, nu = 0.5
    g = geometry_function("cone", tip_half_angle_deg=35.0)
    p = 1e6 / (1 - 0.25) * g(np.array([20e-9]))[0]
    assert p == pytest.approx(2 * 1e6 * np.tan(np.radians(35)) * 400e-18 / (np.pi * 0.75),
                              rel=1e-12)
    assert p == pytest.approx(2.3773e-10, rel=1e-4)  # by hand


@pytest.mark.parametrize("tau,beta", [(5e-3, 0.5), (1e-3, 0.3), (2e-2, 0.8), (1e-4, 1.0)])
def test_kww_realisation_within_0p1_percent(tau, beta):
    p = dict(Jg=1.62e-6, Je=9.11e-6, tau=tau, beta=beta)
    t = np.geomspace(1e-5, 100, 3000)
    err = kww_series(**p).creep_compliance(t) / kww_creep(t, **p) - 1
    assert np.abs(err).max() < 1e-3


def test_kww_table_holds_the_nnls_realisations(monkeypatch):
    """The shipped table (spmdaq/contact/kww_realisations.npz, tools/kww_table.py) covers the
    KWW fit's beta grid and holds what the NNLS gives (seeded sample of its betas, to 1e-12);
    a grid beta is served from it without a solve, an off-grid one is solved. (The
    realisations' accuracy against exp(-u^beta) itself: test_kww_realisation_within_0p1_percent.)"""
    from spmdaq.contact import materials as M

    table = M._kww_table()
    assert sorted(table) == list(range(M.KWW_TABLE_STEP, 1_000_001, M.KWW_TABLE_STEP))
    for key in np.random.default_rng(25).choice(sorted(table), 5, replace=False):
        np.testing.assert_allclose(table[int(key)], M._kww_nnls(int(key)), rtol=0, atol=1e-12)
    M._kww_weights.cache_clear()
    solved = []
    real = M._kww_nnls
    monkeypatch.setattr(M, "_kww_nnls", lambda key: solved.append(key) or real(key))
    s, w = M.kww_realisation(0.4)
    assert solved == [] and w.sum() == pytest.approx(1.0, abs=1e-6) and np.all(w > 0)
    M.kww_realisation(0.4567)
    assert solved == [456700]
    M._kww_weights.cache_clear()


def test_kww_complex_compliance_against_fourier_integral():
    # J*(w) = J(0) + integral_0^inf J'(t) exp(-j w t) dt, by adaptive quadrature (QAWO/QAWF)
    jg, je, tau, beta = 1.62e-6, 9.11e-6, 5e-3, 0.5
    m = material("kww")

    def dj(t):
        u = t / tau
        return (je - jg) * beta / tau * u ** (beta - 1) * np.exp(-(u**beta))

    for f in (3.0, 60.0, 900.0):
        w = 2 * np.pi * f
        cut = 2 * np.pi / w * 50
        re = sum(scipy.integrate.quad(dj, lo, hi, weight="cos", wvar=w, limit=400)[0]
                 for lo, hi in ((0, cut * 1e-6), (cut * 1e-6, cut)))
        im = sum(scipy.integrate.quad(dj, lo, hi, weight="sin", wvar=w, limit=400)[0]
                 for lo, hi in ((0, cut * 1e-6), (cut * 1e-6, cut)))
        re += scipy.integrate.quad(dj, cut, np.inf, weight="cos", wvar=w)[0]
        im += scipy.integrate.quad(dj, cut, np.inf, weight="sin", wvar=w)[0]
        ref = jg + re - 1j * im
        got = m.complex(np.array([w]), Jg=jg, Je=je, tau=tau, beta=beta)[0]
        assert abs(got / ref - 1) < 2e-3, (f, got, ref)


def test_pull_off_force_is_the_dip_below_the_free_baseline():
    rng = np.random.default_rng(1)
    k, f_ad = 0.065, 0.5e-9
    d = np.concatenate([np.linspace(10e-9, -f_ad / k, 400), np.zeros(400)])
    d += rng.normal(0, 0.05e-9, d.size)
    assert pull_off_force(d, k) == pytest.approx(f_ad, rel=0.05)
    assert pull_off_force(np.concatenate([np.linspace(10e-9, 0, 400), np.zeros(400)])
                          + rng.normal(0, 0.05e-9, 800), k) < 0.05e-9


MATERIAL_PARAMS = {
    "prony": dict(J0=9.11e-6, Ji=[-2.08e-6, -1.53e-6, -1.51e-6, -2.37e-6],
                  tau_i=[25.28e-3, 2.90e-3, 0.47e-3, 0.05e-3]),
    "kww": dict(Jg=1.62e-6, Je=9.11e-6, tau=3e-3, beta=0.5),
}
TIP_PARAMS = {"paraboloid": dict(tip_radius=R), "sphere": dict(tip_radius=R),
              "cone": dict(tip_half_angle_deg=35.0),
              # Bilodeau's pyramids (angle to the face): f about the 35 deg cone's or stiffer,
              # so the small-signal linearisation error stays as small
              "pyramid3": dict(tip_half_angle_deg=30.0),
              "pyramid4": dict(tip_half_angle_deg=35.0),
              "sphero_cone": dict(tip_radius=R, tip_half_angle_deg=20.0)}


def _periodic_indentation(series, geom, force, fs, h0):
    """h(t) of the creep-form law f(h) = (1 - nu^2) int J(t-s) dP(s), by the exact recursion
    of each Prony state for a piecewise-linear load, over a periodic steady state; then
    f^-1 by bisection on a fine table. Independent of the FFT estimator."""
    nu = 0.5
    dp = np.diff(force, prepend=force[-1])
    dt = 1.0 / fs
    q = series.J0 * (force - force.mean())
    for ji, tau in zip(series.Ji, series.tau_i, strict=True):
        a = np.exp(-dt / tau)
        b = tau / dt * (1 - a)  # exact for a load ramp over the step
        xs, zf = scipy.signal.lfilter([b], [1.0, -a], dp, zi=[0.0])
        xs, _ = scipy.signal.lfilter([b], [1.0, -a], dp, zi=zf)  # periodic steady state
        q = q + ji * (xs - xs.mean())
    target = geom(np.array([h0]))[0] + (1 - nu**2) * q
    table_h = np.linspace(0.0, 3 * h0, 400001)
    table_f = geom(table_h)
    return np.interp(target, table_f, table_h)


@pytest.mark.parametrize("tip", sorted(TIP_SHAPES))
@pytest.mark.parametrize("kind", sorted(MATERIALS))
def test_conformance_tip_x_material(tip, kind):
    """Every registered tip x material: the spec's J*(w) limits match J(0) and J(inf), its
    Prony realisation matches its J(t), and J*(w) comes back through the estimator from a
    time-domain simulation of the creep-form contact law with that tip."""
    m = material(kind)
    p = MATERIAL_PARAMS[kind]
    series = m.series(**p)
    t = np.geomspace(1e-5, 100, 500)
    np.testing.assert_allclose(series.creep_compliance(t), m.creep(t, **p), rtol=1e-3)
    assert m.complex(np.array([1e-6]), **p)[0].real == pytest.approx(
        m.creep(np.array([1e4]), **p)[0], rel=1e-3)
    assert m.complex(np.array([1e12]), **p)[0].real == pytest.approx(
        m.creep(np.array([0.0]), **p)[0], rel=1e-3)
    geom = geometry_function(tip, **TIP_PARAMS[tip])
    fs, period = 200e3, 40000  # 0.2 s periods, fine steps: the ramp-invariant steps are exact
    rng = np.random.default_rng(7)
    spec = np.zeros(period // 2 + 1, complex)
    band = slice(1, 1001)  # 5 Hz .. 5 kHz
    spec[band] = np.exp(2j * np.pi * rng.random(1000))
    force = 1e-9 + 0.02e-9 * np.fft.irfft(spec, period) / np.fft.irfft(spec, period).std()
    force = np.tile(force, 2)
    h = _periodic_indentation(series, geom, force, fs, 20e-9)
    est = estimate_complex_compliance_periodic(force, h, fs, period, 1.0, 0.5,
                                               band=(5.0, 4000.0), geometry=geom)
    truth = m.complex(2 * np.pi * est.freq_hz, **p)
    # small-signal linearisation of f(h) about the mean: second-order error ~ (dh/h)^2
    assert np.median(np.abs(est.J / truth - 1)) < 0.01
    assert np.abs(est.J / truth - 1).max() < 0.03


@pytest.mark.parametrize("dwell, late_nm", [(0.0, (5.0, 15.0)), (0.2, (-1.0, 1.0))])
def test_force_curve_dwell_lets_the_viscoelastic_surface_recover(dwell, late_nm):
    """k 0.2 N/m, 35 deg cone, ~150 nm deep in the seed's PDMS (realistic bench): after the
    pull-off the surface recovers with the material's retardation times, so an extension
    that starts at once touches a still-depressed surface ~8 nm late (the analysis then
    under-reads the static indentation, ~10 % in J(t)); a dwell at the retracted end lets it
    recover. Truth: the undisturbed surface is where the tip touches at 0 V (simulate)."""
    from pathlib import Path

    import firmware_sim as fs
    from spmdaq.calibration import extension_start, force_curve_waveform, snap_in_contact

    cfg = fs.load_config(Path(fs.__file__).parent / "configs" / "realistic.toml").replace(
        **{**ISSUE10, "cantilever.spring_constant": 0.2, "cantilever.free_resonance_hz": 15e3,
           "cantilever.quality_factor": 30.0, "cantilever.tip_shape": "cone",
           "cantilever.tip_half_angle_deg": 35.0})
    ao = force_curve_waveform(50e3, retract_volts=4.0, duration=0.4, overshoot_volts=1.0,
                              dwell=dwell)
    pre = np.concatenate([np.linspace(0, 3.7, 10_000), np.full(20_000, 3.7)])
    r = fs.simulate(cfg, np.concatenate([pre, 3.7 + ao]), site="pdms")
    a, b = pre.size + extension_start(ao), pre.size + int(np.argmax(ao))
    z = np.asarray(r.z_piezo[a:b])
    d = np.asarray(r.deflection[a:b]) * cfg["cantilever.invols_nm_per_volt"] * 1e-9
    assert r.indentation[pre.size - 1] > 120e-9  # deep, as under a 10 nm setpoint
    touch = z[int(np.argmax(r.indentation[a:b] > 0))]
    got = snap_in_contact(z, d, cfg["samples.pdms.adhesion_force"] / 0.2)
    assert got is not None and abs(got[0] - touch) < 0.5e-9
    assert late_nm[0] < got[0] * 1e9 < late_nm[1]


SNAP_CASES = {  # (emulator overrides, AO volts of the load): adhesive curves whose lever
    # bounces after the touch (contact on part of each cycle over several nm of z)
    "sphere": ({}, 1.7),
    "high_q": ({"cantilever.quality_factor": 100.0}, 1.7),
    "sticky": ({"samples.pdms.adhesion_force": 0.5e-9}, 1.7),
    "weak_adhesion": ({"samples.pdms.adhesion_force": 0.05e-9}, 1.7),
    "sample_scanner_low_q": ({"piezo.actuates": "sample", "cantilever.quality_factor": 5.0,
                              "cantilever.free_resonance_hz": 7000.0}, 1.7),
}


@pytest.mark.parametrize("case, seed", [("sphere", 0)] + [(c, 1) for c in sorted(SNAP_CASES)])
def test_snap_in_finds_the_first_touch_of_a_bouncing_lever(case, seed):
    """Realistic bench (oscillator lever, DMT adhesion, seed PDMS), the default 0.2 s dwell:
    after the snap-in the lever bounces (mean deflection only 0.1-0.3 of F_ad/k) for 5-15 nm
    of z before it settles; a quarter-of-the-drop threshold on a moving average put the
    contact there, 7-14 nm late. Truth, independent of the detector: the undisturbed surface
    meets the free tip where the true piezo z crosses 0 (simulate's set-up). The pull-off
    force from the retract is the configured adhesion."""
    from pathlib import Path

    import firmware_sim as fs
    from spmdaq.calibration import extension_start, force_curve_waveform, snap_in_contact

    over, vload = SNAP_CASES[case]
    cfg = fs.load_config(Path(fs.__file__).parent / "configs" / "realistic.toml").replace(
        **{**ISSUE10, **over})
    ao = force_curve_waveform(50e3, retract_volts=4.0, duration=0.4, overshoot_volts=1.0,
                              dwell=0.2)
    pre = np.concatenate([np.linspace(0, vload, 2500), np.full(100, vload)])
    r = fs.simulate(cfg, np.concatenate([pre, vload + ao]), site="pdms", seed=seed)
    a = pre.size + extension_start(ao, latency_samples=r.latency_samples)
    b = pre.size + int(np.argmax(ao)) + r.latency_samples
    z = np.asarray(r.z_sensor) * cfg["piezo.z_sensor_nm_per_volt"] * 1e-9
    d = np.asarray(r.deflection) * cfg["cantilever.invols_nm_per_volt"] * 1e-9
    k, f_ad = cfg["cantilever.spring_constant"], cfg["samples.pdms.adhesion_force"]
    pull = pull_off_force(d[pre.size:a], k)
    assert pull == pytest.approx(f_ad, rel=0.15)
    truth = z[a + int(np.argmax(np.asarray(r.z_piezo[a:b]) > 0))]
    got = snap_in_contact(z[a:b], d[a:b], pull / k)
    assert got is not None
    # the thermally moving tip touches early, when an excursion of its 0.25 nm rms reaches the
    # surface (2-3 sigma for a narrow-band Q 100 lever): a bound of 4 sigma
    assert abs(got[0] - truth) < 1.0e-9, (got[0] - truth)
    assert abs(got[0] - truth) < 4 * got[1] and got[1] < 1.5e-9


@pytest.mark.parametrize("over, vload, free", [
    ({}, 1.7, True),
    # k 0.2 N/m on a 30 nm sphere, ~270 nm deep under its 2 nN setpoint: a 4 V retract
    # never frees the tip (the plan then retracts further)
    ({"cantilever.spring_constant": 0.2, "cantilever.tip_radius": 30e-9}, 5.3, False)])
def test_a_force_curve_that_never_frees_the_tip_is_told(over, vload, free):
    from pathlib import Path

    import firmware_sim as fs
    from spmdaq.calibration import extension_start, force_curve_waveform
    from spmdaq.plans.broadband import ForceCurve, _has_free_baseline

    cfg = fs.load_config(Path(fs.__file__).parent / "configs" / "realistic.toml").replace(
        **{**ISSUE10, **over})
    ao = force_curve_waveform(50e3, retract_volts=4.0, duration=0.4, overshoot_volts=1.0)
    pre = np.concatenate([np.linspace(0, vload, 2500), np.full(100, vload)])
    r = fs.simulate(cfg, np.concatenate([pre, vload + ao]), site="pdms")
    z = np.asarray(r.z_sensor[pre.size:]) * cfg["piezo.z_sensor_nm_per_volt"] * 1e-9
    a = extension_start(ao, latency_samples=r.latency_samples)
    curve = ForceCurve("pdms", ao, z, np.asarray(r.deflection[pre.size:]), a,
                       int(np.argmax(ao)) + r.latency_samples)
    # truth: the tip is out of contact at the start of the extension or not
    assert (r.indentation[pre.size + a] == 0.0) == free
    assert _has_free_baseline(curve) == free


# --- sphero-cone (Briscoe et al.) against Sneddon's general punch integrals, by quadrature ---

def _sneddon_profile_law(a, r, alpha_deg):
    """Sneddon (1965) for an axisymmetric punch of profile slope phi'(x) = x/R (x < b) and
    cot(alpha) beyond b = R cos(alpha): h = a int_0^a phi'(x) / sqrt(a^2 - x^2) dx,
    f = P (1 - nu^2) / E = 2 int_0^a x^2 phi'(x) / sqrt(a^2 - x^2) dx (adaptive quadrature
    with the algebraic end weight)."""
    al = np.radians(alpha_deg)
    b = r * np.cos(al)

    def slope(x):
        return x / r if x < b else 1.0 / np.tan(al)

    pts = [b] if b < a else None
    # int_0^a g(x) (a - x)^-1/2 dx with g = phi'(x) / sqrt(a + x), split at the kink b
    def integral(g):
        edges = [0.0] + ([b] if pts else []) + [a]
        total = 0.0
        for lo, hi in zip(edges[:-1], edges[1:], strict=True):
            if hi < a:
                total += scipy.integrate.quad(lambda x: g(x) / np.sqrt(a - x), lo, hi,
                                              epsabs=0, epsrel=1e-12, limit=200)[0]
            else:
                total += scipy.integrate.quad(g, lo, hi, weight="alg", wvar=(0.0, -0.5),
                                              epsabs=0, epsrel=1e-12, limit=200)[0]
        return total

    h = a * integral(lambda x: slope(x) / np.sqrt(a + x))
    f = 2 * integral(lambda x: x * x * slope(x) / np.sqrt(a + x))
    return h, f


@pytest.mark.parametrize("alpha", [15.0, 20.0, 35.0])
@pytest.mark.parametrize("a_over_b", [0.3, 0.8, 1.05, 1.5, 3.0, 10.0])
def test_sphero_cone_matches_sneddon_integrals(alpha, a_over_b):
    from spmdaq.contact.geometry import sphero_cone_contact_radius

    b = R * np.cos(np.radians(alpha))
    a = a_over_b * b
    h, f = _sneddon_profile_law(a, R, alpha)
    g = geometry_function("sphero_cone", tip_radius=R, tip_half_angle_deg=alpha)
    assert g(np.array([h]))[0] == pytest.approx(f, rel=1e-8)
    a_got = sphero_cone_contact_radius(np.array([h]), tip_radius=R, tip_half_angle_deg=alpha)
    assert a_got[0] == pytest.approx(a, rel=1e-8)


def test_sphero_cone_limits_and_transition_depth():
    g = geometry_function("sphero_cone", tip_radius=R, tip_half_angle_deg=20.0)
    hb = R * np.cos(np.radians(20.0)) ** 2  # a = b: h_b = b^2 / R
    h = np.array([0.2, 0.999]) * hb
    np.testing.assert_allclose(g(h), 4 * np.sqrt(R) / 3 * h**1.5, rtol=1e-12)  # Hertz cap
    deep = np.array([1e-3])  # 1 mm >> R: the cone's 2 tan(alpha) h^2 / pi
    assert g(deep)[0] == pytest.approx(2 * np.tan(np.radians(20.0)) * 1e-6 / np.pi, rel=1e-3)
    # Sneddon: dP/dh = 2 E* a for any axisymmetric punch -> f'(h) = 2 a, on both sides
    from spmdaq.contact.geometry import sphero_cone_contact_radius

    for x in (0.5 * hb, 1.5 * hb, 4 * hb):
        d = 1e-6 * x
        slope = (g(np.array([x + d]))[0] - g(np.array([x - d]))[0]) / (2 * d)
        a = sphero_cone_contact_radius(np.array([x]), tip_radius=R, tip_half_angle_deg=20.0)
        assert slope == pytest.approx(2 * a[0], rel=1e-6)


def test_geometry_log_slopes_against_closed_forms():
    from spmdaq.contact.geometry import geometry_log_slopes

    p = geometry_log_slopes("paraboloid", 76e-9, tip_radius=R)
    assert (p["h"], p["h2"], p["tip_radius"]) == pytest.approx((1.5, 0.5, 0.5), rel=1e-6)
    c = geometry_log_slopes("cone", 76e-9, tip_half_angle_deg=35.0)
    al = np.radians(35.0)  # f' = 4 tan(alpha) h / pi: d ln f' / d ln alpha = alpha/(sin cos)
    assert c["tip_half_angle_deg"] == pytest.approx(al / (np.sin(al) * np.cos(al)), rel=1e-6)
    assert c["h"] == pytest.approx(2.0, rel=1e-6)


# --- JKR-DMT transition ---

def test_pull_off_coefficient_limits_and_tabor():
    from spmdaq.contact.adhesion import pull_off_coefficient, tabor_parameter, work_of_adhesion

    assert pull_off_coefficient(1e-4) == pytest.approx(2.0, rel=0.005)  # DMT: 2 pi R w
    assert pull_off_coefficient(1e3) == pytest.approx(1.5, rel=0.005)  # JKR: 1.5 pi R w
    # Maugis (1992), Fig. 5 / Johnson & Greenwood (1997): chi(1) ~ 1.60, monotone between
    chis = [pull_off_coefficient(x) for x in (0.01, 0.1, 0.5, 1.0, 2.0, 5.0)]
    assert np.all(np.diff(chis) < 0) and chis[3] == pytest.approx(1.60, abs=0.01)
    # Tabor by hand: R = 57 nm, w = 0.05 J/m^2, E* = 1 GPa, z0 = 0.3 nm -> mu = 5.2778^(1/3)
    assert tabor_parameter(57e-9, 0.05, 1e9) == pytest.approx(
        (57e-9 * 0.05**2 / (1e18 * 0.027e-27)) ** (1 / 3), rel=1e-12)
    assert tabor_parameter(57e-9, 0.05, 1e9) == pytest.approx(1.7411, rel=1e-4)
    # a very stiff sample is DMT: w = F / (2 pi R); a very soft one JKR: w = F / (1.5 pi R)
    w, lam = work_of_adhesion(1e-9, 57e-9, 1e13)
    assert lam < 0.01 and w == pytest.approx(1e-9 / (2 * np.pi * 57e-9), rel=0.02)
    w, lam = work_of_adhesion(1e-9, 57e-9, 1e3)
    assert lam > 100 and w == pytest.approx(1e-9 / (1.5 * np.pi * 57e-9), rel=0.02)


def test_pull_off_table_holds_the_minimisation_to_its_stated_accuracy():
    """chi(lambda) read from the shipped table (cubic Hermite in log10 lambda) against the
    minimisation of Maugis-Dugdale's load at lambdas between its nodes (3e-10 where the load
    is not flat to rounding, 2e-9 at the DMT end), and the table's nodes against the
    minimisation made again (tools/pull_off_table.py)."""
    from spmdaq.contact import adhesion as A

    rng = np.random.default_rng(3)
    x = rng.uniform(*A.PULL_OFF_RANGE, 400)
    got = A.pull_off_coefficients(10.0**x)
    want = np.array([A._pull_off_exact(10.0**v) for v in x])
    steep = x >= -4.0
    assert np.max(np.abs(got - want)[steep]) < 3e-10
    assert np.max(np.abs(got - want)) < 2e-9
    # between the nodes, not on them (where the interpolation is the node's value)
    nodes = A.pull_off_grid()
    assert np.min(np.abs(x[:, None] - nodes[None, :])) > 1e-6
    with np.load(A.PULL_OFF_TABLE) as z:
        stored, slope = z["chi"], z["dchi_dlog10"]
    for k in (0, 150, 420, 560, 700, nodes.size - 1):
        assert stored[k] == pytest.approx(A._pull_off_exact(10.0 ** nodes[k]), abs=1e-14)
    # the slope: chi falls from DMT to JKR, steepest at lambda ~ 1 (Maugis 1992, Fig. 5)
    assert np.all(slope <= 1e-9) and -0.5 < float(slope.min()) < -0.1
    assert abs(float(nodes[np.argmin(slope)])) < 0.5
    with pytest.raises(ValueError, match="finite"):
        A.pull_off_coefficients([0.5, float("nan")])
    with pytest.raises(ValueError, match=">= 0"):
        A.pull_off_coefficient(-1.0)


def test_jkr_law_pull_off_and_stiffness_against_the_parametric_solution():
    from spmdaq.contact.adhesion import (
        jkr_contact_radius,
        jkr_indentation,
        jkr_stiffness_ratio,
    )

    r, w, e = 57e-9, 7e-4, 2e5
    kk = 4 * e / 3
    # JKR parametric law, written here in a: P(a) = K a^3 / R - sqrt(6 pi w K a^3)
    a = np.linspace(40e-9, 150e-9, 12)
    p = kk * a**3 / r - np.sqrt(6 * np.pi * w * kk * a**3)
    np.testing.assert_allclose(jkr_contact_radius(p, tip_radius=r, work_of_adhesion=w,
                                                  contact_modulus=e), a, rtol=1e-9)
    # load-controlled pull-off: the minimum of P(a) is -1.5 pi w R
    aa = np.geomspace(1e-9, 300e-9, 200001)
    pp = kk * aa**3 / r - np.sqrt(6 * np.pi * w * kk * aa**3)
    assert pp.min() == pytest.approx(-1.5 * np.pi * w * r, rel=1e-6)
    # the small-signal slope by finite differences of the parametric (h(a), P(a)) pair
    h = jkr_indentation(a, tip_radius=r, work_of_adhesion=w, contact_modulus=e)
    i = 6
    slope_fd = np.gradient(p, h)[i]
    aa = a[i] * (1 + np.array([-1e-6, 1e-6]))
    pa = kk * aa**3 / r - np.sqrt(6 * np.pi * w * kk * aa**3)
    ha = jkr_indentation(aa, tip_radius=r, work_of_adhesion=w, contact_modulus=e)
    slope = (pa[1] - pa[0]) / (ha[1] - ha[0])
    assert slope == pytest.approx(slope_fd, rel=0.02)
    ratio, a_got = jkr_stiffness_ratio(h[i], tip_radius=r, work_of_adhesion=w, contact_modulus=e)
    assert a_got == pytest.approx(a[i], rel=1e-6)
    assert ratio == pytest.approx(slope / (2 * e * np.sqrt(r * h[i])), rel=1e-4)
    assert jkr_stiffness_ratio(h[i], tip_radius=r, work_of_adhesion=0.0,
                               contact_modulus=e)[0] == 1.0


def test_maugis_dugdale_tends_to_jkr_and_dmt_laws():
    from spmdaq.contact.adhesion import maugis_dugdale

    # Maugis' units: JKR is P_ = A^3 - sqrt(6 A^3), delta_ = A^2 - (2/3) sqrt(6 A);
    # DMT (small lambda, contact part only) P_ = A^3 - 2, delta_ = A^2
    u = np.geomspace(2e-5, 1.2e-4, 50)
    a, p, d = maugis_dugdale(1e4, u)
    keep = (a > 1.0) & (a < 5.0)
    assert keep.sum() > 5
    np.testing.assert_allclose(p[keep], a[keep] ** 3 - np.sqrt(6 * a[keep] ** 3), rtol=2e-3,
                               atol=2e-3)
    np.testing.assert_allclose(d[keep], a[keep] ** 2 - 2 / 3 * np.sqrt(6 * a[keep]),
                               rtol=2e-3, atol=2e-3)
    u = np.geomspace(5.0, 40.0, 50)
    a, p, d = maugis_dugdale(1e-3, u)
    keep = (a > 1.0) & (a < 5.0)
    assert keep.sum() > 20
    np.testing.assert_allclose(p[keep], a[keep] ** 3 - 2.0, rtol=5e-3, atol=5e-3)


@pytest.mark.parametrize("alpha, radius", [(33.16, 48.74e-9), (20.0, 57e-9), (38.0, 62e-9)])
def test_sphero_cone_contact_radius_solves_briscoe_depth_everywhere(alpha, radius):
    """On a dense grid of depths past the transition the contact radius satisfies Briscoe's
    h(a), written out here, to 1e-11 and grows with h (a solver that stops early leaves
    ~1 % jitter in a, which finite-difference sensitivities of f' blow up)."""
    from spmdaq.contact.geometry import sphero_cone_contact_radius

    b = radius * np.cos(np.radians(alpha))
    h = np.linspace(1.001 * b * b / radius, 5 * radius, 20001)
    a = sphero_cone_contact_radius(h, tip_radius=radius, tip_half_angle_deg=alpha)
    depth = (a / np.tan(np.radians(alpha)) * (np.pi / 2 - np.arcsin(b / a))
             - a / radius * (np.sqrt(a * a - b * b) - a))
    assert np.max(np.abs(depth / h - 1)) < 1e-11
    assert np.all(np.diff(a) > 0)


@pytest.mark.parametrize("alpha, radius, top", [(85.0, 10e-9, 5e-6), (60.0, 67e-9, 5e-6),
                                                (5.0, 100e-9, 4e-7), (35.0, 57e-9, 4e-7)])
def test_sphero_cone_contact_radius_is_exact_to_rounding_on_blunt_and_sharp_tips(
        alpha, radius, top):
    """The contact radius against Briscoe's h(a) evaluated in extended precision (long
    double, a - sqrt(a^2 - b^2) written as b^2 / (a + sqrt(a^2 - b^2))): the error of a,
    residual / (a dh/da), is at rounding (< 5e-15) also for a blunt 85 degree cone, where h(a)
    in double precision cancels, and for a 5 degree one (the previous solver, which stopped
    at a 1e-14 step and cancelled: 1e-14, and 3e-12 at 85 degrees)."""
    from spmdaq.contact.geometry import sphero_cone_contact_radius

    ld = np.longdouble
    h = np.linspace(0.0, top, 4001)
    a = sphero_cone_contact_radius(h, tip_radius=radius, tip_half_angle_deg=alpha)
    al = np.deg2rad(ld(alpha))
    b, cot, r = ld(radius) * np.cos(al), 1 / np.tan(al), ld(radius)
    deep = h > float(b * b / r) * (1 + 1e-9)
    x, a_l = h[deep].astype(ld), a[deep].astype(ld)
    s = np.sqrt(a_l * a_l - b * b)
    depth = a_l * cot * np.arctan2(s, b) + a_l * b * b / ((a_l + s) * r)
    dh_da = (s * cot * np.arctan2(s, b) + b * cot) / s - (b * b / (a_l + s)) ** 2 / (s * r)
    assert deep.sum() > 1000
    assert float(np.max(np.abs((depth - x) / (dh_da * a_l)))) < 5e-15

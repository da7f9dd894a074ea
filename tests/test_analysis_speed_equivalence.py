"""The fast analysis (issue 25) against stored values of the analysis before it.

A 115 MB default-bench record cannot be committed, so the reference record is made here,
deterministically and in a fraction of a second: the seed's PDMS (Prony, four terms) under a
sphero-cone tip, a tip-scanning head, a beam lever read by an optical lever, every analysis
feature of the default bench on (beam cantilever model, sphero-cone law, receding-contact
correction, "auto" model choice, calibrated chain with the tip fit's sensitivities).
The sample's force is a periodic broadband load; the indentation is the creep-form response
(exact in the frequency domain for the periodic steady state); the lever's detected
deflection follows from the beam transfer (D = A P + B Z_b with Z_b = x + d, x = h on a tip
scanner); the force curves are a power-law onset and a hard linear one with seeded noise.

tests/data/analysis_reference_case.json holds what the analysis gave on this record BEFORE
the issue-25 changes: it was generated on commit 47fd111 (the pre-change code) by
`python tests/test_analysis_speed_equivalence.py --write` (the same `reference_case()` and
`summary()` below). The fast analysis must reproduce J(t) at several t, the moduli and the
Prony J0 to < 0.1 % relative, and the standard uncertainties to within a few %.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from spmdaq.analysis.cantilever import BEAM_LAMBDA1, beam_transfer
from spmdaq.analysis.point import (
    AnalysisSettings,
    CaptureLayout,
    PointCalibration,
    SiteData,
    analyze_point,
)
from spmdaq.analysis.prony import SEED_PDMS
from spmdaq.analysis.receding import _mdr, equivalent_profile, receding_bias, ting_force
from spmdaq.contact.geometry import TabulatedLaw, geometry_function, sphero_cone_f

DATA = Path(__file__).parent / "data" / "analysis_reference_case.json"
FS, L, COPIES = 50e3, 25000, 3
K, F0, Q = 0.0623, 10.6e3, 21.8
R, ALPHA, NU = 54.7e-9, 35.5, 0.5
P_MEAN, P_RMS = 0.3e-9, 0.08e-9  # N
# /calibration chain attributes as the default bench's calibration writes them
CHAIN = {"source": "calibrated", "z_sensor_certificate_rel_std": 0.005,
         "z_sensor_fit_rel_std": 2.3e-5, "invols_fit_rel_std": 1.5e-4,
         "spring_constant_fit_rel_std": 0.0042, "lever_model_rel_std": 0.02,
         "temperature_rel_std": 0.0034, "tip_radius_fit_rel_std": 6.9e-4,
         "tip_half_angle_fit_rel_std": 0.0047, "tip_reference_modulus_rel_std": 0.02,
         "tip_radius_sens_invols": 12.96, "tip_radius_sens_modulus": -2.0,
         "tip_radius_sens_spring_constant": 2.0, "tip_radius_sens_z_sensor": -13.97,
         "tip_half_angle_sens_invols": 12.89, "tip_half_angle_sens_modulus": -2.34,
         "tip_half_angle_sens_spring_constant": 2.34, "tip_half_angle_sens_z_sensor": -15.47}
T_CHECK = (2.5e-4, 1e-3, 1e-2, 0.1, 1.0)  # s


def _curve(rng, onset, n=2000):
    z = np.linspace(-40e-9, 40e-9, n)
    x = np.clip(z, 0.0, None)
    d = onset(x) + 2e-11 * rng.standard_normal(n)
    return z, d


def reference_case():
    """(sample, reference, layout, calibration, settings) of the module docstring."""
    rng = np.random.default_rng(20251225)
    freq = np.fft.rfftfreq(L, 1 / FS)
    band = (freq >= 4.0) & (freq <= 4500.0)
    spec = np.where(band, rng.standard_normal(freq.size) + 1j * rng.standard_normal(freq.size),
                    0.0)
    p_dyn = np.fft.irfft(spec, L)
    p_dyn *= P_RMS / p_dyn.std()
    p = P_MEAN + p_dyn
    jstar = SEED_PDMS.complex_compliance(2 * np.pi * freq)
    f_h = (1 - NU**2) * (SEED_PDMS.J0 * P_MEAN + np.fft.irfft(jstar * np.fft.rfft(p_dyn), L))
    grid = np.linspace(0.0, 300e-9, 300001)
    h = np.interp(f_h, sphero_cone_f(grid, tip_radius=R, tip_half_angle_deg=ALPHA), grid)
    # the beam lever on a tip scanner: D = A P + B (h + D)
    a, b = beam_transfer(freq, spring_constant=K, resonance_hz=F0, quality_factor=Q)
    dspec = (a * np.fft.rfft(p) + b * np.fft.rfft(h)) / (1 - b)
    d_s = np.fft.irfft(dspec, L)
    d_s += P_MEAN / K - d_s.mean()
    noise = 3e-12
    d_s = np.tile(d_s, COPIES) + noise * rng.standard_normal(COPIES * L)
    d_r = np.tile(h, COPIES) + d_s + noise * rng.standard_normal(COPIES * L)
    z = d_r + 1e-12 * rng.standard_normal(COPIES * L)  # contact points at z = 0
    ao = np.tile(np.linspace(-1.0, 1.0, L), COPIES)
    zs, ds = _curve(rng, lambda x: 0.02 * x**1.5 / np.sqrt(1e-9))
    zr, dr = _curve(rng, lambda x: x)
    sample = SiteData(d_s, z.copy(), ao, zs, ds, (0, zs.size))
    reference = SiteData(d_r, z.copy(), ao, zr, dr, (0, zr.size))
    lay = CaptureLayout(FS, L, COPIES, 0)
    cal = PointCalibration(K, invols=89.9e-9, resonance_hz=F0, quality_factor=Q,
                           spring_constant_rel_std=0.023, invols_rel_std=0.005,
                           resonance_rel_std=1e-4, quality_factor_rel_std=0.0045,
                           thermal=True, chain=tuple(sorted(CHAIN.items())))
    st = AnalysisSettings(band_hz=(4.0, 4500.0), model="auto", tip_shape="sphero_cone",
                          tip_radius=R, tip_half_angle_deg=ALPHA, poisson=NU,
                          cantilever_model="beam", piezo_actuates="tip",
                          tip_radius_uncertainty=0.15, tip_half_angle_uncertainty=0.05,
                          z_sensor_uncertainty=0.01, receding_contact="ting",
                          adhesion_model="auto")
    return sample, reference, lay, cal, st


def summary(res) -> dict:
    """The compared values of a PointResult (SI units)."""
    t = np.asarray(res.creep_t)
    out = {"status": res.status, "model": res.model.kind,
           "prony_terms": int(res.prony.prony.series.Ji.size),
           "creep_t": list(T_CHECK),
           "creep_J": [float(np.interp(np.log(x), np.log(t), res.creep_J)) for x in T_CHECK],
           "creep_J_std": [float(np.interp(np.log(x), np.log(t), res.creep_J_std))
                           for x in T_CHECK],
           "instantaneous": res.instantaneous, "relaxed": res.relaxed,
           "instantaneous_std": res.instantaneous_std, "relaxed_std": res.relaxed_std,
           "prony_J0": float(res.prony.prony.series.J0),
           "prony_J0_std": float(res.prony.prony.J0_std),
           "static_indentation": res.static_indentation, "fit_residual": res.fit_residual,
           "relative_std": {q: b["relative_std"] for q, b in res.uncertainty_budget.items()}}
    return out


def _analyse():
    sample, reference, lay, cal, st = reference_case()
    return analyze_point(sample, reference, layout=lay, calibration=cal, settings=st)


@pytest.fixture(scope="module")
def result():
    return _analyse()


def test_reference_case_matches_the_stored_pre_change_values(result):
    ref = json.loads(DATA.read_text())
    got = summary(result)
    assert got["status"] == "ok"
    assert got["model"] == ref["model"] and got["prony_terms"] == ref["prony_terms"]
    np.testing.assert_allclose(got["creep_J"], ref["creep_J"], rtol=1e-3)
    for key in ("instantaneous", "relaxed", "prony_J0", "static_indentation"):
        assert got[key] == pytest.approx(ref[key], rel=1e-3), key
    # the standard uncertainties: within a few %
    np.testing.assert_allclose(got["creep_J_std"], ref["creep_J_std"], rtol=0.03)
    for key in ("instantaneous_std", "relaxed_std", "prony_J0_std"):
        assert got[key] == pytest.approx(ref[key], rel=0.03), key
    for q, v in ref["relative_std"].items():
        assert got["relative_std"][q] == pytest.approx(v, rel=0.03), q


def test_lever_terms_of_the_budget_agree_with_a_monte_carlo():
    """The resonance and Q terms are the only ones the budget gets from re-estimated spectra
    (one moved spectrum each, mapped through the fit's linear projection): against a Monte
    Carlo that draws (f0, Q) from SeedSequence streams, re-estimates J*(w) with the drawn
    lever, refits the model and reads J(1 ms), on the reference case with a lever known
    to 1 % (f0) and 10 % (Q), where these terms are large enough to see."""
    from dataclasses import replace

    from spmdaq.analysis.bands import log_bands
    from spmdaq.analysis.models import fit_model
    from spmdaq.analysis.point import _Spectrum
    from spmdaq.analysis.prony_fit import coherence_weights
    from spmdaq.analysis.uncertainty import THERMAL_STD_SCATTER

    sample, reference, lay, cal, st = reference_case()
    u_f0, u_q = 0.01, 0.10
    cal = replace(cal, resonance_rel_std=u_f0 / THERMAL_STD_SCATTER,
                  quality_factor_rel_std=u_q / THERMAL_STD_SCATTER)
    res = analyze_point(sample, reference, layout=lay, calibration=cal, settings=st)
    b = res.uncertainty_budget["J_1ms"]
    lin = b["relative_std"] * np.sqrt(b["shares"]["resonance"] + b["shares"]["quality_factor"])
    so = _Spectrum(sample, reference, lay, cal, st, res.contact_sample, res.contact_reference,
                   res.adhesion_force)
    so.receding = so().J / res.J  # the receding-contact correction the result carries
    n = res.prony.prony.series.Ji.size
    streams = np.random.SeedSequence(20251225).spawn(2)
    e_f0, e_q = (np.random.default_rng(x).standard_normal(40) for x in streams)
    j1 = []
    for a, c in zip(e_f0, e_q, strict=True):
        spec = so(f0_scale=1 + u_f0 * a, q_scale=1 + u_q * c)
        f, j, w = log_bands(spec.freq_hz, spec.J, coherence_weights(spec.coherence,
                                                                     spec.n_averages))
        model, _ = fit_model(f, j, w, model=res.model.kind, prony_terms=n)
        j1.append(float(model.creep(np.array([1e-3]), model.theta)[0]))
    mc = np.std(np.log(j1), ddof=1)
    assert lin > 5e-4  # the lever matters here (~0.08 % of J(1 ms))
    # 40 draws: the sample std scatters by ~11 %
    assert mc == pytest.approx(lin, rel=0.3)


@pytest.mark.parametrize("shape", ["paraboloid", "sphere", "cone", "sphero_cone"])
def test_tabulated_law_meets_its_stated_accuracy(shape):
    law = geometry_function(shape, tip_radius=R, tip_half_angle_deg=ALPHA)
    top = 25e-9  # h < R / 2: the sphere law's own validity
    tab = TabulatedLaw(law, top)
    h = np.linspace(0.0, top, 200003)
    exact, got = law(h), tab(h)
    d = top / (tab.points - 1)
    err = np.abs(got - exact)
    assert err.max() <= 6e-8 * exact[-1]
    far = h >= top / 50
    assert np.all(err[far] <= 0.25 * (d / h[far]) ** 2 * exact[far] + 1e-15 * exact[far])
    assert (err[far] / exact[far]).max() <= 2e-6
    assert (err[h >= top / 2] / exact[h >= top / 2]).max() <= 3e-9
    # beyond the table: the exact law; below 0: nothing
    assert tab(np.array([1.2 * top]))[0] == pytest.approx(law(1.2 * top), rel=1e-15)
    assert tab(np.array([-1e-9]))[0] == 0.0


def test_closed_form_beam_transfer_is_the_boundary_value_problem():
    """Against the 4 x 4 system of the clamped-free beam solved numerically per frequency."""
    f = np.array([0.5, 10.0, 800.0, 4500.0, 9000.0, 25e3])
    got_a, got_b = beam_transfer(f, spring_constant=K, resonance_hz=F0, quality_factor=Q)
    w, w1 = 2 * np.pi * f, 2 * np.pi * F0
    beta = (BEAM_LAMBDA1**4 * (w * w - 1j * w * w1 / Q) / w1**2 + 0j) ** 0.25
    for i, bt in enumerate(beta):
        ch, sh, c, s = np.cosh(bt), np.sinh(bt), np.cos(bt), np.sin(bt)
        m = np.array([[1, 0, 1, 0], [0, bt, 0, bt],
                      [bt**2 * ch, bt**2 * sh, -bt**2 * c, -bt**2 * s],
                      [bt**3 * sh, bt**3 * ch, bt**3 * s, -bt**3 * c]], complex)
        rhs = np.array([[0, -1], [0, 0], [0, 0], [-3 / K, 0]], complex)
        coef = np.linalg.solve(m, rhs)
        det = 2 / 3 * np.array([bt * sh, bt * ch, -bt * s, bt * c]) @ coef
        assert got_a[i] == pytest.approx(det[0], rel=1e-12)
        assert got_b[i] == pytest.approx(det[1], rel=1e-10, abs=1e-15)


def _receding_case():
    rng = np.random.default_rng(5)
    n = 6000
    h = 30e-9 + np.convolve(rng.standard_normal(n), np.ones(20) / 20, "same") * 2e-8
    return np.concatenate([h, h]), n, geometry_function("sphero_cone", tip_radius=R,
                                                          tip_half_angle_deg=ALPHA)


def test_ting_force_core_shortcut_is_the_elementwise_recursion():
    h, _, geom = _receding_case()
    got = ting_force(h, FS, SEED_PDMS, NU, geom)
    # every element through the unilateral recursion, as before the shortcut
    dx, g = equivalent_profile(geom, float(np.max(h)))
    tau = np.asarray(SEED_PDMS.tau_i)
    c = -np.asarray(SEED_PDMS.Ji) * (1 - NU**2)
    a = np.exp(-1 / FS / tau)
    beta = tau * (1 - a) * FS
    j_eff = (SEED_PDMS.J0 + SEED_PDMS.Ji.sum()) * (1 - NU**2) + float(np.sum(c * (1 - beta)))
    q0 = np.clip(h[0] - g, 0, None) / ((1 - NU**2) * SEED_PDMS.J0)
    ref = _mdr(h, g, dx, q0, a, beta, c, j_eff)
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())
    assert np.abs(ref - ref.mean()).max() > 0.1 * ref.mean()  # a drive that does separate


def test_short_settling_run_gives_the_whole_copys_bias():
    h, n, geom = _receding_case()
    series = SEED_PDMS  # tau max 25 ms: 40 of them are 50 000 samples > the 6000 here

    def estimate(force, hh):
        from spmdaq.analysis.lee_radok import estimate_complex_compliance_periodic

        sp = estimate_complex_compliance_periodic(force, hh, FS, n, R, NU,
                                                  band=(10.0, 4500.0), geometry=geom)
        return sp.freq_hz, sp.J

    fast = np.array([0.002])  # a series whose settling run is a tenth of the copy
    quick = type(series)(series.J0, series.Ji[:1], fast)
    for s in (series, quick):
        _, b = receding_bias(h, FS, n, s, NU, geom, estimate)
        # the same with the whole first copy as the settling run
        p = ting_force(h, FS, s, NU, geom)[n:]
        from spmdaq.analysis.receding import creep_form_force

        p_creep = creep_form_force(h[n:], FS, s, NU, geom)
        ref = estimate(p, h[n:])[1] / estimate(p_creep, h[n:])[1]
        assert np.max(np.abs(b / ref - 1)) < 1e-9
        assert np.max(np.abs(b - 1)) > 1e-3  # there is a bias to get right


if __name__ == "__main__" and "--write" in sys.argv:
    DATA.parent.mkdir(exist_ok=True)
    DATA.write_text(json.dumps(summary(_analyse()), indent=1) + "\n")
    print(DATA.read_text())


@pytest.mark.parametrize("n, fs, f0, q", [(902516, 50e3, 10.6e3, 21.8), (902516, 50e3, 3e3, 300.0),
                                         (300001, 50e3, 22e3, 60.0), (100000, 200e3, 7e3, 5.0)])
def test_beam_transfer_on_the_rfft_grid_meets_its_stated_accuracy(n, fs, f0, q):
    from spmdaq.analysis.cantilever import beam_transfer_on_rfft_grid

    kw = dict(spring_constant=K, resonance_hz=f0, quality_factor=q)
    a_ref, b_ref = beam_transfer(np.fft.rfftfreq(n, 1 / fs), **kw)  # exact on every bin
    a, b = beam_transfer_on_rfft_grid(n, fs, **kw)
    assert np.max(np.abs(a - a_ref) / np.abs(a_ref)) < 1e-8
    assert np.max(np.abs(b - b_ref)[1:] / np.abs(b_ref)[1:]) < 1e-8
    assert a[0] == a_ref[0] and a[-1] == a_ref[-1]  # the ends are exact

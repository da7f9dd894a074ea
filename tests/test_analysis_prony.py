"""Prony series maths, the seed's quoted moduli, and Prony fitting of complex compliance."""

import dataclasses

import numpy as np
import pytest
from scipy import integrate

from spmdaq.analysis import (
    SEED_PDMS,
    PronySeries,
    coherence_weights,
    complex_compliance,
    creep_compliance,
    default_tau_bounds,
    fit_prony,
    instantaneous_modulus,
    relaxed_modulus,
)

SEED_J0 = 9.11e-6
SEED_JI = np.array([-2.08, -1.53, -1.51, -2.37]) * 1e-6
SEED_TAU = np.array([25.28, 2.90, 0.47, 0.05]) * 1e-3

# Seed band and the time window of the seed's Fig. 4.
FREQ = np.logspace(0.0, np.log10(4500.0), 200)
TIMES = np.logspace(np.log10(1 / 4500), np.log10(6.0), 400)

OTHER_MATERIALS = {
    # stiff glassy polymer, three terms spread over the band
    "three_term": PronySeries(2.0e-9, np.array([-0.5e-9, -0.3e-9, -0.4e-9]), [80e-3, 3e-3, 0.2e-3]),
    # very soft gel, two terms
    "two_term": PronySeries(5.0e-5, np.array([-2.0e-5, -1.0e-5]), [10e-3, 0.5e-3]),
    # Ji > 0 (compliance falling with time, the sign the seed's printed formula would imply)
    "positive_Ji": PronySeries(
        3.0e-7, np.array([1.0e-7, 0.6e-7, 0.8e-7]), [40e-3, 1.2e-3, 0.12e-3]
    ),
}


def noisy(series: PronySeries, level: float, seed: int) -> np.ndarray:
    """J* on FREQ with complex Gaussian noise of relative rms ``level``."""
    rng = np.random.default_rng(seed)
    clean = series.complex_compliance(2 * np.pi * FREQ)
    noise = (rng.standard_normal(FREQ.size) + 1j * rng.standard_normal(FREQ.size)) / np.sqrt(2)
    return clean + level * np.abs(clean) * noise


# --------------------------------------------------------------------------- series maths


def test_seed_table_matches_paper():
    assert SEED_PDMS.J0 == SEED_J0
    np.testing.assert_array_equal(SEED_PDMS.Ji, SEED_JI)
    np.testing.assert_array_equal(SEED_PDMS.tau_i, SEED_TAU)


def test_seed_creep_limits_and_monotonic_rise():
    assert SEED_PDMS.creep_compliance(0.0) == pytest.approx(1.62e-6, rel=1e-12)
    assert SEED_PDMS.instantaneous_compliance() == pytest.approx(1.62e-6, rel=1e-12)
    assert SEED_PDMS.creep_compliance(10.0) == pytest.approx(9.11e-6, rel=1e-12)
    j = SEED_PDMS.creep_compliance(np.logspace(-7, -0.5, 500))
    assert np.all(np.diff(j) > 0)


def test_creep_value_at_one_retardation_time():
    series = PronySeries(4.0e-6, [-3.0e-6], [2e-3])
    assert series.creep_compliance(2e-3) == pytest.approx(4.0e-6 - 3.0e-6 / np.e, rel=1e-12)
    # seed at t = tau_1 = 25.28 ms, summed by hand
    expected = SEED_J0 + np.sum(SEED_JI * np.exp(-25.28e-3 / SEED_TAU))
    assert SEED_PDMS.creep_compliance(25.28e-3) == pytest.approx(expected, rel=1e-12)


def test_seed_moduli():
    assert SEED_PDMS.instantaneous_modulus() == pytest.approx(1 / 1.62e-6, rel=1e-12)
    assert SEED_PDMS.instantaneous_modulus() == pytest.approx(617.28e3, rel=1e-5)
    assert SEED_PDMS.relaxed_modulus() == pytest.approx(109.77e3, rel=1e-4)


def test_complex_compliance_limits_and_symmetry():
    assert SEED_PDMS.complex_compliance(1e-6) == pytest.approx(SEED_J0, rel=1e-9)
    assert SEED_PDMS.complex_compliance(1e12) == pytest.approx(1.62e-6, rel=1e-6)
    w = 2 * np.pi * FREQ
    jstar = SEED_PDMS.complex_compliance(w)
    np.testing.assert_allclose(SEED_PDMS.complex_compliance(-w), np.conj(jstar), rtol=1e-14)
    # rising compliance: indentation lags force, |J*| falls with frequency (material stiffens)
    assert np.all(jstar.imag < 0)
    assert np.all(np.diff(np.abs(jstar)) < 0)


def test_single_term_complex_compliance_by_hand():
    series = PronySeries(5.0, [-2.0], [0.1])
    w = 10.0  # w tau = 1: J* = 5 - 2 * j/(1+j) = 5 - (1 + j)
    assert series.complex_compliance(w) == pytest.approx(4.0 - 1.0j, rel=1e-14)


@pytest.mark.parametrize("omega", [2 * np.pi * 3.0, 2 * np.pi * 150.0, 2 * np.pi * 2500.0])
def test_complex_compliance_is_jw_times_laplace_of_creep(omega):
    """J*(w) = jw * integral_0^inf J(t) exp(-jwt) dt, with the J0 part taken in the Abel sense
    (J0 / (jw)) and the decaying part integrated numerically with quad's Fourier weights."""

    def decaying(t):  # in units of 1/MPa so that quad's absolute tolerance is meaningful
        return 1e6 * (SEED_PDMS.creep_compliance(t) - SEED_PDMS.J0)

    options = dict(wvar=omega, limlst=200, epsabs=1e-13)
    cos_part, _ = integrate.quad(decaying, 0, np.inf, weight="cos", **options)
    sin_part, _ = integrate.quad(decaying, 0, np.inf, weight="sin", **options)
    laplace = SEED_PDMS.J0 / (1j * omega) + 1e-6 * (cos_part - 1j * sin_part)
    assert 1j * omega * laplace == pytest.approx(SEED_PDMS.complex_compliance(omega), rel=1e-6)


def test_function_forms_follow_the_published_formulas_and_keep_shape():
    """The array functions against the formulas summed term by term in plain Python:
    J(t) = J0 + sum Ji exp(-t/tau_i), J*(w) = J0 + sum Ji (j w tau_i)/(1 + j w tau_i),
    1/J(0) = 617.28 kPa and 1/J0 = 109.77 kPa for the seed table."""
    import cmath
    import math

    terms = list(zip(SEED_JI.tolist(), SEED_TAU.tolist(), strict=True))
    t = np.linspace(0, 0.1, 12).reshape(3, 4)
    j = creep_compliance(t, SEED_J0, SEED_JI, SEED_TAU)
    assert j.shape == (3, 4)
    by_hand = [[SEED_J0 + sum(ji * math.exp(-tt / tau) for ji, tau in terms) for tt in row]
               for row in t.tolist()]
    np.testing.assert_allclose(j, by_hand, rtol=1e-13)
    w = np.array([[1.0, 10.0], [100.0, 1000.0]])
    jstar = complex_compliance(w, SEED_J0, SEED_JI, SEED_TAU)
    assert jstar.shape == (2, 2)
    by_hand = [[SEED_J0 + sum(ji * (1j * ww * tau) / (1 + 1j * ww * tau) for ji, tau in terms)
                for ww in row] for row in w.tolist()]
    np.testing.assert_allclose(jstar, by_hand, rtol=1e-13)
    assert abs(cmath.phase(jstar[1, 1])) > 0  # the lossy part is there
    assert instantaneous_modulus(SEED_J0, SEED_JI, SEED_TAU) == pytest.approx(
        1 / (9.11e-6 - 2.08e-6 - 1.53e-6 - 1.51e-6 - 2.37e-6), rel=1e-12)
    assert instantaneous_modulus(SEED_J0, SEED_JI, SEED_TAU) == pytest.approx(617.28e3, rel=1e-5)
    assert relaxed_modulus(SEED_J0, SEED_JI, SEED_TAU) == pytest.approx(1 / 9.11e-6, rel=1e-12)


def test_series_is_frozen_and_read_only():
    with pytest.raises(dataclasses.FrozenInstanceError):
        SEED_PDMS.J0 = 1.0
    with pytest.raises(ValueError):
        SEED_PDMS.Ji[0] = 0.0
    source = np.array([-1e-6])
    series = PronySeries(2e-6, source, [1e-3])
    source[0] = 5.0
    assert series.Ji[0] == -1e-6


@pytest.mark.parametrize(
    "J0, Ji, tau",
    [
        (1e-6, [-1e-7, -1e-7], [1e-3]),
        (1e-6, [-1e-7], [0.0]),
        (1e-6, [-1e-7], [-1e-3]),
        (np.nan, [-1e-7], [1e-3]),
        (1e-6, [np.inf], [1e-3]),
        (1e-6, [-1e-7], [np.inf]),
    ],
)
def test_invalid_series_rejected(J0, Ji, tau):
    with pytest.raises(ValueError):
        PronySeries(J0, np.asarray(Ji, dtype=float), np.asarray(tau, dtype=float))


def test_negative_time_and_nonpositive_compliance_rejected():
    with pytest.raises(ValueError):
        SEED_PDMS.creep_compliance(-1e-3)
    with pytest.raises(ValueError):
        PronySeries(1e-6, [-2e-6], [1e-3]).instantaneous_modulus()
    with pytest.raises(ValueError):
        PronySeries(-1e-6, [2e-6], [1e-3]).relaxed_modulus()


# --------------------------------------------------------------- the seed's quoted moduli


def test_seed_quoted_moduli_do_not_follow_from_its_table():
    """The seed quotes 1.33 MPa instantaneous and 0.2 MPa relaxed. Its table gives, in every
    sign convention one might read into it, only the moduli 617 kPa, 110 kPa and 60 kPa."""
    quoted_instantaneous, quoted_relaxed = 1.33e6, 0.2e6
    total = SEED_JI.sum()
    conventions = {
        # (J(0), J(inf)) in 1/Pa
        "spmdaq: J0 + sum Ji exp(-t/tau)": (SEED_J0 + total, SEED_J0),
        "Ji negated: J0 - sum Ji exp(-t/tau)": (SEED_J0 - total, SEED_J0),
        "J0 glassy: J0 + sum Ji (1 - exp(-t/tau))": (SEED_J0, SEED_J0 + total),
        "J0 glassy, negated: J0 - sum Ji (1 - exp)": (SEED_J0, SEED_J0 - total),
    }
    candidates = {1 / j for pair in conventions.values() for j in pair}
    assert sorted(round(c, -2) for c in candidates) == [60200.0, 109800.0, 617300.0]
    for name, (j_glassy, j_relaxed) in conventions.items():
        assert abs(1 / j_glassy / quoted_instantaneous - 1) > 0.4, name
        assert abs(1 / j_relaxed / quoted_relaxed - 1) > 0.4, name
    for modulus in candidates:
        assert abs(modulus / quoted_instantaneous - 1) > 0.5
        assert abs(modulus / quoted_relaxed - 1) > 0.4
    # the spmdaq convention is the physical one: compliance rising from 1.62e-6 to 9.11e-6
    assert SEED_PDMS.instantaneous_modulus() == pytest.approx(617.3e3, rel=1e-4)
    assert SEED_PDMS.relaxed_modulus() == pytest.approx(109.8e3, rel=1e-3)


# ----------------------------------------------------------------------------- fitting


def assert_fit_recovers(series: PronySeries, fitted: PronySeries, tol: float) -> None:
    creep_err = np.abs(fitted.creep_compliance(TIMES) / series.creep_compliance(TIMES) - 1)
    assert creep_err.max() < tol
    assert fitted.instantaneous_modulus() == pytest.approx(series.instantaneous_modulus(), rel=tol)
    assert fitted.relaxed_modulus() == pytest.approx(series.relaxed_modulus(), rel=tol)


def test_fit_seed_table_with_noise():
    fit = fit_prony(FREQ, noisy(SEED_PDMS, 0.005, seed=1), n_terms=4)
    assert fit.n_terms == 4
    assert_fit_recovers(SEED_PDMS, fit.series, tol=0.03)
    assert 0.004 < fit.residual_rms_relative < 0.006  # the noise level, not more, not less
    np.testing.assert_allclose(fit.series.tau_i, SEED_TAU, rtol=0.1)
    np.testing.assert_allclose(fit.series.Ji, SEED_JI, rtol=0.1)
    assert np.all(np.diff(fit.series.tau_i) < 0)


@pytest.mark.parametrize("name", sorted(OTHER_MATERIALS))
def test_fit_other_materials_with_noise(name):
    series = OTHER_MATERIALS[name]
    fit = fit_prony(FREQ, noisy(series, 0.005, seed=7), n_terms=series.n_terms)
    assert_fit_recovers(series, fit.series, tol=0.03)
    assert 0.004 < fit.residual_rms_relative < 0.006
    np.testing.assert_allclose(fit.series.tau_i, series.tau_i, rtol=0.1)
    assert np.all(np.sign(fit.series.Ji) == np.sign(series.Ji))


def test_fit_noise_free_is_exact():
    fit = fit_prony(FREQ, SEED_PDMS.complex_compliance(2 * np.pi * FREQ), n_terms=4)
    np.testing.assert_allclose(fit.series.tau_i, SEED_TAU, rtol=1e-6)
    np.testing.assert_allclose(fit.series.Ji, SEED_JI, rtol=1e-6)
    assert fit.series.J0 == pytest.approx(SEED_J0, rel=1e-8)
    assert fit.residual_rms_relative < 1e-8


def test_fit_standard_errors_are_calibrated():
    """Across noise realisations the spread of (estimate - truth)/std is about 1."""
    z = []
    for seed in range(40):
        fit = fit_prony(FREQ, noisy(SEED_PDMS, 0.005, seed=100 + seed), n_terms=4)
        s = fit.series
        z.append(
            np.concatenate(
                [
                    [(s.J0 - SEED_J0) / fit.J0_std],
                    (s.Ji - SEED_JI) / fit.Ji_std,
                    (s.tau_i - SEED_TAU) / fit.tau_std,
                ]
            )
        )
    spread = np.std(np.array(z), axis=0)
    assert np.all((spread > 0.6) & (spread < 1.5)), spread


def test_fit_overspecified_order_still_recovers_creep():
    series = OTHER_MATERIALS["two_term"]
    fit = fit_prony(FREQ, noisy(series, 0.005, seed=3), n_terms=4)
    assert fit.series.n_terms == 4
    assert_fit_recovers(series, fit.series, tol=0.03)


def test_fit_weights_suppress_corrupted_points():
    data = noisy(SEED_PDMS, 0.005, seed=5)
    corrupted = slice(120, 140)
    data[corrupted] *= 1.3 * np.exp(0.3j)
    weights = np.ones(FREQ.size)
    weights[corrupted] = 0.0
    unweighted = fit_prony(FREQ, data, n_terms=4)
    weighted = fit_prony(FREQ, data, n_terms=4, weights=weights)
    assert_fit_recovers(SEED_PDMS, weighted.series, tol=0.03)
    err = np.abs(unweighted.series.creep_compliance(TIMES) / SEED_PDMS.creep_compliance(TIMES) - 1)
    assert err.max() > 0.03


def test_fit_respects_tau_bounds():
    bounds = (1e-4, 1e-2)
    fit = fit_prony(FREQ, noisy(SEED_PDMS, 0.005, seed=2), n_terms=4, tau_bounds=bounds)
    assert np.all(fit.series.tau_i >= bounds[0] * (1 - 1e-9))
    assert np.all(fit.series.tau_i <= bounds[1] * (1 + 1e-9))


def test_default_tau_bounds_span_band():
    lo, hi = default_tau_bounds(FREQ)
    assert lo == pytest.approx(1 / (2 * np.pi * 4500) / 3)
    assert hi == pytest.approx(3 / (2 * np.pi * 1.0))


def test_coherence_weights():
    w = coherence_weights(np.array([0.0, 0.5, 0.9, 1.0]), n_averages=5)
    np.testing.assert_allclose(w[:3], [0.0, 10.0, 90.0])
    assert w[3] == 1e6


def test_a_warm_start_continues_the_cold_fit_of_a_nearby_spectrum():
    """The fit of J / b (b a smooth few-% correction, like the receding-contact bias) from the
    fit of J alone reaches the two-start cold fit of J / b, in fewer evaluations."""
    data = noisy(SEED_PDMS, 0.005, seed=11)
    b = 1.0 + 0.03 * np.exp(-FREQ / 800.0) * np.exp(0.02j * np.log(FREQ + 1.0))
    first = fit_prony(FREQ, data, n_terms=4)
    cold = fit_prony(FREQ, data / b, n_terms=4)
    calls = {"warm": 0, "cold": 0}
    import spmdaq.analysis.prony_fit as prony_fit

    real = prony_fit.least_squares

    def counted(kind):
        def run(*a, **k):
            out = real(*a, **k)
            calls[kind] += out.nfev
            return out
        return run

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(prony_fit, "least_squares", counted("warm"))
        warm = fit_prony(FREQ, data / b, n_terms=4, start=first.series)
        mp.setattr(prony_fit, "least_squares", counted("cold"))
        fit_prony(FREQ, data / b, n_terms=4)
    # the correction moved the optimum by much more than the agreement asked of the two
    assert np.max(np.abs(cold.series.tau_i / first.series.tau_i - 1)) > 1e-3
    np.testing.assert_allclose(warm.series.tau_i, cold.series.tau_i, rtol=1e-6)
    np.testing.assert_allclose(warm.series.Ji, cold.series.Ji, rtol=1e-6)
    assert warm.series.J0 == pytest.approx(cold.series.J0, rel=1e-8)
    assert warm.J0_std == pytest.approx(cold.J0_std, rel=1e-5)
    assert 0 < calls["warm"] < calls["cold"] / 2
    with pytest.raises(ValueError, match="terms"):
        fit_prony(FREQ, data, n_terms=3, start=first.series)


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(freq_hz=FREQ[:-1]),
        dict(n_terms=0),
        dict(freq_hz=-FREQ),
        dict(weights=-np.ones(FREQ.size)),
        dict(weights=np.ones(3)),
        dict(tau_bounds=(1e-2, 1e-4)),
    ],
)
def test_fit_rejects_bad_input(kwargs):
    args = dict(freq_hz=FREQ, J=SEED_PDMS.complex_compliance(2 * np.pi * FREQ))
    args.update(kwargs)
    freq, data = args.pop("freq_hz"), args.pop("J")
    with pytest.raises(ValueError):
        fit_prony(freq, data, **args)


def test_bic_never_chooses_cancelling_terms():
    """A measured spectrum (fleet unit 11, tests/data/prony_cancelling_case.json) on which the
    lowest BIC belongs to a 6-term series with two large opposite terms at the band's edge
    (1/J(0) 34 % low): the model search passes over it to the identifiable 4-term series,
    whose moduli are near the unit's table (the receding correction, not applied to this
    first-pass spectrum, moves them by a few %)."""
    import json
    from pathlib import Path

    from spmdaq.analysis.models import MAX_CANCELLATION, fit_prony_model, identifiable

    d = json.loads((Path(__file__).parent / "data" / "prony_cancelling_case.json").read_text())
    f, w = np.array(d["freq_hz"]), np.array(d["weights"])
    J = np.array(d["J_real"]) + 1j * np.array(d["J_imag"])
    m = fit_prony_model(f, J, w)
    ji = np.array(m.params["Ji"])
    assert identifiable(m) and np.sum(np.abs(ji)) <= MAX_CANCELLATION * abs(ji.sum())
    assert m.candidates["prony_6"] < m.bic  # a lower BIC was passed over
    assert 1 / (m.params["J0"] + ji.sum()) == pytest.approx(617.3e3, rel=0.12)
    assert 1 / m.params["J0"] == pytest.approx(109.8e3, rel=0.05)


def test_the_refit_after_the_receding_correction_never_keeps_cancelling_terms():
    """Fleet unit 3 (tests/data/prony_refit_case.json): the corrected spectrum and the first
    fit's 6-term series (two terms at ~50 us). Warm-started from it, the refit splits that
    pair into +/- 1.3e-5 1/Pa terms that cancel in the band and put 1/J(0) 7.5 % below the
    unit's truth; `refit_model` sees the cancellation and searches again, and its moduli
    meet the unit's own table (the twin's truth stored with the case)."""
    import json
    from pathlib import Path

    from spmdaq.analysis.models import fit_model, identifiable, refit_model

    d = json.loads((Path(__file__).parent / "data" / "prony_refit_case.json").read_text())
    f, w = np.array(d["f"]), np.array(d["w"])
    J = np.array(d["J_real"]) + 1j * np.array(d["J_imag"])
    prev = PronySeries(d["previous"]["J0"], np.array(d["previous"]["Ji"]),
                       np.array(d["previous"]["tau_i"]))
    truth = PronySeries(d["truth"]["J0"], np.array(d["truth"]["Ji"]),
                        np.array(d["truth"]["tau_i"]))
    e0, e_inf = 1 / (truth.J0 + truth.Ji.sum()), 1 / truth.J0

    def moduli(m):
        return 1 / (m.params["J0"] + sum(m.params["Ji"])), 1 / m.params["J0"]

    _, warm = fit_model(f, J, w, model=d["model"], prony_terms=prev.Ji.size, prony_start=prev)
    assert not identifiable(warm)  # the case is what it says: the warm refit alone misses
    assert moduli(warm)[0] < 0.95 * e0

    chosen, prony = refit_model(f, J, w, model=d["model"], prony_terms=0, start=prev)
    assert identifiable(prony)
    inst, relaxed = moduli(prony)
    assert inst == pytest.approx(e0, rel=0.02)
    assert relaxed == pytest.approx(e_inf, rel=0.02)
    # a fixed term count is the operator's: kept as refitted
    _, forced = refit_model(f, J, w, model=d["model"], prony_terms=6, start=prev)
    assert not identifiable(forced)

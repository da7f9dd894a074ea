"""Lee-Radok complex-compliance estimators against an independent time-domain simulation."""

import numpy as np
import pytest
import scipy.signal

from spmdaq.analysis import (
    SEED_PDMS,
    PronySeries,
    coherence_weights,
    contact_constant,
    default_segment_length,
    estimate_complex_compliance,
    estimate_complex_compliance_periodic,
    fit_prony,
)

FS = 50e3  # seed DAQ rate, S/s
OVERSAMPLE = 4  # the simulation runs at 200 kS/s, see simulate_indentation
TIP_RADIUS = 57e-9
POISSON = 0.5
C1 = 3 * (1 - POISSON**2) / (4 * np.sqrt(TIP_RADIUS))

GEL = PronySeries(5.0e-5, np.array([-2.0e-5, -1.0e-5]), [10e-3, 0.5e-3])


def band_limited_noise(n: int, rate: float, f_max: float, rng: np.random.Generator) -> np.ndarray:
    """Unit-rms noise with a flat random spectrum on (0, f_max] Hz (periodic over n samples)."""
    spectrum = np.zeros(n // 2 + 1, dtype=complex)
    freq = np.fft.rfftfreq(n, 1 / rate)
    band = (freq > 0) & (freq <= f_max)
    spectrum[band] = rng.standard_normal(band.sum()) + 1j * rng.standard_normal(band.sum())
    x = np.fft.irfft(spectrum, n)
    return x / x.std()


def lee_radok_q(force: np.ndarray, rate: float, series: PronySeries) -> np.ndarray:
    """q(t) = C1 * integral_0^t J(t-s) dP(s) for P linear between samples and P(0-) = 0.

    The J0 term gives J0 * P(t). Each exponential term x_i(t) = int exp(-(t-s)/tau) dP(s) obeys
    the exact recursion x[n+1] = a x[n] + tau (1 - a) / dt * (P[n+1] - P[n]), a = exp(-dt/tau),
    with x[0] = P[0] (the step that applies the static load at t = 0).
    """
    dt = 1 / rate
    q = series.J0 * force
    step = np.diff(force)
    for ji, tau in zip(series.Ji, series.tau_i, strict=True):
        a = np.exp(-dt / tau)
        x = np.empty_like(force)
        x[0] = force[0]
        x[1:], _ = scipy.signal.lfilter([tau * (1 - a) / dt], [1, -a], step, zi=[a * force[0]])
        q = q + ji * x
    return C1 * q


def simulate_indentation(force_fine: np.ndarray, series: PronySeries) -> tuple:
    """Force and indentation sampled at FS from a force defined at OVERSAMPLE * FS.

    The force is band-limited to 4.6 kHz, so linear interpolation at 200 kS/s is close to the
    true continuous force; at 50 kS/s the linear-hold assumption alone would bias J* by ~1 % at
    4.5 kHz, which is a property of the simulation, not of the estimator.
    """
    q = lee_radok_q(force_fine, OVERSAMPLE * FS, series)
    assert q.min() > 0
    return force_fine[::OVERSAMPLE], q[::OVERSAMPLE] ** (2 / 3)


def broadband_force(seconds: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    n = int(seconds * OVERSAMPLE * FS)
    force = 5e-9 + 1e-9 * band_limited_noise(n, OVERSAMPLE * FS, 4600.0, rng)  # N
    assert force.min() > 0  # continuous contact
    return force


def assert_matches(spectrum, series: PronySeries, mag_tol: float, phase_tol: float) -> None:
    ratio = spectrum.J / series.complex_compliance(2 * np.pi * spectrum.freq_hz)
    assert np.max(np.abs(np.abs(ratio) - 1)) < mag_tol
    assert np.max(np.abs(np.angle(ratio))) < phase_tol


def test_contact_constant_is_hertz():
    """Hertz: P = 4/3 E/(1-nu^2) sqrt(R) h^(3/2), so h^(3/2) = C1 P / E."""
    radius, nu, modulus, force = 57e-9, 0.5, 1.0e6, 5e-9
    h = (force * 3 * (1 - nu**2) / (4 * modulus * np.sqrt(radius))) ** (2 / 3)
    assert contact_constant(radius, nu) * force / modulus == pytest.approx(h**1.5, rel=1e-12)
    assert contact_constant(57e-9, 0.5) == pytest.approx(2356.07, rel=1e-5)
    assert contact_constant(1e-6, 0.0) == pytest.approx(750.0, rel=1e-12)


@pytest.mark.parametrize("series", [SEED_PDMS, GEL], ids=["seed_pdms", "gel"])
def test_welch_estimate_recovers_compliance(series):
    force, h = simulate_indentation(broadband_force(4.0, seed=11), series)
    rng = np.random.default_rng(12)
    h = h + 1e-3 * h.std() * rng.standard_normal(h.size)  # small sensor noise
    spectrum = estimate_complex_compliance(
        force, h, FS, TIP_RADIUS, POISSON, segment_length=25_000, band=(10.0, 4500.0)
    )
    assert spectrum.freq_hz[0] == pytest.approx(10.0)
    assert spectrum.freq_hz[-1] == pytest.approx(4500.0)
    assert np.all(np.diff(spectrum.freq_hz) == pytest.approx(2.0))
    assert spectrum.n_averages == 15
    assert spectrum.band == (10.0, 4500.0)
    assert_matches(spectrum, series, mag_tol=0.02, phase_tol=0.020)
    assert spectrum.coherence.min() > 0.99


def test_periodic_estimate_recovers_compliance_on_exact_bins():
    """Like the seed: one noise period cascaded with copies of itself (here 4 x 1 s)."""
    period = int(FS)
    one_period = broadband_force(1.0, seed=21)
    force, h = simulate_indentation(np.tile(one_period, 4), SEED_PDMS)
    spectrum = estimate_complex_compliance_periodic(
        force, h, FS, period, TIP_RADIUS, POISSON, band=(1.0, 4500.0), skip_periods=1
    )
    np.testing.assert_allclose(spectrum.freq_hz, np.arange(1, 4501), rtol=1e-12)
    assert spectrum.n_averages == 3
    assert_matches(spectrum, SEED_PDMS, mag_tol=0.005, phase_tol=0.005)
    assert spectrum.coherence.min() > 0.999


def test_estimate_then_fit_recovers_seed_creep_and_moduli():
    force, h = simulate_indentation(np.tile(broadband_force(1.0, seed=23), 3), SEED_PDMS)
    rng = np.random.default_rng(24)
    h = h + 2e-3 * h.std() * rng.standard_normal(h.size)
    spectrum = estimate_complex_compliance_periodic(
        force, h, FS, int(FS), TIP_RADIUS, POISSON, skip_periods=1
    )
    weights = coherence_weights(spectrum.coherence, spectrum.n_averages)
    fit = fit_prony(spectrum.freq_hz, spectrum.J, n_terms=4, weights=weights)
    t = np.logspace(np.log10(1 / 4500), np.log10(6.0), 200)
    error = fit.series.creep_compliance(t) / SEED_PDMS.creep_compliance(t) - 1
    assert np.max(np.abs(error)) < 0.03
    assert fit.series.instantaneous_modulus() == pytest.approx(617.3e3, rel=0.03)
    assert fit.series.relaxed_modulus() == pytest.approx(109.8e3, rel=0.03)


def test_periodic_start_transient_is_what_skip_periods_is_for():
    force, h = simulate_indentation(np.tile(broadband_force(1.0, seed=22), 3), SEED_PDMS)
    kept = estimate_complex_compliance_periodic(
        force, h, FS, int(FS), TIP_RADIUS, POISSON, skip_periods=1
    )
    with_start = estimate_complex_compliance_periodic(force, h, FS, int(FS), TIP_RADIUS, POISSON)
    assert_matches(kept, SEED_PDMS, mag_tol=0.005, phase_tol=0.005)
    ratio = with_start.J / SEED_PDMS.complex_compliance(2 * np.pi * with_start.freq_hz)
    assert np.max(np.abs(ratio - 1)) > 0.05
    assert with_start.coherence.min() < 0.9


def test_coherence_is_low_for_unrelated_signals():
    rng = np.random.default_rng(31)
    n = int(4.0 * FS)
    force = 5e-9 + 1e-9 * rng.standard_normal(n)
    h = 100e-9 + 5e-9 * rng.standard_normal(n)
    spectrum = estimate_complex_compliance(
        force, h, FS, TIP_RADIUS, POISSON, segment_length=25_000, band=(10.0, 4500.0)
    )
    # unbiased-noise expectation is ~1/n_averages = 0.067
    assert spectrum.coherence.mean() < 0.15


def test_elastic_half_space_gives_real_constant_compliance():
    rng = np.random.default_rng(41)
    force = 5e-9 + 1e-9 * rng.standard_normal(int(2 * FS))
    compliance = 2.5e-6  # 1/Pa
    h = (C1 * compliance * force) ** (2 / 3)
    spectrum = estimate_complex_compliance(force, h, FS, TIP_RADIUS, POISSON)
    np.testing.assert_allclose(spectrum.J, compliance, rtol=1e-9)


def test_default_segments_resolve_one_hertz_on_seed_record():
    """18 s at 50 kS/s (three 6 s copies): default 6 s segments, 5 half-overlapping averages."""
    n = int(18 * FS)
    assert default_segment_length(n, FS, 1.0) == 300_000
    rng = np.random.default_rng(51)
    force = 5e-9 + 1e-9 * rng.standard_normal(n)
    h = (C1 * SEED_PDMS.J0 * force) ** (2 / 3)
    spectrum = estimate_complex_compliance(force, h, FS, TIP_RADIUS, POISSON)
    assert spectrum.n_averages == 5
    assert spectrum.freq_hz[0] == pytest.approx(1.0)
    assert spectrum.freq_hz[1] - spectrum.freq_hz[0] == pytest.approx(1 / 6)
    assert spectrum.freq_hz[-1] == pytest.approx(4500.0)
    # a short record falls back to one segment spanning the record
    assert default_segment_length(10_000, FS, 1.0) == 10_000


def test_a_few_negative_indentation_samples_are_clipped():
    force, h = simulate_indentation(broadband_force(1.0, seed=61), SEED_PDMS)
    h = h.copy()
    h[::1000] = -1e-9
    spectrum = estimate_complex_compliance(force, h, FS, TIP_RADIUS, POISSON)
    assert np.all(np.isfinite(spectrum.J))


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(indentation=-np.ones(1000)), "negative"),
        (dict(indentation=np.ones(999)), "differ"),
        (dict(force=np.full(1000, np.nan)), "finite"),
        (dict(sample_rate=0.0), "sample_rate"),
        (dict(tip_radius=0.0), "tip_radius"),
        (dict(poisson=0.7), "poisson"),
        (dict(band=(100.0, 10.0)), "band"),
        (dict(band=(30_000.0, 40_000.0)), "no frequency bins"),
        (dict(segment_length=2000), "segment_length"),
    ],
)
def test_welch_rejects_bad_input(change, message):
    args = dict(
        force=np.ones(1000),
        indentation=np.ones(1000),
        sample_rate=FS,
        tip_radius=TIP_RADIUS,
        poisson=POISSON,
        band=(100.0, 4500.0),
    )
    args.update(change)
    with pytest.raises(ValueError, match=message):
        estimate_complex_compliance(
            args.pop("force"),
            args.pop("indentation"),
            args.pop("sample_rate"),
            args.pop("tip_radius"),
            args.pop("poisson"),
            **args,
        )


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(period_samples=2000), "fewer than"),
        (dict(skip_periods=2), "fewer than"),
        (dict(skip_periods=-1), "skip_periods"),
        (dict(period_samples=2), "period_samples"),
        (dict(indentation=-np.ones(1000)), "negative"),
    ],
)
def test_periodic_rejects_bad_input(change, message):
    args = dict(indentation=np.ones(1000), period_samples=500, skip_periods=0)
    args.update(change)
    with pytest.raises(ValueError, match=message):
        estimate_complex_compliance_periodic(
            np.ones(1000),
            args["indentation"],
            FS,
            args["period_samples"],
            TIP_RADIUS,
            POISSON,
            skip_periods=args["skip_periods"],
        )

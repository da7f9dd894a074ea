"""Tests for spmdaq.signals: periodic band-limited white noise, the MIIC excitation, and
Welch's spectra."""

import re

import numpy as np
import pytest

from spmdaq.signals import (
    Excitation,
    band_limited_white_noise,
    design_excitation,
    in_band_bins,
    rfft_frequencies,
    welch_csd,
    welch_psd,
)

FS = 50e3
N = 25_000  # 0.5 s, 2 Hz bins: 4.5 kHz falls exactly on bin 2250


def test_flat_magnitude_in_band_and_nothing_elsewhere():
    x = band_limited_white_noise(N, FS, 4500.0, 2e-9, seed=3)
    spec = np.abs(np.fft.rfft(x))
    band = in_band_bins(N, FS, 4500.0)
    assert band.sum() == 2250
    level = spec[band]
    np.testing.assert_allclose(level, level[0], rtol=1e-9)
    assert spec[0] < 1e-12 * level[0]  # no DC
    assert np.max(spec[~band]) < 1e-12 * level[0]  # nothing above the cutoff


def test_cutoff_on_a_bin_is_included_and_next_bin_is_not():
    f = rfft_frequencies(N, FS)
    x = band_limited_white_noise(N, FS, 4500.0, 1.0, seed=0)
    spec = np.abs(np.fft.rfft(x))
    k = int(np.flatnonzero(f == 4500.0)[0])
    assert spec[k] > 0.1 * spec[1]
    assert spec[k + 1] < 1e-12 * spec[1]


def test_exact_rms_and_zero_mean():
    for rms in (2e-9, 1.0, 37.5):
        x = band_limited_white_noise(N, FS, 4500.0, rms, seed=11)
        assert np.sqrt(np.mean(x**2)) == pytest.approx(rms, rel=1e-12)
        assert abs(x.mean()) < 1e-12 * rms


def test_exactly_periodic_over_n_samples():
    # One period is a pure line spectrum on the bins of an N-point FFT (no leakage), so the
    # tiled copies join without a seam.
    x = band_limited_white_noise(N, FS, 4500.0, 1.0, seed=5)
    # An N-sample window cut from a longer band-limited record (not periodic over N) leaks
    # above the cutoff, which is what building the noise on the N-point grid avoids.
    longer = band_limited_white_noise(2 * N + 2, FS, 4500.0, 1.0, seed=5)[:N]
    band = in_band_bins(N, FS, 4500.0)
    leak = np.abs(np.fft.rfft(longer))
    own = np.abs(np.fft.rfft(x))
    assert np.max(leak[~band]) > 1e-3 * np.max(leak[band])
    assert np.max(own[~band]) < 1e-12 * np.max(own[band])


def test_deterministic_under_seed():
    a = band_limited_white_noise(N, FS, 4500.0, 1.0, seed=42)
    b = band_limited_white_noise(N, FS, 4500.0, 1.0, seed=42)
    c = band_limited_white_noise(N, FS, 4500.0, 1.0, seed=43)
    np.testing.assert_array_equal(a, b)
    assert np.max(np.abs(a - c)) > 0.5


def test_nyquist_bin_kept_real_when_cutoff_is_nyquist():
    n = 1000
    x = band_limited_white_noise(n, FS, FS / 2, 1.0, seed=2)
    spec = np.fft.rfft(x)
    np.testing.assert_allclose(np.abs(spec[1:]), np.abs(spec[1]), rtol=1e-9)
    assert np.sqrt(np.mean(x**2)) == pytest.approx(1.0, rel=1e-12)


def test_crest_factor_option_keeps_flat_spectrum_and_rms():
    plain = band_limited_white_noise(N, FS, 4500.0, 1.0, seed=9)
    shaped = band_limited_white_noise(N, FS, 4500.0, 1.0, seed=9, crest_factor=2.8)
    assert np.max(np.abs(plain)) > 3.5
    assert np.max(np.abs(shaped)) <= 2.8 * 1.001
    assert np.sqrt(np.mean(shaped**2)) == pytest.approx(1.0, rel=1e-12)
    spec = np.abs(np.fft.rfft(shaped))
    band = in_band_bins(N, FS, 4500.0)
    np.testing.assert_allclose(spec[band], spec[band][0], rtol=1e-9)
    assert np.max(spec[~band]) < 1e-12 * spec[band][0]


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(n_samples=1), "n_samples"),
        (dict(cutoff_hz=30e3), "Nyquist"),
        (dict(cutoff_hz=0.0), "cutoff_hz"),
        (dict(n_samples=100, cutoff_hz=100.0), "no frequency bin"),
        (dict(rms=0.0), "rms"),
        (dict(sample_rate=-1.0), "sample_rate"),
    ],
)
def test_noise_argument_errors(kwargs, match):
    args = dict(n_samples=N, sample_rate=FS, cutoff_hz=4500.0, rms=1.0, seed=0)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        band_limited_white_noise(**args)


def test_design_excitation_defaults_follow_the_seed():
    exc = design_excitation()
    assert isinstance(exc, Excitation)
    assert exc.sample_rate == 50e3 and exc.cutoff_hz == 4500.0 and exc.copies == 3
    assert exc.copy_length == 300_000 and exc.copy_duration == pytest.approx(6.0)
    assert exc.z_d.shape == (900_000,) == (exc.n_samples,)
    assert exc.normal_load == 10e-9 and exc.rms == 2e-9 and exc.seed == 0
    copies = exc.z_d.reshape(3, -1)
    np.testing.assert_array_equal(copies[0], copies[1])
    np.testing.assert_array_equal(copies[0], copies[2])
    np.testing.assert_array_equal(exc.copy, copies[0])
    assert exc.copy.mean() == pytest.approx(10e-9, rel=1e-9)
    assert np.sqrt(np.mean((exc.copy - 10e-9) ** 2)) == pytest.approx(2e-9, rel=1e-9)
    assert exc.z_d.min() > 0.5e-9


def test_design_excitation_is_deterministic_and_seeded():
    a = design_excitation(duration=0.5, seed=4)
    b = design_excitation(duration=0.5, seed=4)
    c = design_excitation(duration=0.5, seed=5)
    np.testing.assert_array_equal(a.z_d, b.z_d)
    assert not np.array_equal(a.z_d, c.z_d)


def _numbers_after(text: str, phrase: str) -> float:
    m = re.search(re.escape(phrase) + r" ([0-9.]+)", text)
    assert m, f"{phrase!r} not in {text!r}"
    return float(m.group(1))


def test_contact_loss_raises_with_the_needed_change():
    kw = dict(duration=0.5, rms=2e-9, normal_load=4e-9, seed=1, min_deflection=0.5e-9)
    with pytest.raises(ValueError, match="leave the surface") as info:
        design_excitation(**kw)
    msg = str(info.value)
    more_load = _numbers_after(msg, "Raise normal_load by more than") * 1e-9
    factor = _numbers_after(msg, "lower rms by a factor below")
    # the stated changes are sufficient (just beyond them) and necessary (just short of them)
    design_excitation(**{**kw, "normal_load": kw["normal_load"] + more_load + 2e-12})
    design_excitation(**{**kw, "rms": kw["rms"] * factor * 0.999})
    with pytest.raises(ValueError):
        design_excitation(**{**kw, "normal_load": kw["normal_load"] + more_load - 2e-12})
    with pytest.raises(ValueError):
        design_excitation(**{**kw, "rms": kw["rms"] * factor * 1.001})


def test_contact_loss_without_rms_remedy_when_load_below_margin():
    with pytest.raises(ValueError, match="no rms reduction helps"):
        design_excitation(duration=0.5, normal_load=0.3e-9, min_deflection=0.5e-9)


def test_plain_random_phases_come_closer_to_pull_off():
    shaped = design_excitation(duration=0.5, seed=2)
    plain = design_excitation(duration=0.5, seed=2, crest_factor=None, min_deflection=-1.0)
    assert shaped.z_d.min() > plain.z_d.min()
    assert shaped.z_d.min() >= 10e-9 - 3.0 * 2e-9 * 1.001


@pytest.mark.parametrize(("n", "nper", "overlap"),
                         [(100_000, 4096, None), (100_001, 4097, None), (5000, 256, 100),
                          (3000, 3000, None), (77_777, 1000, 0)])
def test_welch_spectra_are_scipys(n, nper, overlap):
    """Against scipy.signal.welch and csd with the same defaults (Hann, mean removed, density
    scaling, one-sided), even and odd segments, any overlap."""
    from scipy import signal

    rng = np.random.default_rng(n)
    x = 3e-9 + 1e-10 * rng.standard_normal(n)
    y = np.convolve(x, [1.0, 0.5, -0.2], "same") + 1e-11 * rng.standard_normal(n)
    ref = dict(fs=FS, window="hann", nperseg=nper, detrend="constant",
               noverlap=nper // 2 if overlap is None else overlap)
    f, p = welch_psd(x, sample_rate=FS, segment_length=nper, overlap=overlap)
    rf, rp = signal.welch(x, scaling="density", **ref)
    np.testing.assert_array_equal(f, rf)
    np.testing.assert_allclose(p, rp, rtol=1e-12)
    f, c = welch_csd(x, y, sample_rate=FS, segment_length=nper, overlap=overlap)
    _, rc = signal.csd(x, y, **ref)
    np.testing.assert_allclose(c, rc, rtol=0, atol=1e-12 * np.abs(rc).max())


def test_welch_psd_of_white_noise_is_its_variance_over_the_band():
    """Parseval: white noise of variance s^2 has the one-sided density 2 s^2 / fs."""
    x = 2.0 * np.random.default_rng(3).standard_normal(400_000)
    _, p = welch_psd(x, sample_rate=FS, segment_length=1024)
    assert np.mean(p[1:-1]) == pytest.approx(2 * 4.0 / FS, rel=0.01)


def test_welch_bad_arguments_are_errors():
    x = np.zeros(100)
    for kw in (dict(segment_length=101), dict(segment_length=1), dict(segment_length=10,
               overlap=10), dict(segment_length=10, sample_rate=0.0)):
        with pytest.raises(ValueError):
            welch_psd(x, **{"sample_rate": FS, **kw})
    with pytest.raises(ValueError):
        welch_csd(x, np.zeros(99), sample_rate=FS, segment_length=10)

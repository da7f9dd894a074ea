"""Calibration numerics against the emulator's truth: thermal k, invols, contact point."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import firmware_sim
from spmdaq.calibration import (
    BOLTZMANN,
    BUTT_JASCHKE_OPTICAL_LEVER,
    contact_point,
    default_thermal_band,
    drift_interpolated_contact,
    extension_start,
    force_curve_waveform,
    invols_from_force_curve,
    sho_mean_square,
    sho_psd,
    thermal_spring_constant,
)
from spmdaq.calibration.sensitivity import _smooth_ramp
from spmdaq.calibration.thermal import _fit_sho
from spmdaq.measure.config import load_measure_config

# The numerics are checked on the seed's idealisation (no AI filter, no adhesion, paraboloid);
# the realistic default bench's thermal fit through its AI filter has its own test below.
REALISTIC = firmware_sim.load_config()
BASE = firmware_sim.config.parse_config(
    load_measure_config(Path(firmware_sim.__file__).parent / "configs" / "seed_ideal.toml")[1])
STIFF_PDMS = {"samples.pdms.J0": 3e-6, "samples.pdms.Ji": [-0.5e-6, -0.4e-6, -0.4e-6, -0.6e-6]}
OTHER_CANTILEVER = {"cantilever.spring_constant": 0.2, "cantilever.invols_nm_per_volt": 60.0}


def _config(**dotted):
    return BASE.replace(**dotted)


# --------------------------------------------------------------------------------------------
# Thermal noise


def _free_deflection(cfg, seconds=4.0):
    """Deflection (m) of the free cantilever with the sample pulled away at -2 V."""
    fs = cfg["daq.sample_rate"]
    settle = int(0.05 * fs)
    ao = np.full(settle + int(seconds * fs), -2.0)
    ao[:settle // 2] = -2.0 * _smooth_ramp(settle // 2, 0.5)
    res = firmware_sim.simulate(cfg, ao, site="sapphire")
    assert np.all(res.force[settle:] == 0.0), "the tip must be free"
    return res.deflection[settle:] * cfg["cantilever.invols_nm_per_volt"] * 1e-9


@pytest.mark.parametrize("overrides", [
    {},
    {"noise.deflection_rms": 3 * BASE["noise.deflection_rms"], "noise.seed": 1},
    {"cantilever.spring_constant": 0.2, "noise.seed": 2},
    {"cantilever.invols_nm_per_volt": 60.0, "noise.seed": 3},
    {"cantilever.free_resonance_hz": 15000.0, "cantilever.quality_factor": 50.0,
     "noise.seed": 4},
], ids=["default", "3x-sensor-noise", "k0.2", "invols60", "15kHz-Q50"])
def test_thermal_spring_constant_matches_emulator(overrides):
    cfg = _config(**overrides)
    d = _free_deflection(cfg)
    fit = thermal_spring_constant(d, cfg["daq.sample_rate"], cfg["cantilever.temperature"])
    assert fit.spring_constant == pytest.approx(cfg["cantilever.spring_constant"], rel=0.05)
    assert fit.resonance_hz == pytest.approx(cfg["cantilever.free_resonance_hz"], rel=0.02)
    assert fit.quality_factor == pytest.approx(cfg["cantilever.quality_factor"], rel=0.15)
    # the white floor is the sensor noise (one-sided 2 sigma^2 / fs) plus ADC quantisation
    # (lsb^2 / 12), and the fitted floor also takes up the aliased thermal tail that the
    # continuous SHO model leaves out near Nyquist: +19 % at 10 kHz, +37 % at 15 kHz here
    fs = cfg["daq.sample_rate"]
    sensor = 2 * cfg["noise.deflection_rms"] ** 2 / fs
    lsb_m = 20.0 / 2**16 * cfg["cantilever.invols_nm_per_volt"] * 1e-9
    quant = 2 * lsb_m**2 / 12 / fs
    alias = 0.30 if cfg["cantilever.free_resonance_hz"] <= 10e3 else 0.45
    assert 0.95 < fit.white_noise_psd / (sensor + quant) < 1 + alias
    # the thermal mean square is the data's variance less the white floor's share
    # (floor x fs / 2), read off the samples, not from the fitted k
    assert fit.mean_square == pytest.approx(np.var(d) - fit.white_noise_psd * fs / 2, rel=0.02)
    assert fit.n_averages > 50
    assert fit.freq_hz.shape == fit.psd.shape == fit.model_psd.shape
    assert fit.band[0] <= fit.freq_hz[0] and fit.freq_hz[-1] <= fit.band[1]
    # the model follows the data across the band (log misfit of an averaged periodogram)
    assert np.sqrt(np.mean(np.log(fit.psd / fit.model_psd) ** 2)) < 0.3


def test_thermal_correction_factor_and_band_override():
    cfg = _config(**{"noise.seed": 5})
    d = _free_deflection(cfg, seconds=2.0)
    fs, temp = cfg["daq.sample_rate"], cfg["cantilever.temperature"]
    plain = thermal_spring_constant(d, fs, temp)
    bj = thermal_spring_constant(d, fs, temp, correction=BUTT_JASCHKE_OPTICAL_LEVER)
    assert bj.spring_constant == pytest.approx(0.817 * plain.spring_constant, rel=1e-12)
    assert bj.correction == 0.817
    narrow = thermal_spring_constant(d, fs, temp, band=(6e3, 14e3), segment_length=2048)
    assert narrow.band == (6e3, 14e3) and narrow.segment_length == 2048
    assert narrow.spring_constant == pytest.approx(cfg["cantilever.spring_constant"], rel=0.08)
    # the temperature enters linearly
    hot = thermal_spring_constant(d, fs, 2 * temp)
    assert hot.spring_constant == pytest.approx(2 * plain.spring_constant, rel=1e-12)


def test_sho_fit_exact_and_aliasing_bias_at_defaults():
    fs, f0, q = 50e3, 10e3, 20.0
    mean_square = BOLTZMANN * 295.0 / 0.065
    amp = 2 * mean_square * f0**3 / (np.pi * q)
    assert sho_mean_square(amp, f0, q) == pytest.approx(mean_square, rel=1e-12)
    white = 2 * (2e-11) ** 2 / fs
    f = np.arange(1, 2049) * fs / 4096
    lo, hi = default_thermal_band(f0, fs)
    assert (lo, hi) == (3e3, 22.5e3)
    sel = (f >= lo) & (f <= hi)
    exact = sho_psd(f, amp, f0, q, white)
    a, fr, qq, b = _fit_sho(f[sel], exact[sel], 1.05 * f0, 0.6 * q, 3 * white)
    assert (fr, qq) == (pytest.approx(f0, rel=1e-6), pytest.approx(q, rel=1e-6))
    assert sho_mean_square(a, fr, qq) == pytest.approx(mean_square, rel=1e-6)
    assert b == pytest.approx(white, rel=1e-4)
    # a sampled process has the aliased spectrum sum_n S(f + n fs); at the defaults it moves
    # k by < 0.1 % (docs/calibration.md quotes 0.07 %), so the continuous model is adequate
    aliased = sum(sho_psd(np.abs(f + n * fs), amp, f0, q) for n in range(-200, 201)) + white
    assert np.max(aliased / exact - 1) > 0.05  # the folding is visible near Nyquist ...
    a, fr, qq, b = _fit_sho(f[sel], aliased[sel], f0, q, white)
    k_bias = mean_square / sho_mean_square(a, fr, qq) - 1
    assert 0 < abs(k_bias) < 1e-3  # ... but not in k
    assert qq == pytest.approx(q, rel=0.02)


def test_thermal_rejects_bad_input():
    rng = np.random.default_rng(0)
    x = rng.normal(size=4096)
    with pytest.raises(ValueError, match="temperature"):
        thermal_spring_constant(x, 50e3, 0.0)
    with pytest.raises(ValueError, match="sample_rate"):
        thermal_spring_constant(x, -1.0, 295.0)
    with pytest.raises(ValueError, match="band"):
        thermal_spring_constant(x, 50e3, 295.0, band=(1e3, 30e3))
    with pytest.raises(ValueError, match="constant"):
        thermal_spring_constant(np.zeros(4096), 50e3, 295.0)
    with pytest.raises(ValueError, match="one-dimensional"):
        thermal_spring_constant(x[:100], 50e3, 295.0)


# --------------------------------------------------------------------------------------------
# Force-curve waveform


def test_force_curve_waveform_shape():
    fs = 50e3
    w = force_curve_waveform(fs, retract_volts=3.0, duration=0.2)
    assert w.size == 10000 and w[0] == 0.0 and w[-1] == 0.0
    i = extension_start(w)
    assert w[i] == -3.0 and i == 5000
    assert np.all(np.diff(w[:i + 1]) <= 0) and np.all(np.diff(w[i:]) >= 0)
    # linear in the middle of each ramp, smooth corners: no step in the velocity anywhere
    v = np.diff(w)
    assert np.allclose(v[1000:4000], v[2000], rtol=1e-9)
    assert np.max(np.abs(np.diff(v))) < 0.05 * abs(v[2000])
    assert abs(v[0]) < 1e-3 * abs(v[2000]) and abs(v[-1]) < 1e-3 * abs(v[2000])
    # extension_start for a padded, offset waveform plus the AI latency
    played = np.concatenate([np.zeros(300), 2.0 + w])
    assert extension_start(played, latency_samples=2) == 300 + 5000 + 2
    with pytest.raises(ValueError, match="retract_volts"):
        force_curve_waveform(fs, retract_volts=0.0, duration=0.2)


def _force_curve(cfg, site, *, offset=2.0, retract=4.0, duration=0.2):
    """Press to `offset` volts from the touching start, then one force curve around it.
    Returns (z m, deflection V, truth contact z m) of the extension half."""
    fs = cfg["daq.sample_rate"]
    pre = offset * _smooth_ramp(int(0.02 * fs), 0.5)
    ao = np.concatenate([pre, np.full(int(0.01 * fs), offset),
                         offset + force_curve_waveform(fs, retract_volts=retract,
                                                       duration=duration)])
    res = firmware_sim.simulate(cfg, ao, site=site)
    i0 = extension_start(ao, latency_samples=res.latency_samples)
    force = res.force[i0:]
    assert force[0] == 0.0 and force[-1] > 0.0, "the curve must leave and regain contact"
    truth = res.z_piezo[i0 + int(np.argmax(force > 0))]
    z = res.z_sensor[i0:] * cfg["piezo.z_sensor_nm_per_volt"] * 1e-9
    return z, res.deflection[i0:], truth


# --------------------------------------------------------------------------------------------
# Invols and contact on sapphire


@pytest.mark.parametrize("overrides", [{}, OTHER_CANTILEVER], ids=["default", "k0.2-invols60"])
def test_invols_and_contact_on_sapphire(overrides):
    cfg = _config(**overrides)
    z, volts, truth = _force_curve(cfg, "sapphire")
    fit = invols_from_force_curve(z, volts)
    assert fit.invols_nm_per_volt == pytest.approx(cfg["cantilever.invols_nm_per_volt"],
                                                   rel=0.01)
    assert abs(fit.contact_z - truth) < 0.5e-9
    assert fit.r2 > 0.9999 and fit.n_points > 500
    defl = volts * cfg["cantilever.invols_nm_per_volt"] * 1e-9
    for model in ("linear", "auto"):
        c = contact_point(z, defl, model=model)
        assert c.model == "linear"
        assert abs(c.contact_z - truth) < 0.5e-9
        assert c.coefficient == pytest.approx(1.0, rel=0.01)  # slope 1 in metres
        assert abs(c.baseline_offset) < 0.1e-9


@pytest.mark.parametrize("overrides", [{}, {"cantilever.spring_constant": 0.2, "noise.seed": 2}],
                         ids=["default", "k0.2"])
def test_thermal_fit_through_the_realistic_ai_filter(overrides):
    """The default bench reads the deflection through a 20 kHz 4th-order Butterworth: told the
    corner, the fit still finds the configured k, f0 and Q (the host knows its DAQ's filter)."""
    cfg = REALISTIC.replace(**overrides)
    assert cfg["daq.ai_filter_hz"] > 0
    d = _free_deflection(cfg)
    # the default lever is a beam read by an optical lever: its first mode wants Butt &
    # Jaschke's 0.817 with the static sensitivity (a point-mass lever: 1)
    beam = cfg["cantilever.model"] == "beam"
    fit = thermal_spring_constant(d, cfg["daq.sample_rate"], cfg["cantilever.temperature"],
                                  ai_filter_hz=cfg["daq.ai_filter_hz"],
                                  correction=BUTT_JASCHKE_OPTICAL_LEVER if beam else 1.0)
    assert fit.spring_constant == pytest.approx(cfg["cantilever.spring_constant"], rel=0.05)
    assert fit.resonance_hz == pytest.approx(cfg["cantilever.free_resonance_hz"], rel=0.02)
    assert fit.quality_factor == pytest.approx(cfg["cantilever.quality_factor"], rel=0.15)


# --------------------------------------------------------------------------------------------
# Contact point on PDMS


@pytest.mark.parametrize("overrides", [{}, STIFF_PDMS], ids=["seed-pdms", "stiff-pdms"])
def test_contact_point_on_pdms(overrides):
    cfg = _config(**overrides)
    z, volts, truth = _force_curve(cfg, "pdms", duration=0.4)
    defl = volts * cfg["cantilever.invols_nm_per_volt"] * 1e-9
    hertz = contact_point(z, defl)
    assert hertz.model == "hertz" and hertz.exponent == 1.5
    assert abs(hertz.contact_z - truth) < 2e-9
    power = contact_point(z, defl, model="power")
    assert abs(power.contact_z - truth) < 1e-9
    assert 1.2 < power.exponent < 1.5  # viscoelastic: sub-Hertzian onset at finite speed
    auto = contact_point(z, defl, model="auto")
    assert auto.model == "hertz"
    assert auto.model_rms["hertz"] < auto.model_rms["linear"]
    lo, hi = hertz.fit_range
    assert lo < hertz.contact_z < hi


def test_contact_point_recovers_synthetic_hertz_with_tilted_baseline():
    rng = np.random.default_rng(1)
    z = np.linspace(-100e-9, 60e-9, 8000)
    zc, a = 7.3e-9, 4000.0  # a in m^-0.5: d = a (z - zc - d)^1.5
    x = np.maximum(z - zc, 0.0)
    d = np.zeros_like(z)
    for _ in range(200):  # fixed point of d = a (x - d)^1.5 (a contraction here)
        d = a * np.maximum(x - d, 0.0) ** 1.5
    tilt = 0.4e-9 + 0.01 * z
    noisy = d + tilt + rng.normal(scale=np.where(z < zc, 0.2e-9, 0.02e-9))
    fit = contact_point(z, noisy, baseline_slope=True)
    assert abs(fit.contact_z - zc) < 0.3e-9
    assert fit.coefficient == pytest.approx(a, rel=0.05)
    assert fit.baseline_slope == pytest.approx(0.01, abs=0.002)
    # without the slope the tilt is read as contact and the answer is off
    flat = contact_point(z, noisy, baseline_slope=False)
    assert abs(flat.contact_z - zc) > abs(fit.contact_z - zc)
    # unsorted input gives the same answer
    perm = rng.permutation(z.size)
    again = contact_point(z[perm], noisy[perm], baseline_slope=True)
    assert again.contact_z == pytest.approx(fit.contact_z, abs=1e-15)


@pytest.mark.parametrize("corrected", [False, True])
@pytest.mark.parametrize("step", [False, True])
def test_batched_onset_profile_equals_the_per_point_least_squares(corrected, step):
    """The grid profile of the contact search (`_onset_rss_grid`, normal equations over all
    contact positions at once) against numpy's lstsq per position (`_onset_rss`), on a
    snapping Hertz onset with noise: RSS to 1e-9 relative, the same grid minimum; and the
    refinements' single-position form (`_onset_rss_at`) likewise."""
    from spmdaq.calibration.contact_point import _onset_lsq, _onset_rss_at, _onset_rss_grid

    rng = np.random.default_rng(5)
    z = np.linspace(-60e-9, 40e-9, 3000)
    x = np.clip(z, 0.0, None)
    grid = np.linspace(-30e-9, 30e-9, 150)
    stepped = 0
    # a steep (metres of deflection per m^1.5 ~ 3e4) and a shallow onset: with the shallow one
    # numpy's lstsq drops the onset column as numerically rank-deficient at some positions
    for scale in (3e4, 3e-4):
        d = scale * x**1.5 - 0.4e-9 * (z > 0) + 0.05e-9 * rng.standard_normal(z.size)
        for n in (1.0, 1.5, 2.2):
            batch = _onset_rss_grid(z, d, grid, n, corrected, step)
            fits = [_onset_lsq(z, d, g, n, corrected, step) for g in grid]
            single = np.array([f[0] for f in fits])
            stepped += sum(f[2] > 0 for f in fits)
            np.testing.assert_allclose(batch, single, rtol=1e-9, atol=0.0)
            assert int(np.argmin(batch)) == int(np.argmin(single))
            base = z - d if corrected else z
            at = np.array([_onset_rss_at(base, d, g, n, step) for g in grid])
            np.testing.assert_allclose(at, single, rtol=1e-9, atol=0.0)
    assert (stepped > 0) == step  # the stepped fit is taken where it is asked for


def test_contact_point_rejects_bad_input():
    z = np.linspace(0, 1e-7, 1000)
    noise = np.random.default_rng(2).normal(scale=1e-10, size=z.size)
    with pytest.raises(ValueError, match="no contact"):
        contact_point(z, noise)
    with pytest.raises(ValueError, match="model"):
        contact_point(z, noise, model="jkr")
    with pytest.raises(ValueError, match="equal length"):
        contact_point(z, noise[:-1])
    with pytest.raises(ValueError, match="fit_fraction"):
        invols_from_force_curve(z, noise, fit_fraction=(0.9, 0.2))


def _hertz_curve(zc: float, rng) -> tuple[np.ndarray, np.ndarray]:
    z = np.linspace(-100e-9, 60e-9, 6000)
    x = np.maximum(z - zc, 0.0)
    h = x.copy()  # indentation: Newton on h + a h^1.5 = x (d = a h^1.5, a = 4000 m^-0.5)
    for _ in range(60):
        h = np.maximum(h - (h + 4000.0 * h**1.5 - x) / (1 + 6000.0 * np.sqrt(h)), 0.0)
    return z, 4000.0 * h**1.5 + rng.normal(scale=0.02e-9, size=z.size)


def test_contact_interpolated_for_the_drift_between_two_curves():
    """A surface rising at 0.05 nm/s: the contact at the capture lies between the curve
    before and the one after, in proportion to time (counters at 50 kS/s)."""
    rng = np.random.default_rng(5)
    rate, fs = 0.05e-9, 50e3
    t_b, t_a, t_mid = 1_000_000, 12_000_000, 11_500_000  # the capture ends just before
    zc = {t: 7.3e-9 - rate * t / fs for t in (t_b, t_a, t_mid)}  # contact met earlier
    fits = {}
    for t in (t_b, t_a):
        z, d = _hertz_curve(zc[t], rng)
        fits[t] = (t, contact_point(z, d).contact_z, 0.1e-9)
    got, std = drift_interpolated_contact(fits[t_b], fits[t_a], t_mid)
    assert abs(got - zc[t_mid]) < 0.3e-9
    # the curve before alone (what the host did before) is off by the 10.5 nm of drift
    assert abs(fits[t_b][1] - zc[t_mid]) > 10e-9
    # the std: the fits' weighted plus 10 % of the shift from the nearer curve
    w = (t_mid - t_b) / (t_a - t_b)
    shift = (1 - w) * abs(fits[t_a][1] - fits[t_b][1])
    assert std == pytest.approx(np.sqrt(((1 - w) * 0.1e-9) ** 2 + (w * 0.1e-9) ** 2
                                        + (0.1 * shift) ** 2), rel=1e-9)
    # unknown times: the curve after, with 10 % of the whole difference as its uncertainty
    z2, s2 = drift_interpolated_contact((-1, fits[t_b][1], 0.1e-9), fits[t_a], t_mid)
    assert z2 == fits[t_a][1]
    assert s2 == pytest.approx(np.hypot(0.1e-9, 0.1 * (fits[t_a][1] - fits[t_b][1])))
    with pytest.raises(ValueError, match="not finite"):
        drift_interpolated_contact((0, float("nan"), 0.0), fits[t_a], t_mid)


# --------------------------------------------------------------------------------------------
# End to end: the host calibrates what it measures, never falls back silently


OTHER_PROBE = """
[cantilever]
spring_constant = 0.09
invols_nm_per_volt = 70.0
tip_radius = 75e-9
[analysis]
tip_radius = 75e-9
[excitation]
duration = 1.0
[calibration]
thermal_duration = 8.0
"""


def test_measure_calibrates_a_probe_unlike_the_configured_one(tmp_path):
    """A cantilever of 0.09 N/m and 70 nm/V with a 75 nm tip (the operator's imaged radius is
    configured; k and invols are not): `spmdaq measure` must report calibrated values near
    the probe's, and moduli of the seed's PDMS table. A run that fell back to the configured
    0.065 N/m / 85 nm/V (calibration skipped or bypassed) is 28 % / 21 % off and fails here."""
    import json
    import subprocess
    import sys

    cfg = tmp_path / "probe.toml"
    cfg.write_text(OTHER_PROBE)
    out = tmp_path / "out.json"
    proc = subprocess.run([sys.executable, "-m", "spmdaq", "measure", "--config", str(cfg),
                           "--out", str(tmp_path / "run.h5"), "--json", str(out)],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    r = json.loads(out.read_text())
    c = r["calibration"]
    print(f"calibration {c}; moduli {r['moduli']}")
    assert c["source"] == "calibrated"
    from spmdaq.record import open_record

    with open_record(r["record"]) as rec:  # this probe as built (firmware_sim.variation)
        true = rec.json("emulator_truth", "as_built")["cantilever"]
    assert c["spring_constant"] == pytest.approx(true["spring_constant"], rel=0.05)
    assert c["invols_nm_per_volt"] == pytest.approx(true["invols_nm_per_volt"], rel=0.02)
    j0, ji = 9.11e-6, [-2.08e-6, -1.53e-6, -1.51e-6, -2.37e-6]  # the emulated PDMS
    # 1/J(inf) of this 1 s excitation reads 5-9 % low on the as-built bench since the force
    # curve after the PDMS capture (issue 21, open: the extra curve changes the piezo's drive
    # history before the sapphire capture); a bypassed calibration is 21-28 % off
    assert r["moduli"]["relaxed"] == pytest.approx(1 / j0, rel=0.10)
    assert r["moduli"]["instantaneous"] == pytest.approx(1 / (j0 + sum(ji)), rel=0.05)
    # and the terminal ends with that result (spmdaq/measure/view.py)
    shown = proc.stdout.strip().splitlines()
    assert shown[-1] == f"  record  {tmp_path / 'run.h5'}"
    assert any(ln.startswith("  instantaneous modulus 1/J(0)  ") and " ± " in ln for ln in shown)
    assert any(ln.startswith("  relaxed modulus 1/J(inf)      ") and " ± " in ln for ln in shown)
    assert "0/None" not in proc.stderr

"""MIIC inside the drive's limits (issue 22): every drive the learner hands out is playable,
and a target the limits make unreachable ends `drive_limited`.

The plants are linear per-bin responses defined here (a resonance times a notch); the limits
are checked independently of spmdaq.miic: in floating point by hand, and in AO codes by the
target's own check (`spmdaq.protocol.messages.first_limit_violation`). The projection is
compared with a general-purpose constrained solver (scipy's SLSQP) on a small case.
"""

import numpy as np
import pytest
from scipy.optimize import minimize

from spmdaq.miic import (
    DriveLimitError,
    DriveLimits,
    MiicLearner,
    Verdict,
    bin_diagnostics,
    project_drive,
)
from spmdaq.protocol.messages import Limits, first_limit_violation, volts_to_code
from spmdaq.signals import band_limited_white_noise

FS = 50e3
CUTOFF = 4500.0
N = 10_000
CODE = 20.0 / 2**16  # one code of the +/-10 V, 16-bit AO
F_NOTCH = 4000.0


def notch_plant(n=N):
    """m/V per rfft bin: 50 nm/V, a 3 kHz resonance (damping 0.05) and a notch at 4 kHz
    (zeros of damping 0.02): near 4 kHz a target needs ~25x the drive of elsewhere."""
    f = np.fft.rfftfreq(n, 1.0 / FS)
    s = 2j * np.pi * f
    wn, wz = 2 * np.pi * 3.0e3, 2 * np.pi * F_NOTCH
    resonance = wn**2 / (s**2 + 2 * 0.05 * wn * s + wn**2)
    notch = (s**2 + 2 * 0.02 * wz * s + wz**2) / (s**2 + 2 * 0.7 * wz * s + wz**2)
    return f, 50e-9 * resonance * notch


def play(u_copy, g, copies=3):
    """Periodic steady state of the linear plant, all copies (m)."""
    z = np.fft.irfft(g * np.fft.rfft(u_copy), n=u_copy.size)
    return np.tile(z, copies)


def desired(n=N, seed=2):
    return 10e-9 + band_limited_white_noise(n, FS, CUTOFF, 2e-9, seed=seed)


def ideal_drive(zd, g):
    """z_d / G on the in-band bins and DC (V): what tracking z_d exactly takes."""
    f = np.fft.rfftfreq(zd.size, 1.0 / FS)
    spec = np.fft.rfft(zd)
    u = np.where(f <= CUTOFF, spec / g, 0.0)
    return np.fft.irfft(u, n=zd.size)


def periodic_steps(u):
    return np.abs(np.diff(np.concatenate([u, u[:1]])))


def assert_playable(u, lo, hi, slew, copies=3):
    """By hand, and as the target checks the AO codes of the tiled copies."""
    assert u.min() >= lo and u.max() <= hi
    assert periodic_steps(u).max() <= slew
    codes = volts_to_code(np.tile(u, copies), -10.0, 10.0, 16)
    assert first_limit_violation(codes, Limits(lo, hi, slew, 8.0), (-10.0, 10.0)) is None


def run(learner, g, trials=12):
    drives = [learner.first_input()]
    steps = []
    for _ in range(trials):
        step = learner.update(play(drives[-1], g))
        steps.append(step)
        if step.done:
            break
        drives.append(step.next_input)
    return drives, steps


def in_band_error(u, zd, g):
    """In-band relative RMS error of the plant's output for drive u (independent metric)."""
    f = np.fft.rfftfreq(zd.size, 1.0 / FS)
    band = (f > 0) & (f <= CUTOFF)
    err = np.fft.rfft(play(u, g, 1)) - np.fft.rfft(zd)
    ref = np.fft.rfft(zd - zd.mean())
    return float(np.sqrt(np.sum(np.abs(err[band]) ** 2) / np.sum(np.abs(ref[band]) ** 2)))


@pytest.fixture(scope="module")
def setup():
    f, g = notch_plant()
    zd = desired()
    u_ideal = ideal_drive(zd, g)
    slew = 0.5 * periodic_steps(u_ideal).max()  # the ideal drive needs twice the slew
    return f, g, zd, u_ideal, slew


def learner_for(zd, slew, **kw):
    return MiicLearner(zd, sample_rate=FS, cutoff_hz=CUTOFF, alpha=1.0 / 50e-9, dc_input=0.2,
                       ao_limits=(-10.0, 10.0), limits=DriveLimits(-10.0, 10.0, slew, CODE),
                       max_iterations=10, **kw)


def test_unreachable_target_stops_drive_limited_with_every_drive_inside(setup):
    f, g, zd, u_ideal, slew = setup
    learner = learner_for(zd, slew)
    drives, steps = run(learner, g)
    final = steps[-1]
    assert final.verdict is Verdict.DRIVE_LIMITED
    for u in [*drives, learner.best_input]:
        assert_playable(u, -10.0, 10.0, slew)
    # it cannot reach z_d, but it reaches what the limits let its drive reach
    assert final.metrics.in_band > 0.01 and final.reachable_error <= 0.01
    assert in_band_error(learner.best_input, zd, g) == pytest.approx(
        learner.best_metrics.in_band, rel=1e-6)
    # the limited bins are where the drive is large: around the notch
    limited = f[final.limited]
    assert limited.size > 0
    assert np.mean(np.abs(limited - F_NOTCH) < 600.0) > 0.8
    assert np.all(final.target_scale[final.limited] < 0.98)
    assert final.headroom is not None and final.headroom.fraction >= 0.0
    rows = bin_diagnostics(final, f, learner.in_band, [0, 3000, 3400, 4600, 4500.1])
    by_band = {r["f_lo"]: r for r in rows}
    assert by_band[3400]["limited"] > by_band[0]["limited"]


def test_per_bin_limits_keep_more_than_scaling_the_whole_drive(setup):
    """Scaling the whole ideal drive to fit leaves an in-band error of exactly 1 - s (the
    output is s z_d); the per-bin projection gives up drive only where the limits bind."""
    _, g, zd, u_ideal, slew = setup
    ac = u_ideal - u_ideal.mean()
    s_global = (slew - 2 * CODE) / periodic_steps(ac).max()  # the range does not bind here
    assert 0.45 < s_global < 0.5
    bins = learner_for(zd, slew)
    run(bins, g)
    glob = learner_for(zd, slew, limit_strategy="global")
    _, steps = run(glob, g)
    assert steps[-1].verdict is Verdict.DRIVE_LIMITED
    assert glob.best_metrics.in_band == pytest.approx(1.0 - s_global, abs=2e-3)
    assert np.allclose(steps[-1].target_scale[glob.in_band], steps[-1].target_scale[1])
    assert bins.best_metrics.in_band < 0.5 * (1.0 - s_global)


def test_range_limit_projects_instead_of_refusing(setup):
    _, g, zd, _, _ = setup
    learner = MiicLearner(zd, sample_rate=FS, cutoff_hz=CUTOFF, alpha=0.5 / 50e-9,
                          dc_input=0.2, ao_limits=(-1.0, 0.22), max_iterations=6)
    drives, steps = run(learner, g)
    for u in drives:
        assert_playable(u, -1.0, 0.22, np.inf)
    assert steps[-1].verdict is Verdict.DRIVE_LIMITED
    assert abs(steps[-1].metrics.dc_error) < 1e-3  # the normal load is kept


def test_a_drive_whose_mean_cannot_be_played_fails_in_one_line(setup):
    _, _, zd, _, _ = setup
    with pytest.raises(DriveLimitError, match="mean 0.2000 V lies outside") as info:
        MiicLearner(zd, sample_rate=FS, cutoff_hz=CUTOFF, alpha=0.5 / 50e-9, dc_input=0.2,
                    ao_limits=(0.3, 1.0))
    assert "\n" not in str(info.value)


def test_inactive_limits_leave_the_learning_unchanged(setup):
    """Limits the drives never reach change nothing: the same drives, bit for bit."""
    _, g, zd, _, _ = setup
    kw = dict(sample_rate=FS, cutoff_hz=CUTOFF, alpha=0.5 / 50e-9, dc_input=0.2,
              ao_limits=(-10.0, 10.0), target_error=1e-4, max_iterations=3)
    free, _ = run(MiicLearner(zd, **kw), g)
    held, steps = run(MiicLearner(zd, limits=DriveLimits(-10.0, 10.0, 1.0, CODE), **kw), g)
    assert len(free) == len(held)
    for a, b in zip(free, held, strict=True):
        np.testing.assert_array_equal(a, b)
    assert not any(s.projected for s in steps) and not any(s.drive_limited for s in steps)


def _reference_projection(u, lo, hi, slew, nbins, weights):
    """The weighted nearest band-limited drive by scipy's SLSQP on the Fourier
    coefficients c (DC, cos and sin of bins 1..nbins) with linear range and slew rows: the
    cost sum_k w_k |X_k - U_k|^2 written as |A c - b|^2 (exact gradient and Hessian)."""
    n = u.size
    t = np.arange(n)
    cols = [np.ones(n)]
    for k in range(1, nbins + 1):
        cols += [np.cos(2 * np.pi * k * t / n), np.sin(2 * np.pi * k * t / n)]
    basis = np.stack(cols, axis=1)
    spec = np.fft.rfft(u)[:nbins + 1]
    # X_0 = n c_0; X_k = (n / 2)(a_k - i b_k): real and imaginary rows, sqrt(w) weighted
    rows, rhs = [np.sqrt(weights[0]) * n * np.eye(2 * nbins + 1)[0]], [np.sqrt(weights[0])
                                                                        * spec[0].real]
    for k in range(1, nbins + 1):
        e = np.eye(2 * nbins + 1)
        rows += [np.sqrt(weights[k]) * 0.5 * n * e[2 * k - 1],
                 -np.sqrt(weights[k]) * 0.5 * n * e[2 * k]]
        rhs += [np.sqrt(weights[k]) * spec[k].real, np.sqrt(weights[k]) * spec[k].imag]
    a_cost, b_cost = np.array(rows) / n, np.array(rhs) / n  # cost / n^2: SLSQP's scale

    def cost(c):
        r = a_cost @ c - b_cost
        return float(r @ r) * n**2

    diff = np.roll(np.eye(n), -1, axis=0) - np.eye(n)  # x[i+1] - x[i], periodic
    a = np.vstack([basis, diff @ basis])
    lb = np.concatenate([np.full(n, lo), np.full(n, -slew)])
    ub = np.concatenate([np.full(n, hi), np.full(n, slew)])
    c0 = np.zeros(2 * nbins + 1)
    c0[0] = 0.5 * (lo + hi)
    res = minimize(lambda c: cost(c) / n**2, c0, method="SLSQP",
                   jac=lambda c: 2.0 * a_cost.T @ (a_cost @ c - b_cost),
                   constraints=[{"type": "ineq", "fun": lambda c: a @ c - lb, "jac": lambda c: a},
                                {"type": "ineq", "fun": lambda c: ub - a @ c,
                                 "jac": lambda c: -a}],
                   options={"ftol": 1e-13, "maxiter": 2000})
    assert res.success, res.message
    return basis @ res.x, cost(res.x)


@pytest.mark.parametrize("weighted", [False, True])
def test_projection_is_the_nearest_band_limited_drive_inside(weighted):
    n, nbins = 48, 8
    rng = np.random.default_rng(5)
    spec = np.zeros(n // 2 + 1, dtype=complex)
    spec[0] = 0.6 * n
    spec[1:nbins + 1] = (rng.normal(size=nbins) + 1j * rng.normal(size=nbins)) * n * 0.35
    u = np.fft.irfft(spec, n=n)
    band = np.zeros(n // 2 + 1, dtype=bool)
    band[:nbins + 1] = True
    lo, hi, slew = -0.8, 1.6, 0.25
    limits = DriveLimits(lo, hi, slew)
    assert limits.violation(u) is not None
    weights = np.ones(band.shape)
    if weighted:
        weights[:nbins + 1] = np.linspace(3.0, 0.2, nbins + 1)
    proj = project_drive(u, limits, band, weights=weights, tighten=0.0, rho=10.0,
                         max_iterations=10000, check_every=10**9)
    x = proj.drive
    assert limits.violation(x) is None
    assert np.max(np.abs(np.fft.rfft(x)[~band])) < 1e-9  # band-limited
    ref, ref_cost = _reference_projection(u, lo, hi, slew, nbins, weights)
    cost = float(np.sum(weights * np.abs(np.fft.rfft(x) - np.fft.rfft(u)) ** 2))
    assert cost == pytest.approx(ref_cost, rel=1e-6)
    assert np.max(np.abs(x - ref)) < 1e-4 * np.ptp(ref)


def test_drive_limits_check_and_headroom_by_hand():
    lim = DriveLimits(-1.0, 2.0, 0.5, resolution=0.01)
    assert lim.inner == (-0.99, 1.99, 0.48)
    u = np.array([0.0, 0.4, 0.8, 0.4])  # periodic steps 0.4, 0.4, 0.4, 0.4
    head = lim.headroom(u)
    assert head.range_v == pytest.approx(0.99)  # min(1.99 - 0.8, 0.0 + 0.99)
    assert head.slew_v_per_sample == pytest.approx(0.08)
    assert head.fraction == pytest.approx(min(0.99 / 1.49, 0.08 / 0.48))
    assert lim.violation(u) is None
    assert "step 3 -> 0" in lim.violation(np.array([0.0, 0.4, 0.8, 0.9]))  # the wrap, 0.9 V
    assert "outside" in lim.violation(np.array([0.0, 1.995]))
    with pytest.raises(ValueError):
        DriveLimits(1.0, 1.0)
    with pytest.raises(ValueError):
        DriveLimits(-1.0, 1.0, slew=0.01, resolution=0.01)


def test_the_plan_takes_the_targets_limits_and_ao_code():
    """`drive_limits` asks the target (status, IDENTIFY): the tighter of its limits in force
    and the configured ones, and one code of a 12-bit +/-5 V AO."""
    from types import SimpleNamespace

    from spmdaq.backends.base import ChannelSpec
    from spmdaq.plans.broadband import drive_limits

    cfg = {"measure": {"ao_min": -10.0, "ao_max": 10.0, "ao_slew": 1.0}}
    status = SimpleNamespace(limits=Limits(-4.0, 12.0, 0.25, 8.0))
    info = SimpleNamespace(channels=(ChannelSpec(0, "ai", "deflection", 16, ((-10.0, 10.0),)),
                                     ChannelSpec(1, "ao", "piezo", 12, ((-5.0, 5.0),))))
    plan = drive_limits(cfg)
    assert plan.send(None).command == "status"
    assert plan.send(status).command == "identify"
    with pytest.raises(StopIteration) as done:
        plan.send(info)
    lim = done.value.value
    assert (lim.ao_min, lim.ao_max, lim.slew) == (-4.0, 10.0, 0.25)
    assert lim.resolution == pytest.approx(10.0 / 4096)


def test_the_analysis_marks_a_drive_limited_result(tmp_path):
    """/miic/limits in a record becomes the `drive` mark of the analysis JSON."""
    from spmdaq.analysis.pipeline import drive_mark, drive_mark_from_record
    from spmdaq.record import RunRecord, open_record

    path = tmp_path / "run.h5"
    rec = RunRecord.create(path, config={"measurement": {}}, seeds={"measure": 0},
                           device={"url": "emu://"}, software_version="test")
    rec.write_arrays("miic/limits", {"frequency": np.array([6090.0, 7000.0, 9200.0]),
                                     "target_scale": np.array([0.9, 0.85, 0.82])},
                     attrs={"drive_limited": True, "in_band_error": 0.0365,
                            "reachable_error": 0.0173})
    rec.finalize()
    with open_record(path) as reader:
        mark = drive_mark_from_record(reader)
    assert mark == {"drive_limited": True, "in_band_error": 0.0365, "reachable_error": 0.0173,
                    "limited_bins": 3, "limited_band_hz": [6090.0, 9200.0]}
    assert drive_mark(False, 0.004, 0.004)["limited_band_hz"] is None


def test_a_live_drive_limited_result_carries_the_same_mark_as_its_record(setup, tmp_path):
    """The analysis JSON of a live measurement (`analyze_result`) marks the limited bins as
    the record's /miic/limits does (`spmdaq analyze`): both come from one `_limits_report`."""
    from spmdaq.analysis.pipeline import drive_mark_from_record, drive_mark_from_result
    from spmdaq.plans.broadband import MeasurementResult, _limits_report
    from spmdaq.record import RunRecord, open_record

    f, g, zd, _, slew = setup
    learner = learner_for(zd, slew)
    _, steps = run(learner, g)
    assert steps[-1].verdict is Verdict.DRIVE_LIMITED
    result = MeasurementResult(calibration=None, excitation=None, miic_steps=steps)
    messages = list(_limits_report(learner, result, learner.limits, str(steps[-1].verdict)))
    (group, arrays), kw = next((m.args, m.kwargs) for m in messages if m.command == "record")
    path = tmp_path / "run.h5"
    rec = RunRecord.create(path, config={"measurement": {}}, seeds={"measure": 0},
                           device={"url": "emu://"}, software_version="test")
    rec.write_arrays(group, arrays, attrs=kw["attrs"])
    rec.finalize()
    with open_record(path) as reader:
        from_record = drive_mark_from_record(reader)
    live = drive_mark_from_result(result)
    assert live == from_record
    # independent of both: the bins this test's plant limits, from the last Step
    limited = f[steps[-1].limited]
    assert live["drive_limited"] is True and live["limited_bins"] == limited.size > 0
    assert live["limited_band_hz"] == [limited.min(), limited.max()]


# --- the measurement's MIIC plan (spmdaq.plans.broadband.learn) on the notch plant ---------


def _learn_on_notch_plant(limits: Limits, rest: float = 10e-9, probe_rms: float = 0.01):
    """Run the `learn` plan against the notch plant (0.2 s copies at 50 kS/s: one copy is
    N samples), in contact with deflection `rest` (m) at 0 V (the normal load, 10 nm, is
    where the approach stopped): every AO waveform the plan asks to play is checked in AO
    codes as the target checks it (range, slew, the step from the held value); the target
    reports `limits` in force. Returns (result, messages, error raised or None)."""
    from types import SimpleNamespace

    from spmdaq.measure.config import load_measure_config
    from spmdaq.plans.broadband import Calibration, MeasurementResult, learn

    cfg, _ = load_measure_config()
    cfg["excitation"]["duration"] = N / FS
    cfg["excitation"]["cutoff_hz"] = CUTOFF
    cfg["miic"]["probe_rms"] = probe_rms
    calib = Calibration(0.065, 85.0, "configured")
    preroll = int(round(cfg["excitation"]["preroll"] * FS))
    copies = cfg["excitation"]["copies"]
    _, g = notch_plant()
    info = SimpleNamespace(channels=[SimpleNamespace(direction="ao", ranges=[(-10.0, 10.0)],
                                                     bits=16)])
    result = MeasurementResult(calibration=calib, excitation=None)
    plan = learn(cfg, calib, result, latency=0)
    messages, reply, held = [], None, 0.0
    try:
        while True:
            m = plan.send(reply)
            messages.append(m)
            reply = None
            if m.command == "run":
                ao = m.args[0]
                codes = volts_to_code(ao, -10.0, 10.0, 16)
                bad = first_limit_violation(codes, limits, (-10.0, 10.0),
                                            previous_code=int(volts_to_code(held, -10, 10, 16)))
                assert bad is None, f"AO sample {bad} ({ao[bad]:.4f} V) breaks {limits}"
                held = float(ao[-1])
                volts = np.zeros(ao.size)
                volts[preroll:preroll + copies * N] = (
                    rest + play(ao[preroll:preroll + N], g, copies)) / calib.invols
                reply = SimpleNamespace(volts={"deflection": volts})
            elif m.command == "status":
                reply = SimpleNamespace(limits=limits)
            elif m.command == "identify":
                reply = info
    except StopIteration:
        return result, messages, None
    except Exception as exc:  # noqa: BLE001 - the caller checks what it was
        return result, messages, exc


def test_the_measurement_plays_only_drives_inside_the_targets_limits(setup):
    """A slew limit in force on the target (its SET_LIMITS, half the slew the ideal drive
    needs) binds: the plan never asks to play a waveform outside it, ends `drive_limited`
    with its record and its warning line, and marks the result."""
    _, g, _, _, slew = setup
    limits = Limits(-10.0, 10.0, slew, 8.0)
    result, messages, error = _learn_on_notch_plant(limits)
    assert error is None
    assert result.miic_verdict == "drive_limited" and result.miic_drive_limited
    runs = [m for m in messages if m.command == "run"]
    assert len(runs) == 1 + len(result.miic_steps)  # the probe, then every trial
    records = {m.args[0]: m for m in messages if m.command == "record"}
    assert "miic/limits" in records
    attrs = records["miic/limits"].kwargs["attrs"]
    assert attrs["drive_limited"] and attrs["ao_slew"] == pytest.approx(slew)
    assert attrs["limited_bins"] == records["miic/limits"].args[1]["frequency"].size > 0
    warnings = [m.args[1] for m in messages if m.command == "progress"
                and m.args[0] == "warning"]
    assert any("MIIC drive-limited" in w and "headroom" in w for w in warnings)
    assert result.miic_in_band_error > 0.01 and result.miic_reachable_error <= 0.01
    assert_playable(result.drive, -10.0, 10.0, slew)


def test_the_measurement_fails_in_one_line_when_no_drive_can_be_played():
    """The target's range (+-50 mV) holds the probe but leaves out the drive's DC: the
    normal load (10 nm) takes 80 mV more than the 6 nm at 0 V. The plan stops with one line
    before playing any trial past the probe."""
    from spmdaq.plans.broadband import MeasurementError

    _, messages, error = _learn_on_notch_plant(Limits(-0.05, 0.05, 1.0, 8.0), rest=6e-9,
                                               probe_rms=0.002)
    assert isinstance(error, MeasurementError), error
    assert str(error).startswith("MIIC cannot play any drive inside the AO limits")
    assert "\n" not in str(error)
    assert sum(m.command == "run" for m in messages) == 1  # the probe only

"""spmdaq.analysis.receding: the host's unilateral viscoelastic contact (MDR) against
independent references: Sneddon's elastic laws (every tip shape), the creep-form relation
while the contact grows (a direct time-domain convolution with J(t)), and Ting's receding
contact for a load-unload ramp on a standard linear solid written in the relaxation form
(an element carries sum E(t - s) dh/ds since it touched, and leaves when that turns
tensile; the edge condition of Ting 1966 / Greenwood 2010), by quadrature here."""

import numpy as np
import pytest

from spmdaq.analysis.prony import SEED_PDMS, PronySeries
from spmdaq.analysis.receding import creep_form_force, receding_bias, ting_force
from spmdaq.contact.geometry import geometry_function

FS, R, NU = 50e3, 57e-9, 0.5


@pytest.mark.parametrize("shape", ["paraboloid", "sphere", "cone", "sphero_cone"])
def test_elastic_material_gives_sneddon_on_loading_and_unloading(shape):
    g = geometry_function(shape, tip_radius=R, tip_half_angle_deg=20.0)
    elastic = PronySeries(9e-6, np.array([0.0]), np.array([1e-3]))
    t = np.arange(20000) / FS
    h = 40e-9 + 6e-9 * np.sin(2 * np.pi * 50 * t) + 2e-9 * np.sin(2 * np.pi * 1300 * t)
    p = ting_force(h, FS, elastic, NU, g)
    np.testing.assert_allclose(p, g(h) / ((1 - NU**2) * 9e-6), rtol=5e-4)


def test_growing_contact_follows_the_creep_form_relation():
    g = geometry_function("paraboloid", tip_radius=R)
    t = np.arange(5000) / FS
    h = 1e-9 + 75e-9 * (t / t[-1]) ** 1.2  # never recedes
    p = ting_force(h, FS, SEED_PDMS, NU, g)
    p0 = g(h[:1])[0] / ((1 - NU**2) * SEED_PDMS.J0)  # the relaxed preload at h(0)
    dp = np.diff(p, prepend=p0)
    for i in range(0, t.size, 500):
        # f(h(t)) = (1 - nu^2) [J(inf) P0 + sum_k J(t - t_k) dP_k], midpoint rule
        rhs = (1 - NU**2) * (SEED_PDMS.J0 * p0 + np.sum(
            SEED_PDMS.creep_compliance(t[i] - t[: i + 1] + 0.5 / FS) * dp[: i + 1]))
        assert rhs == pytest.approx(g(h[i: i + 1])[0], rel=5e-4)


def test_receding_contact_against_ting_by_quadrature():
    """Paraboloid (MDR profile g(x) = x^2 / R), a ramp to h_m in T and back, on a standard
    linear solid J(t) = Jr - (Jr - Jg) exp(-t / tau): relaxation E*(t) = Er + (Eg - Er)
    exp(-t / tau_r), Eg = 1/Jg, Er = 1/Jr, tau_r = tau Jg / Jr (times 1/(1 - nu^2)).
    Element x touches at t_x (h(t_x) = x^2/R) and carries q = int_{t_x}^t E*(t - s) h'(s) ds
    (analytic for the ramp) until it turns tensile; P = 2 int q dx."""
    jg, jr, tau = 1.62e-6, 9.11e-6, 2e-3
    series = PronySeries(jr, np.array([-(jr - jg)]), np.array([tau]))
    eg, er, tau_r = 1 / jg, 1 / jr, tau * jg / jr
    hm, ramp = 80e-9, 10e-3
    v = hm / ramp
    n = int(2 * ramp * FS) + 1
    t = np.arange(n) / FS
    h = np.where(t <= ramp, v * t, hm - v * (t - ramp))
    h[0] = 1e-15
    g = geometry_function("paraboloid", tip_radius=R)
    # the host starts from a relaxed preload at h(0): a vanishing one here
    p = ting_force(h, FS, series, NU, g, n=400)

    def relax_integral(t_now, lo, hi):  # int_lo^hi E*(t_now - s) ds
        return (er * (hi - lo) + (eg - er) * tau_r * (np.exp(-(t_now - hi) / tau_r)
                                                     - np.exp(-(t_now - lo) / tau_r)))

    x = np.linspace(0, np.sqrt(R * hm), 4001)[1:]
    tx = x * x / R / v  # touch times on the loading ramp
    alive = np.ones_like(x, dtype=bool)
    ref = np.zeros(n)
    for i in range(1, n, 25):
        ti = t[i]
        up = np.minimum(ti, ramp)
        q = v * relax_integral(ti, tx, np.maximum(up, tx))
        if ti > ramp:
            q = q - v * relax_integral(ti, ramp, ti)
        q = np.where(tx <= ti, q, 0.0) / (1 - NU**2)
        alive &= q >= 0  # an element that turned tensile has left (and stays out)
        ref[i] = 2 * np.trapezoid(np.where(alive, q, 0.0), x)
    pick = np.arange(1, n, 25)
    pick = pick[ref[pick] > 0.05 * ref.max()]
    np.testing.assert_allclose(p[pick], ref[pick], rtol=0.01, atol=0.003 * ref.max())
    # and the creep-form relation would differ measurably on the way back
    unload = pick[t[pick] > ramp * 1.2]
    lr = creep_form_like_relaxation(t, h, eg, er, tau_r, g)
    assert np.max(np.abs(lr[unload] - ref[unload])) > 0.05 * ref.max()


def creep_form_like_relaxation(t, h, eg, er, tau_r, g):
    """Lee-Radok's relaxation form P = int E*(t - s) d f(h)/ds ds (valid only while the
    contact grows), by a direct sum."""
    f = g(h)
    df = np.diff(f, prepend=0.0)
    out = np.zeros(t.size)
    for i in range(0, t.size, 25):
        e = er + (eg - er) * np.exp(-(t[i] - t[: i + 1]) / tau_r)
        out[i] = np.sum(e * df[: i + 1]) / (1 - NU**2)
    return out


def test_bias_of_the_creep_form_estimator_on_a_broadband_drive():
    """About a static load with a 5 % broadband oscillation the contact recedes on half the
    samples; the creep-form estimator on unilateral-contact data reads |J*| high by ~1 %
    (the issue's independent MDR check: +1.0 % at 1 kHz), and dividing by the bias returns
    the material."""
    from spmdaq.analysis.lee_radok import estimate_complex_compliance_periodic

    g = geometry_function("sphero_cone", tip_radius=R, tip_half_angle_deg=35.0)
    L, copies = 12500, 3
    rng = np.random.default_rng(5)
    freq = np.fft.rfftfreq(L, 1 / FS)
    band = (freq >= 4) & (freq <= 4500)
    spec = np.where(band, rng.standard_normal(freq.size) + 1j * rng.standard_normal(
        freq.size), 0)
    hd = np.fft.irfft(spec, L)
    h = np.tile(76e-9 + hd * 3.8e-9 / hd.std(), copies)
    assert 0.4 < np.mean(np.diff(h) < 0) < 0.6

    def estimate(force, hh):
        sp = estimate_complex_compliance_periodic(force, hh, FS, L, R, NU, band=(4, 4500),
                                                  geometry=g)
        return sp.freq_hz, sp.J

    f, b = receding_bias(h, FS, L, SEED_PDMS, NU, g, estimate)
    mag = np.abs(b)
    assert 1.002 < np.median(mag[(f > 500) & (f < 2000)]) < 1.03
    # the correction makes the estimate on unilateral data the material's J*
    p = ting_force(h, FS, SEED_PDMS, NU, g)[L:]
    f2, j = estimate(p, h[L:])
    truth = SEED_PDMS.complex_compliance(2 * np.pi * f2)
    raw = np.abs(j / truth - 1)
    corrected = np.abs(j / b / truth - 1)
    assert np.median(corrected) < 0.3 * np.median(raw)
    # and the creep-form force itself is what the estimator inverts exactly
    pc = creep_form_force(h[L:], FS, SEED_PDMS, NU, g)
    _, jc = estimate(pc, h[L:])
    assert np.median(np.abs(jc / truth - 1)) < 2e-3


def _elements_by_python(h, g, scale, q0, a, beta, c, j_eff, clamp):
    """The elements' recursion (`spmdaq.analysis.receding` module docstring) as plain
    Python floats, written independently of the compiled kernel."""
    q = [float(v) for v in q0]
    eta = [[0.0] * len(a) for _ in g]
    out = []
    for ht in h:
        total = 0.0
        for j, gj in enumerate(g):
            mem = 0.0
            for i in range(len(a)):
                mem += c[i] * (beta[i] * q[j] - a[i] * eta[j][i])
            qn = (ht - gj - mem) / j_eff
            if clamp and qn < 0.0:
                qn = 0.0
            for i in range(len(a)):
                eta[j][i] = a[i] * eta[j][i] + beta[i] * (qn - q[j])
            q[j] = qn
            total += qn
        out.append(scale * total)
    return np.array(out)


@pytest.mark.parametrize("clamp", [True, False])
def test_compiled_elements_are_the_recursion_to_the_bit(clamp):
    from spmdaq.analysis._mdr_jit import mdr

    rng = np.random.default_rng(11)
    h = 30e-9 + np.cumsum(rng.standard_normal(400)) * 2e-9  # recedes and re-touches
    g = np.sort(rng.uniform(0.0, 45e-9, 7))
    tau = np.array([2.4e-2, 3.1e-3, 5.0e-4, 5.1e-5])
    a = np.exp(-1 / FS / tau)
    beta = tau * (1 - a) * FS
    c = np.array([1.9e-6, 1.5e-6, 1.5e-6, 2.4e-6]) * (1 - NU**2)
    j_eff = 1.62e-6 * (1 - NU**2) + float(np.sum(c * (1 - beta)))
    q0 = np.clip(h[0] - g, 0, None) / 9.11e-6
    got = mdr(h, g, 2 * 3e-9, q0, a, beta, c, j_eff, clamp=clamp)
    ref = _elements_by_python(h, g, 2 * 3e-9, q0, a, beta, c, j_eff, clamp)
    assert np.array_equal(got, ref)  # the same IEEE operations in the same order
    if clamp:  # the case separates: some elements leave (and come back)
        assert not np.array_equal(got, mdr(h, g, 6e-9, q0, a, beta, c, j_eff, clamp=False))
    nan = h.copy()
    nan[50] = np.nan
    assert np.isnan(mdr(nan, g, 1.0, q0, a, beta, c, j_eff, clamp=clamp)[50:]).all()
    with pytest.raises(ValueError, match="q0 must match g"):
        mdr(h, g, 1.0, q0[:-1], a, beta, c, j_eff)
    with pytest.raises(ValueError, match="one-dimensional"):
        mdr(h[None, :], g, 1.0, q0, a, beta, c, j_eff)


def test_compiled_elements_are_cached_on_disk_and_a_damaged_cache_is_rebuilt(tmp_path):
    from spmdaq.analysis import _mdr_jit as jit

    rng = np.random.default_rng(12)
    h = 20e-9 + np.cumsum(rng.standard_normal(300)) * 2e-9
    g = np.sort(rng.uniform(0.0, 30e-9, 5))
    a, beta = np.array([0.9, 0.5]), np.array([0.05, 0.4])
    c, j_eff = np.array([1e-6, 2e-6]), 5e-6
    q0 = np.clip(h[0] - g, 0, None) / 9e-6
    ref = _elements_by_python(h, g, 1.0, q0, a, beta, c, j_eff, True)
    unwritable = tmp_path / "ro"
    unwritable.write_text("a file, not a directory")
    path = tmp_path / "cache" / "mdr.o"
    fn, engine = jit.compiled_kernel([unwritable / "mdr.o", path])  # compiles, stores
    assert path.is_file() and not list(path.parent.glob("*.tmp"))
    assert np.array_equal(jit.mdr(h, g, 1.0, q0, a, beta, c, j_eff, kernel=fn), ref)
    stamp = path.stat().st_mtime_ns
    fn2, engine2 = jit.compiled_kernel([path])  # loads the stored object, does not rewrite
    assert path.stat().st_mtime_ns == stamp
    assert np.array_equal(jit.mdr(h, g, 1.0, q0, a, beta, c, j_eff, kernel=fn2), ref)
    data = path.read_bytes()
    path.write_bytes(data[:32] + bytes([data[32] ^ 0xFF]) + data[33:-100])  # damaged
    with pytest.raises(RuntimeError, match="damaged"):
        jit._read(path)
    fn3, engine3 = jit.compiled_kernel([path])  # recompiled and rewritten
    assert path.read_bytes() == data
    assert np.array_equal(jit.mdr(h, g, 1.0, q0, a, beta, c, j_eff, kernel=fn3), ref)
    # the key changes with what the object code depends on
    import llvmlite.binding as llvm

    names = {p.name for p in jit.cache_paths(llvm, jit._target_machine(llvm))}
    assert all(n.startswith("_mdr_jit-") and n.endswith(".o") for n in names)

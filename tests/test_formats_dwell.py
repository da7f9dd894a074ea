"""Creep-compliance and stress-relaxation dwells: the hereditary integral against closed
forms and quadrature, the fit against a known material, and the real JPK dwell files."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.integrate

from spmdaq.analysis.dwell import _kww_design, exp_convolutions, fit_dwell, hereditary
from spmdaq.formats.dwells import analyze_dwell_curve
from spmdaq.formats.readers import read_vendor_file
from spmdaq.formats.settings import settings_from

DATA = Path(__file__).parent / "data" / "vendor"
CREEP = ["fmt-jpk-cc_pr14-brain-2021.06.30.jpk-force",
         "fmt-jpk-cc_pr14-polymergel-2021.06.30.jpk-force"]


def ramp_hold(t, rate, t1, j0, ji, tau):
    """integral J(t - s) dP for P = rate s up to t1 then held, J = j0 + sum ji e^(-t/tau),
    by hand: rate [j0 t + sum ji tau (1 - e^(-t/tau))] while ramping, then
    rate [j0 t1 + sum ji tau (e^(-(t - t1)/tau) - e^(-t/tau))]."""
    t = np.asarray(t, dtype=float)[:, None]
    ji, tau = np.atleast_1d(ji)[None, :], np.atleast_1d(tau)[None, :]
    up = j0 * t[:, 0] + (ji * tau * (1 - np.exp(-t / tau))).sum(1)
    held = j0 * t1 + (ji * tau * (np.exp(-(t - t1) / tau) - np.exp(-t / tau))).sum(1)
    return rate * np.where(t[:, 0] <= t1, up, held)


def test_exponential_convolution_is_exact_for_a_ramp_and_hold():
    t = np.concatenate([np.linspace(0, 0.5, 51), np.linspace(0.52, 3.0, 125)])
    p = np.minimum(t, 0.5) * 20e-9  # N: 20 nN/s to 10 nN
    got = hereditary(t, p, 1e-3, [-4e-4, -2e-4], [0.1, 1.0])
    want = ramp_hold(t, 20e-9, 0.5, 1e-3, [-4e-4, -2e-4], [0.1, 1.0])
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-30)
    c = exp_convolutions(t, p, [0.3])
    want1 = ramp_hold(t, 20e-9, 0.5, 0.0, [1.0], [0.3])
    np.testing.assert_allclose(c[:, 0], want1, rtol=1e-10, atol=1e-30)


def test_kww_convolution_matches_quadrature():
    tau, beta = 0.4, 0.55
    t = np.concatenate([np.linspace(0, 0.5, 21), np.linspace(0.6, 2.0, 15)])
    x = np.sin(3 * t)  # any input, linear between the samples
    a = _kww_design(t, x, np.log(tau), beta)
    phi = lambda u: np.exp(-((u / tau) ** beta))  # noqa: E731
    for n in (5, 20, 35):
        total = 0.0
        for k in range(1, n + 1):
            r = (x[k] - x[k - 1]) / (t[k] - t[k - 1])
            total += r * scipy.integrate.quad(lambda s, tn=t[n]: phi(tn - s), t[k - 1],
                                              t[k], limit=200)[0]
        assert a[n, 0] == pytest.approx(total, rel=1e-7, abs=1e-12)
        assert a[n, 1] == pytest.approx((x[n] - x[0]) - total, rel=1e-7, abs=1e-12)


def test_fit_recovers_a_two_term_material():
    rng = np.random.default_rng(3)
    t = np.concatenate([np.linspace(0, 0.4, 80), np.linspace(0.41, 4.0, 300)])
    p = np.minimum(t, 0.4) * 25e-9
    j0, ji, tau = 2e-3, [-6e-4, -5e-4], [0.05, 0.9]  # 1/Pa, s: J rises with time
    y = ramp_hold(t, 25e-9, 0.4, j0, ji, tau)
    y = y + rng.normal(0, 1e-4 * y.max(), y.size)
    fit = fit_dwell(t, p, y, model="auto", prony_terms=0, kind="creep")
    assert fit.kind == "prony" and len(fit.params["K_i"]) == 2
    tt = np.geomspace(0.01, 4.0, 30)
    truth = j0 + (np.array(ji)[None, :] * np.exp(-tt[:, None] / np.array(tau))).sum(1)
    np.testing.assert_allclose(fit.values(tt), truth, rtol=0.01)
    # the fit's standard uncertainty is of the size of its actual error, not far below
    err = np.abs(fit.values(tt) - truth)
    assert np.all(err < 6 * fit.std(tt) + 1e-3 * truth)


@pytest.mark.parametrize("name", CREEP)
def test_creep_files_give_j_of_t_that_reproduces_the_dwell(name):
    curve = read_vendor_file(DATA / name).curves[0]
    st = settings_from(None, tip_shape="paraboloid", tip_radius="10e-6+-5%", poisson="0.5")
    out = analyze_dwell_curve(curve, st)
    assert out["status"] == "ok"
    creep = out["creep"]
    t, j, js = (np.array(creep[k]) for k in ("t", "J", "J_std"))
    assert t[0] > 0 and np.all(np.diff(t) > 0) and t[-1] > 2.9  # over ramp and 3 s dwell
    assert np.all(np.diff(j) >= -1e-9 * j.max())  # a creep compliance never falls
    assert np.all(js > 0) and np.all(js / j < 0.2)
    # the radius' 5 % enters as about 2.5 % (J ~ R^1/2 for a paraboloid)
    assert out["uncertainty_budget"]["tip_radius"] == pytest.approx(np.sqrt(1.05) - 1, rel=0.05)
    # the model put back through the contact law with the measured force: the indentation
    # over the dwell within 2 % rms, and also within 2 % of the creep itself
    assert out["indentation_residual"] < 0.02
    assert out["creep_residual"] < 0.02
    m = out["moduli"]
    assert m["instantaneous"] > m["relaxed"] > 0
    # the approach alone, fitted elastically, sees a modulus between the two limits
    assert m["relaxed"] * 0.8 < out["approach_youngs_modulus"] < m["instantaneous"] * 1.2


def test_stress_relaxation_file():
    curve = read_vendor_file(DATA / "fmt-jpk-sr_cell1-0008.jpk-force").curves[0]
    out = analyze_dwell_curve(curve, settings_from(None, tip_radius="10e-6"))
    assert out["status"] == "ok"
    e = np.array(out["relaxation"]["E"])
    assert np.all(np.diff(e) <= 1e-9 * e.max())  # a relaxation modulus never rises
    assert out["force_residual"] < 0.02
    assert out["moduli"]["instantaneous"] > out["moduli"]["relaxed"] > 0


def test_cli_json_of_a_creep_file(tmp_path):
    js = tmp_path / "c.json"
    r = subprocess.run([sys.executable, "-m", "spmdaq", "analyze", str(DATA / CREEP[1]),
                        "--tip-radius", "10e-6", "--json", str(js)], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    out = json.loads(js.read_text())
    assert out["modality"] == "creep-compliance"
    for key in ("creep", "model", "moduli", "indentation_residual"):
        assert key in out and key in out["curves"][0]
    assert set(out["creep"]) == {"t", "J", "J_std"}
    assert out["model"]["kind"] in ("prony", "kww")


def test_cli_of_a_stress_relaxation_file(tmp_path):
    js = tmp_path / "r.json"
    r = subprocess.run([sys.executable, "-m", "spmdaq", "analyze",
                        str(DATA / "fmt-jpk-sr_cell1-0008.jpk-force"), "--tip-radius", "10e-6",
                        "--json", str(js)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and r.stderr == "", r.stderr
    assert "force residual" in r.stdout.splitlines()[-1]
    out = json.loads(js.read_text())
    assert out["modality"] == "stress-relaxation"
    assert set(out["relaxation"]) == {"t", "E", "E_std"}
    assert out["force_residual"] == out["curves"][0]["force_residual"] < 0.02
    assert {"t", "J", "J_std"} <= set(out["creep"])


def test_vendor_figures_label_their_axes_with_units():
    # the matplotlib objects (not pixels): units with proper symbols, log axes for the
    # material functions, the 1-sigma band
    from spmdaq.formats.plots import vendor_figures

    st = settings_from(None, tip_radius="10e-6")
    figs, notes = vendor_figures(read_vendor_file(DATA / "fmt-jpk-fd_spot3-0192.jpk-force"), st)
    assert set(figs) == {"curve_0"} and notes == []
    ax = figs["curve_0"].axes[0]
    assert ax.get_xlabel() == "vertical tip position − contact point (µm)"
    assert ax.get_ylabel() == "force (nN)"
    assert any(t.get_text().startswith("contact point ") and t.get_text().endswith(" µm")
               for t in ax.get_legend().get_texts())
    figs, _ = vendor_figures(read_vendor_file(DATA / CREEP[0]), st)
    assert set(figs) == {"creep", "dwell"}
    ax = figs["creep"].axes[0]
    assert ax.get_ylabel() == "creep compliance J(t) (Pa$^{-1}$)"
    assert ax.get_xlabel() == "time since contact t (s)"
    assert ax.get_xscale() == ax.get_yscale() == "log"
    assert any("1σ uncertainty" in c.get_label() for c in ax.collections)
    assert figs["dwell"].axes[0].get_ylabel() == "indentation (µm)"
    figs, _ = vendor_figures(read_vendor_file(DATA / "fmt-jpk-sr_cell1-0008.jpk-force"), st)
    assert set(figs) == {"relaxation", "dwell"}
    assert figs["relaxation"].axes[0].get_ylabel() == "relaxation modulus E(t) (Pa)"
    assert figs["dwell"].axes[0].get_ylabel() == "force (nN)"
    for fig in figs.values():
        assert "um" not in " ".join(a.get_xlabel() + a.get_ylabel() for a in fig.axes)


def test_plot_draws_a_vendor_dwell_and_curve(tmp_path):
    for name, want in ((CREEP[0], {"creep.png", "dwell.png"}),
                       ("fmt-jpk-fd_spot3-0192.jpk-force", {"curve_0.png"})):
        r = subprocess.run([sys.executable, "-m", "spmdaq", "plot", str(DATA / name),
                            "--tip-radius", "10e-6", "--out", str(tmp_path / name)],
                           capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        got = {p.name for p in (tmp_path / name).glob("*.png")}
        assert got == want and all((tmp_path / name / g).stat().st_size > 5000 for g in got)
        # as for run and map records: the files written, one a line
        assert sorted(r.stdout.split()) == sorted(str(tmp_path / name / g) for g in want)


def test_relaxation_to_creep_interconversion_of_a_standard_linear_solid():
    # E(t) = E_inf + E_1 exp(-t/tau) has J(t) = 1/E_inf - (1/E_inf - 1/E_0) exp(-t/tau_c),
    # tau_c = tau E_0 / E_inf (E_0 = E_inf + E_1): the textbook pair
    from spmdaq.formats.dwells import relaxation_to_creep

    e_inf, e_1, tau = 200.0, 400.0, 0.5
    t = np.concatenate([np.linspace(0, 0.2, 41), np.linspace(0.25, 10.0, 200)])
    x = np.minimum(t, 0.2) * 1e-12 / 0.2  # f(h) ramp, m^2
    y = hereditary(t, x, e_inf, [e_1], [tau])
    fit = fit_dwell(t, x, y, model="prony", prony_terms=1, kind="relaxation")
    tt = np.geomspace(0.01, 10.0, 25)
    j, residual = relaxation_to_creep(fit, tt)
    e_0 = e_inf + e_1
    truth = 1 / e_inf - (1 / e_inf - 1 / e_0) * np.exp(-tt / (tau * e_0 / e_inf))
    np.testing.assert_allclose(j, truth, rtol=2e-3)
    assert residual < 1e-3


def test_relaxation_file_also_gives_creep():
    curve = read_vendor_file(DATA / "fmt-jpk-sr_cell1-0008.jpk-force").curves[0]
    out = analyze_dwell_curve(curve, settings_from(None, tip_radius="10e-6"))
    e = np.array(out["relaxation"]["E"])
    j = np.array(out["creep"]["J"])
    assert 1 / j[0] == pytest.approx(e[0], rel=2e-3)
    # J(t) E(t) <= 1 for every linear viscoelastic solid
    assert np.all(j * e <= 1 + 1e-3)


def test_dwell_without_its_dwell_segment_is_a_status():
    curve = read_vendor_file(DATA / CREEP[1]).curves[0]
    keep = curve.segment == 0  # the approach alone: no dwell recorded
    curve.height, curve.force = curve.height[keep], curve.force[keep]
    curve.segment, curve.time = curve.segment[keep], curve.time[keep]
    out = analyze_dwell_curve(curve, settings_from(None, tip_radius="10e-6"))
    assert out["status"] == "no dwell segment after the approach"
    curve.time = None
    assert analyze_dwell_curve(curve, settings_from(None))["status"] == \
        "the file has no time column"

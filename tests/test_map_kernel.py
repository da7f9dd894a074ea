"""The map's batched kernel (`spmdaq.maps.kernel`) against the per-pixel function it stands
for (`spmdaq.maps.analysis.analyze_pixel`, the single-point analysis pixel by pixel), on a
small map of the realistic default bench (adhesive phases, beam lever, sphero-cone): the
same maps in process and on a dask.distributed cluster of 2 worker processes; and its
vectorised adhesion regime against spmdaq.contact.adhesion, element by element."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from spmdaq.contact import adhesion
from spmdaq.contact.geometry import geometry_function
from spmdaq.maps import kernel
from spmdaq.maps.acquire import MapOptions, run_map
from spmdaq.maps.analysis import (
    MAP_NAMES,
    STD_NAMES,
    analyze_map,
    analyze_pixel,
    analyze_stored_pixels,
    map_context,
)
from spmdaq.maps.store import MapReader

ROOT = Path(__file__).resolve().parents[1]
# the bench's sample (tools/bench/map_analysis.py): pixels on both phases of the blend
GRID, SIZE = (3, 2), (16e-6, 16e-6)
NUMBERS = (*MAP_NAMES, *(f"{n}_std" for n in STD_NAMES))


@pytest.fixture(scope="module")
def bench_map(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("kernel") / "map.h5"
    run_map(MapOptions(site="blend", grid=GRID, size=SIZE,
                       config=str(ROOT / "examples/maps/two_phase.toml"), out=str(out)))
    return out


def pixels(path: Path) -> tuple[list, dict]:
    """(SiteData of every pixel, the map's context), as analyze_stored_pixels builds them."""
    from spmdaq.analysis.point import SiteData

    with MapReader(path) as r:
        ctx = map_context(r)
        out = []
        for k in range(r.grid.n):
            p = r.pixel(k)
            ok = np.isfinite(p["fc_z"])
            out.append(SiteData(
                deflection=p["deflection"] * ctx["invols"], zsensor=p["zsensor"] * ctx["zscale"],
                ao=ctx["reference"].ao, curve_z=p["fc_z"][ok],
                curve_deflection=p["fc_deflection"][ok] * ctx["invols"], extend=ctx["extend"]))
    return out, ctx


def assert_same(a: dict, b: dict, rel: float = 1e-9) -> None:
    assert a["status"] == b["status"]
    for name in NUMBERS:
        x, y = float(a[name]), float(b[name])
        assert (math.isnan(x) and math.isnan(y)) or abs(x - y) <= rel * abs(x), (name, x, y)
    np.testing.assert_allclose(b["creep_J"], a["creep_J"], rtol=rel, atol=0)


def test_batched_kernel_gives_the_per_pixel_maps(bench_map):
    samples, ctx = pixels(bench_map)
    kw = {"layout": ctx["layout"], "calibration": ctx["calibration"],
          "settings": ctx["settings"], "t_grid": ctx["t_grid"]}
    assert ctx["settings"].adhesion_model == "auto" and ctx["settings"].cantilever_model == "beam"
    handed_back = []  # a pixel the batch gives back to the per-pixel function would pass
    batch = kernel.analyze_chunk(samples, ctx["reference"], **kw,  # trivially: none may
                                 reference_pixel=lambda s: handed_back.append(s) or {})
    assert handed_back == []
    singles = [analyze_pixel(s, ctx["reference"], **kw) for s in samples]
    assert all(r["status"] == "ok" for r in singles)
    # the adhesive correction is what the batch does itself: it must matter here
    assert all(r["adhesion_force"] > 0 for r in singles)
    for a, b in zip(singles, batch, strict=True):
        assert_same(a, b)


def test_a_pixel_the_batch_cannot_take_gets_the_single_points_status(bench_map):
    from dataclasses import replace

    samples, ctx = pixels(bench_map)
    kw = {"layout": ctx["layout"], "calibration": ctx["calibration"],
          "settings": ctx["settings"], "t_grid": ctx["t_grid"]}
    bad = replace(samples[1], deflection=np.full_like(samples[1].deflection, np.nan))
    chunk = [samples[0], bad]
    batch = kernel.analyze_chunk(chunk, ctx["reference"], **kw)
    want = [analyze_pixel(s, ctx["reference"], **kw) for s in chunk]
    assert want[1]["status"].startswith("failed") and batch[1]["status"] == want[1]["status"]
    assert math.isnan(batch[1]["instantaneous_modulus"])
    assert_same(want[0], batch[0])


def test_chunked_tasks_on_a_two_process_cluster_give_the_in_process_maps(bench_map):
    from distributed import LocalCluster

    with MapReader(bench_map) as r:
        ctx = map_context(r)
        direct = analyze_stored_pixels(r, list(range(r.grid.n)), ctx, batched=False)
    local = analyze_map(bench_map, write=False, batch=2)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address="127.0.0.1:0") as cluster:
        remote = analyze_map(bench_map, scheduler=cluster.scheduler_address, write=False,
                             batch=2)
    # the same maps in process and on the cluster: same status, every number to 1e-12
    # relative (issue 25 allows 1e-9; the workers' BLAS/FFT threading may move the last bit)
    assert local["status"] == remote["status"] and local["maps"].keys() == remote["maps"].keys()
    for name, values in local["maps"].items():
        a, b = np.asarray(values), np.asarray(remote["maps"][name])
        if a.dtype.kind == "f":
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=0, equal_nan=True, err_msg=name)
        else:
            np.testing.assert_array_equal(a, b, err_msg=name)
    assert local["pixels_ok"] == GRID[0] * GRID[1]
    nx = GRID[0]
    for name in NUMBERS:  # and the per-pixel function's numbers, pixel by pixel
        got = np.array(local["maps"][name], dtype=float).ravel()
        want = np.array([r[name] for r in direct], dtype=float)
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=0, err_msg=name)
    assert np.array(local["maps"]["instantaneous_modulus"]).shape == (GRID[1], nx)


def test_pull_off_coefficients_hold_the_maugis_dugdale_minimum():
    """The batch's chi(lambda) (the table) against Maugis-Dugdale's load minimised lambda by
    lambda, across both limits and the tabulated range's end; one at a time the same bits."""
    rng = np.random.default_rng(7)
    lam = np.concatenate([np.geomspace(1e-7, 2e6, 160), 10 ** rng.uniform(-4.5, 3.0, 120),
                          [0.0, 1e-6, 10 ** adhesion.PULL_OFF_RANGE[1]]])
    want = np.array([adhesion._pull_off_exact(float(x)) for x in lam])
    got = kernel.pull_off_coefficients(lam)
    np.testing.assert_allclose(got, want, rtol=0, atol=2e-9)
    beyond = lam > 10 ** adhesion.PULL_OFF_RANGE[1]
    np.testing.assert_array_equal(got[beyond], want[beyond])  # the minimisation itself there
    np.testing.assert_array_equal(got, [adhesion.pull_off_coefficient(float(x)) for x in lam])
    assert got[-3] == 2.0 and np.all((got > 1.49) & (got <= 2.0))  # DMT 2 .. JKR 1.5


def test_adhesive_stiffness_ratios_are_the_single_points_to_the_bit():
    r, angle = 57e-9, 35.0
    geom = geometry_function("sphero_cone", tip_radius=r, tip_half_angle_deg=angle)
    moduli = np.geomspace(1.2e5, 9e5, 9)
    cases = [(58e-9, 0.2e-9, moduli), (45e-9, 0.1e-9, moduli[::2]), (30e-9, 0.0, moduli),
             (1e-12, 0.2e-9, moduli)]  # the last: beneath the JKR table, the single point
    got = kernel.adhesive_stiffness_ratios(cases, tip_radius=r, geometry=geom)  # raises
    for (h, f, e), g in zip(cases[:3], got[:3], strict=True):
        want = adhesion.adhesive_stiffness_ratio(h, pull_off=f, contact_modulus=e,
                                                 tip_radius=r, shape="sphero_cone",
                                                 tip_half_angle_deg=angle)["ratio"]
        np.testing.assert_array_equal(g, want)
    assert np.all(got[2] == 1.0) and not np.allclose(got[0], 1.0)
    with pytest.raises(ValueError) as single:
        adhesion.adhesive_stiffness_ratio(1e-12, pull_off=0.2e-9, contact_modulus=moduli,
                                          tip_radius=r, shape="sphero_cone",
                                          tip_half_angle_deg=angle)
    assert isinstance(got[3], ValueError) and str(got[3]) == str(single.value)

"""Vendor force maps through the Dask map path into the map record layout; `spmdaq plot`
and `spmdaq export` (CSV, Gwyddion .gsf and .gwy read back by an independent reader)."""

import json
import struct
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

DATA = Path(__file__).parent / "data" / "vendor"
FMAP = DATA / "fmt-jpk-fd_map2x2_extracted.jpk-force-map"


def _cli(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "spmdaq", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def fd_map(tmp_path_factory):
    d = tmp_path_factory.mktemp("vmap")
    rec, js = d / "map.h5", d / "map.json"
    r = _cli("analyze", FMAP, "--tip-radius", "10e-6", "--out", rec, "--phases", "2",
             "--workers", "1", "--json", js)
    assert r.returncode == 0, r.stderr
    return rec, json.loads(js.read_text()), r.stdout


def test_force_map_analyses_to_the_map_layout(fd_map):
    rec, out, stdout = fd_map
    assert "map 10x10: 4 pixels analysed, 0 failed, 96 without a curve" in stdout
    from spmdaq.maps.store import MapReader, is_map_record

    assert is_map_record(rec)
    with MapReader(rec) as reader:
        assert (reader.grid.nx, reader.grid.ny) == (10, 10)
        assert reader.grid.lx == pytest.approx(600e-6)
        e = reader.file["analysis/maps/youngs_modulus"][()]
        assert reader.file["analysis/maps/youngs_modulus"].attrs["units"] == "Pa"
    assert np.isfinite(e).sum() == 4 and np.all(np.isfinite(e[[0, 0, 9, 9], [0, 9, 0, 9]]))
    labels = np.array(out["phases"]["labels"], dtype=float)
    assert np.nansum(labels == 0) + np.nansum(labels == 1) == 4
    # the softest pixel is phase 0
    soft = np.unravel_index(np.nanargmin(e), e.shape)
    assert labels[soft] == 0


def test_map_pixels_agree_with_nanite(fd_map):
    # each pixel against nanite's fit of that curve (independent implementation), same
    # model and range
    nanite = pytest.importorskip("nanite")
    import afmformats

    rec, out, _ = fd_map
    with h5py.File(rec, "r") as f:
        e = f["analysis/maps/youngs_modulus"][()]
    group = afmformats.load_data(FMAP)
    for d, entry in zip(group, out["curves"], strict=True):
        ix, iy = int(d.metadata["grid index x"]), int(d.metadata["grid index y"])
        idnt = nanite.Indentation(d._raw_data, d.metadata)
        idnt.apply_preprocessing(["compute_tip_position", "correct_force_offset"])
        x = np.asarray(idnt["tip position"][idnt["segment"] == 0])
        x = x[entry["fit_window"][0]:entry["fit_window"][1]]
        p = idnt.get_initial_fit_parameters(model_key="hertz_para")
        p["baseline"].set(value=0, vary=False)
        p["R"].set(value=10e-6)
        p["contact_point"].set(value=float(entry["contact_point"]))
        idnt.fit_model(model_key="hertz_para", params_initial=p,
                       range_x=(float(x.min()), float(x.max())), range_type="absolute",
                       weight_cp=False, segment="approach")
        assert e[iy, ix] == pytest.approx(idnt.fit_properties["params_fitted"]["E"].value,
                                          rel=0.02)


def test_bad_pixels_get_a_status_and_nan_not_an_abort():
    from spmdaq.formats.readers import read_vendor_file
    from spmdaq.formats.settings import settings_from
    from spmdaq.formats.vendor_maps import analyze_vendor_map

    vf = read_vendor_file(FMAP)
    lost = vf.curves[1]  # its approach segment missing
    keep = lost.segment == 1
    lost.height, lost.force, lost.segment = lost.height[keep], lost.force[keep], lost.segment[keep]
    lost.time = None if lost.time is None else lost.time[keep]
    vf.curves[2].force = np.full_like(vf.curves[2].force, np.nan)  # a corrupted pixel
    out = analyze_vendor_map(vf, settings_from(None, tip_radius="10e-6"), workers=1)
    assert (out["pixels_ok"], out["pixels_failed"], out["pixels_missing"]) == (2, 2, 96)
    status = {tuple(c["grid_index"]): c["status"] for c in out["curves"]}
    assert status[vf.curves[1].grid_index] == "no approach segment"
    assert status[vf.curves[2].grid_index] != "ok"
    e = np.array(out["maps"]["youngs_modulus"], dtype=float)
    for c in vf.curves[1:3]:
        ix, iy = c.grid_index
        assert np.isnan(e[iy, ix])
    assert np.isfinite(e).sum() == 2


def test_vendor_map_analysis_reports_progress_per_batch():
    from spmdaq.formats.readers import read_vendor_file
    from spmdaq.formats.settings import settings_from
    from spmdaq.formats.vendor_maps import analyze_vendor_map

    calls: list[tuple[int, int]] = []
    out = analyze_vendor_map(read_vendor_file(FMAP), settings_from(None, tip_radius="10e-6"),
                             workers=1, batch=3, progress=lambda d, n: calls.append((d, n)))
    assert out["pixels_ok"] == 4
    # two batches (3 + 1 curves), reported as each finishes, in whichever order
    assert len(calls) == 2 and calls[-1] == (4, 4) and {n for _, n in calls} == {4}
    assert calls[0][0] in (1, 3)


def test_distributed_scheduler_gives_the_same_map(tmp_path):
    from distributed import LocalCluster

    from spmdaq.formats.readers import read_vendor_file
    from spmdaq.formats.settings import settings_from
    from spmdaq.formats.vendor_maps import analyze_vendor_map

    vf = read_vendor_file(FMAP)
    st = settings_from(None, tip_radius="10e-6")
    local = analyze_vendor_map(vf, st, workers=1)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address="127.0.0.1:0") as cluster:
        remote = analyze_vendor_map(vf, st, scheduler=cluster.scheduler_address, batch=2)
    assert remote["maps"] == local["maps"]


def test_plot_draws_the_vendor_map(fd_map, tmp_path):
    rec, _, _ = fd_map
    r = _cli("plot", rec, "--out", tmp_path / "figs")
    assert r.returncode == 0, r.stderr
    pngs = {p.name for p in (tmp_path / "figs").glob("*.png")}
    assert {"map_youngs_modulus.png", "map_contact_point.png", "map_phases.png"} <= pngs
    # readable titles and units, not field names (matplotlib objects)
    from spmdaq.maps.plots import map_figures

    figs = map_figures(rec)
    ax = figs["map_youngs_modulus"].axes[0]
    assert ax.get_title() == "Young's modulus E (force-curve fit)"
    assert ax.get_xlabel() == "x (µm)" and figs["map_youngs_modulus"].axes[1].get_ylabel() == "kPa"
    assert figs["map_fit_residual"].axes[0].get_title() == (
        "relative residual of the force-curve fit")
    assert figs["map_youngs_modulus_std"].axes[0].get_title() == (
        "1σ uncertainty of the Young's modulus E (force-curve fit)")
    assert figs["map_phases"].axes[0].get_title() == "phases (k-means on log E)"
    assert "_" not in " ".join(f.axes[0].get_title() for f in figs.values())


def _parse_gsf(path):
    # Gwyddion Simple Field, read from its specification (gwyddion.net/documentation/
    # user-guide-en/gsf.html): text header, 1-4 NUL to a multiple of 4, then LE float32
    raw = path.read_bytes()
    nul = raw.index(b"\0")
    head = raw[:nul].decode().split("\n")
    assert head[0] == "Gwyddion Simple Field 1.0"
    fields = dict(ln.split(" = ") for ln in head[1:] if ln)
    start = (nul // 4 + 1) * 4
    nx, ny = int(fields["XRes"]), int(fields["YRes"])
    vals = struct.unpack(f"<{nx * ny}f", raw[start:start + 4 * nx * ny])
    assert len(raw) == start + 4 * nx * ny
    return fields, np.array(vals).reshape(ny, nx)


def test_export_gwy_gsf_csv(fd_map, tmp_path):
    import gwyfile

    rec, _, _ = fd_map
    with h5py.File(rec, "r") as f:
        maps = {n: f[f"analysis/maps/{n}"][()] for n in f["analysis/maps"]}
    gwy = tmp_path / "m.gwy"
    r = _cli("export", rec, "--format", "gwy", "--out", gwy)
    assert r.returncode == 0, r.stderr
    obj = gwyfile.load(str(gwy))
    titles = {obj[f"/{i}/data/title"]: i for i in range(len(maps))}
    assert set(titles) == set(maps)
    for name, m in maps.items():
        field = obj[f"/{titles[name]}/data"]
        ok = np.isfinite(m)
        np.testing.assert_array_equal(field.data[ok], m[ok])
        np.testing.assert_array_equal(obj[f"/{titles[name]}/mask"].data, (~ok).astype(float))
        assert field["xreal"] == pytest.approx(600e-6) and field["yreal"] == pytest.approx(600e-6)
    assert obj[f"/{titles['youngs_modulus']}/data"]["si_unit_z"]["unitstr"] == "Pa"
    gsf = tmp_path / "e.gsf"
    r = _cli("export", rec, "--format", "gsf", "--out", gsf, "--map", "youngs_modulus")
    assert r.returncode == 0, r.stderr
    fields, vals = _parse_gsf(gsf)
    m = maps["youngs_modulus"]
    ok = np.isfinite(m)
    np.testing.assert_allclose(vals[ok], m[ok], rtol=1e-7)
    assert np.all(np.isnan(vals[~ok]))
    assert fields["ZUnits"] == "Pa" and float(fields["XReal"]) == pytest.approx(600e-6)
    csvp = tmp_path / "m.csv"
    assert _cli("export", rec, "--format", "csv", "--out", csvp).returncode == 0
    lines = csvp.read_text().splitlines()
    assert lines[1].startswith("# units: i [1], j [1], x [m], y [m]")
    assert "youngs_modulus [Pa]" in lines[1]
    assert len(lines) == 3 + 100
    # nothing over an existing output: the second export fails, the file is unchanged
    before = gwy.read_bytes()
    r = _cli("export", rec, "--format", "gwy", "--out", gwy)
    assert r.returncode == 1 and "exists" in r.stderr and "Traceback" not in r.stderr
    assert gwy.read_bytes() == before


def test_export_vendor_curves_csv(tmp_path):
    out = tmp_path / "c.csv"
    r = _cli("export", DATA / "fmt-jpk-fd_spot3-0192.jpk-force", "--format", "csv", "--out", out)
    assert r.returncode == 0, r.stderr
    rows = [ln for ln in out.read_text().splitlines() if not ln.startswith("#")]
    assert rows[0] == "curve,segment,time,height,tip_position,force"
    assert len(rows) == 1 + 4000
    # the tip position column is height + force / k (k = 0.043493666 N/m, from the file)
    c, s, t, h, z, f = map(float, rows[2000].split(","))
    assert z == pytest.approx(h + f / 0.043493666407368466, rel=1e-12)


def test_map_output_never_overwritten(fd_map):
    rec, _, _ = fd_map
    before = rec.read_bytes()
    r = _cli("analyze", FMAP, "--out", rec)
    assert r.returncode == 1 and "not overwritten" in r.stderr
    assert rec.read_bytes() == before


def test_export_run_record_csv(tmp_path):
    # a run record's analysis group as spmdaq.analysis.pipeline.record_analysis writes it
    run = tmp_path / "run.h5"
    freq = np.array([1.0, 10.0, 100.0])
    j = 1e-6 * np.array([2.0 - 0.5j, 1.5 - 0.4j, 1.2 - 0.1j])
    with h5py.File(run, "w") as f:
        f.attrs["format"] = "spmdaq-run"
        g = f.create_group("analysis")
        for k, v in {"freq": freq, "J_real": j.real, "J_imag": j.imag,
                     "coherence": np.array([0.9, 0.95, 0.99]),
                     "creep_t": np.array([1e-3, 1e-2]), "creep_J": np.array([1.2e-6, 2e-6]),
                     "creep_J_std": np.array([1e-8, 2e-8])}.items():
            g.create_dataset(k, data=v)
    out = tmp_path / "spec.csv"
    r = _cli("export", run, "--format", "csv", "--out", out)
    assert r.returncode == 0, r.stderr
    rows = [ln.split(",") for ln in out.read_text().splitlines() if not ln.startswith("#")]
    assert rows[0] == ["freq", "J_storage", "J_loss", "coherence"]
    got = np.array(rows[1:], dtype=float)
    np.testing.assert_array_equal(got[:, 0], freq)
    np.testing.assert_array_equal(got[:, 2], -j.imag)  # J* = J' - i J'': J'' > 0
    creep = (tmp_path / "spec_creep.csv").read_text().splitlines()
    assert creep[1] == "# units: t [s], J [1/Pa], J_std [1/Pa]" and len(creep) == 5
    r = _cli("export", run, "--format", "gwy", "--out", tmp_path / "x.gwy")
    assert r.returncode == 1 and "only --format csv" in r.stderr

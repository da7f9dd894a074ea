"""Vendor readers (through afmformats): what each file holds, the operator's facts, and bad
input (truncated, corrupted, unsupported, missing facts) as one line, never a traceback,
never writing over an existing output."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

from spmdaq.formats.readers import VendorFileError, is_vendor_file, read_vendor_file
from spmdaq.formats.settings import VendorSettingsError, parse_quantity, settings_from

DATA = Path(__file__).parent / "data" / "vendor"
WORKSHOP = DATA / "fmt-afm-workshop-fd_single_2021-10-22_14.16.csv"
NTMDT = DATA / "fmt-ntmdt-txt-fd_2015_01_17_gel4-0,1_mQ_adh_6B_Curve_DFL_Height_51.txt"


@pytest.mark.parametrize("name, n, modality, k", [
    # spring constants as the vendor software stored them (afmformats' own tests)
    ("fmt-jpk-fd_spot3-0192.jpk-force", 1, "force-distance", 0.043493666407368466),
    ("fmt-jpk-cc_pr14-brain-2021.06.30.jpk-force", 1, "creep-compliance", 0.061),
    ("fmt-jpk-sr_cell1-0008.jpk-force", 1, "stress-relaxation", 1.0677),
    ("fmt-jpk-fd_map2x2_extracted.jpk-force-map", 4, "force-distance", 0.015481694150356324),
    ("fmt-jpk-fd_2020.02.07-16.29.05.036.jpk-qi-data", 4, "force-distance", 0.0301140835),
    ("fmt-jpk-fd_qi-data-2021.04.13.jpk-qi-series", 1, "force-distance", 35.028),
    ("fmt-igor-fd_U3_3_p10004.ibw", 1, "force-distance", 0.31451),
    ("fmt-hdf5-fd_version_0.13.3.h5", 1, "force-distance", 0.02230065831827453),
])
def test_reads_vendor_files(name, n, modality, k):
    vf = read_vendor_file(DATA / name)
    assert len(vf.curves) == n and vf.modality == modality
    assert vf.curves[0].spring_constant == pytest.approx(k, rel=1e-6)
    line = vf.summary()
    assert "\n" not in line and name in line and f"{n} {modality} curve" in line


def test_maps_have_their_grid():
    vf = read_vendor_file(DATA / "fmt-jpk-fd_map2x2_extracted.jpk-force-map")
    assert vf.grid_shape == (10, 10) and vf.grid_size == pytest.approx((600e-6, 600e-6))
    assert sorted(c.grid_index for c in vf.curves) == [(0, 0), (0, 9), (9, 0), (9, 9)]


def test_formats_without_calibration_need_the_operators():
    for path in (WORKSHOP, NTMDT):
        with pytest.raises(VendorFileError, match="--spring-constant"):
            read_vendor_file(path)
        vf = read_vendor_file(path, spring_constant=0.05, sensitivity=50e-9)
        assert vf.curves[0].spring_constant == 0.05 and vf.calibration_source == "operator"
    with pytest.raises(VendorFileError, match="spring constant"):
        read_vendor_file(DATA / "fmt-jpk-fd_single-modified_2023.jpk-force")


def test_ntmdt_sensitivity_is_per_na_of_its_deflection_current():
    # NT-MDT's DFL column is a photodiode current in nA; its sensitivity in nm/nA (Nova
    # shows the number as nm/V): F = DFL x 1e-9 A/nA x S x k, from the file's own columns
    import numpy as np

    from spmdaq.formats.analyze import fit_force_curve

    raw = np.loadtxt(NTMDT, converters=lambda t: float(t.replace(",", ".")))
    vf = read_vendor_file(NTMDT, spring_constant=0.055, sensitivity=61e-9)
    c = vf.curves[0]
    assert c.force.max() == pytest.approx(raw[:, 1:].max() * 1e-9 * 61e-9 / 1e-9 * 0.055,
                                          rel=1e-12)
    assert c.sensitivity == pytest.approx(61e-9) and vf.deflection_unit == "nA"
    assert "sensitivity 61 nm/nA (operator)" in vf.summary()
    # a deflection of tens of nm on a soft gel: E of the order of a kPa, not of a uPa
    fit = fit_force_curve(c, settings_from(None, tip_radius="10e-6"))
    assert fit.status == "ok" and 100 < fit.youngs_modulus < 1e4


@pytest.mark.parametrize("name", ["fmt-igor-fd_SiN_FD_plot.ibw",
                                  "fmt-hdf5-fd_version_0.13.3.h5"])
def test_operator_calibration_replaces_the_files_where_afmformats_refuses(name):
    # afmformats' Igor and HDF5 readers refuse a k / sensitivity override: spmdaq rescales
    # the forces itself (F = deflection signal x sensitivity x k)
    file = read_vendor_file(DATA / name).curves[0]
    k2 = read_vendor_file(DATA / name, spring_constant=2 * file.spring_constant).curves[0]
    assert k2.spring_constant == 2 * file.spring_constant
    assert k2.force == pytest.approx(2 * file.force, rel=1e-12)
    s3 = read_vendor_file(DATA / name, sensitivity=3 * file.sensitivity)
    assert s3.curves[0].force == pytest.approx(3 * file.force, rel=1e-12)
    assert s3.curves[0].height == pytest.approx(file.height, rel=1e-12)
    assert s3.calibration_source == "file + operator"


def test_vendor_h5_is_told_from_spmdaq_records(tmp_path):
    import h5py

    assert is_vendor_file(DATA / "fmt-hdf5-fd_version_0.13.3.h5")
    p = tmp_path / "run.h5"
    with h5py.File(p, "w") as f:
        f.attrs["format"] = "spmdaq-run"
    assert not is_vendor_file(p)


def test_quantities_with_uncertainty():
    assert parse_quantity("40e-9", "x") == (40e-9, None)
    assert parse_quantity("40e-9+-4e-9", "x") == pytest.approx((40e-9, 0.1))
    assert parse_quantity("0.05 +- 10%", "x") == pytest.approx((0.05, 0.1))
    with pytest.raises(VendorSettingsError, match="--tip-radius"):
        settings_from(None, tip_radius="forty")
    with pytest.raises(VendorSettingsError, match="--tip-shape"):
        settings_from(None, tip_shape="banana")


def test_config_table(tmp_path):
    cfg = tmp_path / "a.toml"
    cfg.write_text('[analysis]\ntip_shape = "cone"\ntip_half_angle_deg = 30.0\n'
                   'spring_constant = 0.1\ninvols_nm_per_volt = 40.0\nband_hz = [1.0, 2.0]\n')
    st = settings_from(str(cfg))
    assert st.fit.tip_shape == "cone" and st.fit.tip_half_angle_deg == 30.0
    assert st.spring_constant == 0.1 and st.invols == pytest.approx(40e-9)
    # a flag wins over the table
    assert settings_from(str(cfg), tip_shape="pyramid4").fit.tip_shape == "pyramid4"
    cfg.write_text("[analysis]\ntip_radious = 1e-8\n")
    with pytest.raises(VendorSettingsError, match="analysis.tip_radious"):
        settings_from(str(cfg))


def _cli(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "spmdaq", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout)


def _one_line(r):
    assert r.returncode != 0
    assert "Traceback" not in r.stderr and "Traceback" not in r.stdout
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, r.stderr
    return lines[0]


def test_bad_files_are_one_line(tmp_path):
    good = (DATA / "fmt-jpk-fd_spot3-0192.jpk-force").read_bytes()
    truncated = tmp_path / "cut.jpk-force"
    truncated.write_bytes(good[: len(good) // 2])
    garbage = tmp_path / "noise.jpk-force-map"
    garbage.write_bytes(bytes(range(256)) * 40)
    empty = tmp_path / "empty.ibw"
    empty.write_bytes(b"")
    cut_ibw = tmp_path / "cut.ibw"
    cut_ibw.write_bytes((DATA / "fmt-igor-fd_SiN_FD_plot.ibw").read_bytes()[:20000])
    for path in (truncated, garbage, empty, cut_ibw):
        line = _one_line(_cli("analyze", path))
        assert line.startswith("spmdaq analyze: ") and path.name in line
        # afmformats' and Python's exception class names stay out of the line
        assert not re.search(r"\w+(Error|Exception)\b", line), line
    line = _one_line(_cli("analyze", WORKSHOP))
    assert "--spring-constant" in line and "--invols" in line
    line = _one_line(_cli("analyze", DATA / "fmt-jpk-fd_spot3-0192.jpk-force",
                          "--tip-radius", "-4e-8"))
    assert "--tip-radius" in line


def test_curve_without_contact_is_a_status(tmp_path):
    # the approach cut off before the tip touches: a per-curve status, and no curve analysed
    import numpy as np

    from spmdaq.formats.analyze import fit_force_curve

    vf = read_vendor_file(DATA / "fmt-jpk-fd_spot3-0192.jpk-force")
    c = vf.curves[0]
    keep = np.arange(c.force.size) < 1500  # approach only up to 3/4: baseline and noise
    c.height, c.force, c.segment = c.height[keep], c.force[keep], c.segment[keep]
    c.time = None if c.time is None else c.time[keep]
    fit = fit_force_curve(c, settings_from(None))
    assert fit.status != "ok" and not np.isfinite(fit.youngs_modulus)


def test_json_not_left_half_written(tmp_path):
    out = tmp_path / "o.json"
    out.write_text("keep")
    bad = tmp_path / "cut.jpk-force"
    bad.write_bytes(b"PK\x03\x04 not a zip")
    _one_line(_cli("analyze", bad, "--json", out))
    assert out.read_text() == "keep"
    # nothing is written over an existing output: a good file's JSON is refused up front
    line = _one_line(_cli("analyze", DATA / "fmt-jpk-fd_spot3-0192.jpk-force", "--json", out))
    assert "exists: not overwritten" in line and out.read_text() == "keep"
    line = _one_line(_cli("analyze", DATA / "fmt-jpk-fd_spot3-0192.jpk-force", "--json",
                          tmp_path / "nodir" / "x.json"))
    assert "--json" in line and "x.json" in line and ".tmp" not in line


def test_vendor_flags_are_refused_on_spmdaq_records(tmp_path):
    import h5py

    run = tmp_path / "run.h5"
    with h5py.File(run, "w") as f:
        f.attrs["format"] = "spmdaq-run"
    r = _cli("analyze", run, "--tip-radius", "40e-9")
    assert r.returncode == 2
    assert "--tip-radius: for vendor files only" in _one_line(r)

"""`spmdaq.plots`: the figures of a run record, from a complete and from partial records."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest

from spmdaq.plots import (
    FIGURE_NAMES,
    cli_plot,
    envelope,
    log_bin,
    periodic_amplitude_spectrum,
    plot_record,
    render_record,
)
from spmdaq.record import RunRecord, open_record

SMALL = """
[excitation]
duration = 1.0
[calibration]
thermal_duration = 2.0
"""


@pytest.fixture(scope="module")
def record(tmp_path_factory) -> Path:
    """A complete record of a reduced `spmdaq measure` run on the embedded emulator."""
    d = tmp_path_factory.mktemp("measure")
    cfg = d / "small.toml"
    cfg.write_text(SMALL)
    out = d / "run.h5"
    proc = subprocess.run([sys.executable, "-m", "spmdaq", "measure", "--config", str(cfg),
                           "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


def check_png(path: Path) -> np.ndarray:
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = matplotlib.image.imread(path)
    assert img.ndim == 3 and img.shape[0] >= 400 and img.shape[1] >= 600
    rgb = np.round(img[..., :3].reshape(-1, 3) * 255).astype(np.uint32)
    assert not np.all(rgb == rgb[0]), f"{path.name} is blank"
    # lines, text and markers: several colours, and a real share of non-white pixels
    packed = (rgb[:, 0] << 16) | (rgb[:, 1] << 8) | rgb[:, 2]
    assert len(np.unique(packed)) > 20
    assert np.mean(np.any(rgb < 230, axis=1)) > 0.01
    assert path.stat().st_size < 150_000
    return img


def partial_record(src: Path, dst: Path, groups: list[str], *, emulator: bool = True) -> Path:
    """A record holding only `groups` copied from `src` (an interrupted or edited run)."""
    reader = open_record(src)
    config = reader.config
    if not emulator:
        config = {**config, "emulator": None}
    rec = RunRecord.create(dst, config=config, seeds=reader.seeds, device=reader.device,
                           software_version=None, durable=False)
    with rec:
        for name in groups:
            g = reader[name]
            rec.write_arrays(name, dict(g), g.attrs, units=g.units)
            for key, obj in g.json.items():
                rec.write_json(name, key, obj)
    return dst


@pytest.fixture(scope="module")
def figures(record, tmp_path_factory) -> tuple[list[Path], list[str]]:
    """The figures of the complete record (rendered once) and the reported messages."""
    lines: list[str] = []
    paths = plot_record(record, tmp_path_factory.mktemp("figs"), report=lines.append)
    return paths, lines


def test_complete_record_gives_all_five_figures(figures):
    paths, lines = figures
    assert [p.name for p in paths] == [f"{n}.png" for n in FIGURE_NAMES]
    assert sorted(p.name for p in paths[0].parent.iterdir()) == sorted(
        f"{n}.png" for n in FIGURE_NAMES)
    images = [check_png(p) for p in paths]
    # different figures, not one image written five times
    assert len({img.tobytes() for img in images}) == len(images)
    # the reduced run has a 2 s steady record: the 10 ms zoom cannot sit at t = 2 s
    assert any("fig2_deflection" in line and "zoom" in line for line in lines)
    assert not any("not written" in line for line in lines)


def test_record_without_analysis_or_sapphire(record, tmp_path):
    src = partial_record(record, tmp_path / "partial.h5",
                         ["calibration", "capture/pdms", "miic/iteration_000",
                          "miic/iteration_001"])
    assert not open_record(src).complete
    rep = render_record(src, tmp_path / "figs")
    assert [p.name for p in rep.written] == ["fig2_deflection.png", "fig3_spectra.png",
                                             "miic_error.png"]
    for p in rep.written:
        check_png(p)
    assert set(rep.skipped) == {"fig4_creep", "compliance"}
    assert all("/analysis" in why for why in rep.skipped.values())
    assert any("capture/sapphire" in n for n in rep.notes["fig2_deflection"])
    assert any("capture/sapphire" in n for n in rep.notes["fig3_spectra"])
    assert "incomplete" in rep.notes["record"][0]
    lines = rep.messages()  # what plot_record reports
    assert any(line.startswith("fig4_creep.png not written") for line in lines)
    assert any(line.startswith("compliance.png not written") for line in lines)


def test_analysis_only_record_not_from_the_emulator(record, tmp_path):
    src = partial_record(record, tmp_path / "analysis.h5", ["analysis"], emulator=False)
    rep = render_record(src, tmp_path / "figs")
    # force and indentation are stored by the analysis: Fig. 3 needs no capture
    assert [p.name for p in rep.written] == ["fig3_spectra.png", "fig4_creep.png",
                                             "compliance.png"]
    assert "capture" in rep.skipped["fig2_deflection"]
    assert "miic" in rep.skipped["miic_error"]
    assert any("not made on the emulator" in n for n in rep.notes["fig4_creep"])


def test_cli_plot_exit_codes(record, tmp_path, capsys):
    some = partial_record(record, tmp_path / "miic.h5", ["miic/iteration_000"])
    assert cli_plot(some, tmp_path / "some") == 0
    out = capsys.readouterr()
    assert out.out.split() == [str(tmp_path / "some" / "miic_error.png")]
    assert "1 of 5 figures written" in out.err
    empty = partial_record(record, tmp_path / "empty.h5", [])
    assert cli_plot(empty, tmp_path / "none") == 1
    err = capsys.readouterr().err
    assert err.count("not written") == len(FIGURE_NAMES)
    assert "0 of 5 figures written" in err
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"not hdf5")
    assert cli_plot(junk, tmp_path / "junk") == 2
    assert cli_plot(tmp_path / "missing.h5", tmp_path / "missing") == 2
    assert "spmdaq plot:" in capsys.readouterr().err


def test_periodic_amplitude_spectrum_reads_sinusoid_amplitudes():
    fs, period = 1000.0, 500
    t = np.arange(3 * period) / fs
    x = 0.7 + 2.5 * np.cos(2 * np.pi * 10 * t + 0.3) + 0.4 * np.sin(2 * np.pi * 124 * t)
    f, amp = periodic_amplitude_spectrum(x, period, fs)
    assert f[0] == pytest.approx(2.0) and f[-1] == pytest.approx(500.0)
    assert amp[f == 10][0] == pytest.approx(2.5)
    assert amp[f == 124][0] == pytest.approx(0.4)
    others = (f != 10) & (f != 124)
    assert np.max(amp[others]) < 1e-12  # DC removed, no leakage on whole periods
    # noise that is not periodic averages down over the periods
    rng = np.random.default_rng(1)
    noise = rng.normal(size=64 * period)
    _, a1 = periodic_amplitude_spectrum(noise[:period], period, fs)
    _, a64 = periodic_amplitude_spectrum(noise, period, fs)
    assert np.sqrt(np.mean(a64**2)) == pytest.approx(np.sqrt(np.mean(a1**2)) / 8, rel=0.2)


def test_envelope_and_log_bins():
    x = np.array([3.0, -1.0, 2.0, 5.0, 0.0, 4.0, -2.0, 1.0])
    centre, lo, hi = envelope(x, 2)
    assert np.array_equal(lo, [-1.0, -2.0]) and np.array_equal(hi, [5.0, 4.0])
    assert np.array_equal(centre, [1.5, 5.5])
    f = np.linspace(1.0, 1000.0, 5000)
    fb, mean = log_bin(f, np.full(f.size, 2.0 - 1.0j), per_decade=10)
    assert len(fb) == 30 and np.allclose(mean, 2.0 - 1.0j)
    assert np.all(np.diff(np.log10(fb)) == pytest.approx(0.1))
    _, r = log_bin(f, np.where(np.arange(f.size) % 2, 3.0, -3.0), per_decade=10, rms=True)
    assert np.allclose(r, 3.0)

"""Acceptance of issue 11 on the 32x32 two-phase map (pytest -m soak; minutes, not CI), on
the emulator's realistic default bench with the example's adhesive phases (DMT 0.2 / 0.1 nN).

- embedded emulator (freerun): labels >= 98 % right on pixels more than one pixel from a
  boundary, each phase's median J(t) within 3 % of its Prony table on [1/4500, 1/(2 pi f_lo)],
  experiment time per pixel <= 1.0 s;
- measured from outside: the same figures with the sample served by
  `spmdaq emulate --config FILE --tcp 127.0.0.1:0` and the map taken over TCP.
Wall times are not asserted (tools/bench/map_analysis.py and docs/maps.md report them).
"""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from spmdaq.maps.acquire import MapOptions, run_map
from spmdaq.maps.analysis import analyze_map

pytestmark = pytest.mark.soak
ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "examples" / "maps" / "two_phase.toml"
NX = NY = 32
L = 16e-6


def creep(table: dict, t: np.ndarray) -> np.ndarray:
    """J(t) = J0 + sum Ji exp(-t/tau_i), 1/Pa."""
    t = np.asarray(t)[:, None]
    return table["J0"] + np.sum(np.array(table["Ji"]) * np.exp(-t / np.array(table["tau_i"])),
                                axis=1)


def check_acceptance(out: dict, config: dict) -> dict:
    s = config["samples"]["blend"]
    x = (np.arange(NX) + 0.5) * L / NX
    xx, yy = np.meshgrid(x, x)
    inside = np.zeros(xx.shape, dtype=bool)
    for cx, cy, r in s["inclusions"]:
        inside |= (xx - cx) ** 2 + (yy - cy) ** 2 <= r**2
    pad = np.pad(inside, 1, mode="edge")
    interior = np.ones_like(inside)
    for dj in (-1, 0, 1):
        for di in (-1, 0, 1):
            interior &= pad[1 + dj:1 + dj + NY, 1 + di:1 + di + NX] == inside
    labels = np.array(out["phases"]["labels"], dtype=float)
    share = float(np.sum((labels == inside) & interior) / interior.sum())
    t = np.array(out["phases"]["t"])
    errs = [float(np.max(np.abs(np.array(out["phases"]["J"][i]) /
                                creep(config["samples"][name], t) - 1)))
            for i, name in enumerate((s["matrix"], s["inclusion"]))]
    return {"labels": share, "J_err": errs}


def test_32x32_two_phase_map_embedded(tmp_path):
    summary = run_map(MapOptions(site="blend", grid=(NX, NY), size=(L, L), config=str(SAMPLE),
                                 out=str(tmp_path / "map.h5")))
    assert summary["time_per_pixel_s"] <= 1.0
    out = analyze_map(tmp_path / "map.h5", phases=2)
    got = check_acceptance(out, tomllib.loads(SAMPLE.read_text()))
    print("embedded:", summary["time_per_pixel_s"], summary["elapsed_s"], got)
    assert got["labels"] >= 0.98
    assert max(got["J_err"]) <= 0.03


def test_32x32_two_phase_map_measured_from_outside(tmp_path):
    host_cfg = tmp_path / "host.toml"
    # what the operator knows of the instrument the emulator serves (its documented
    # defaults, the realistic bench: the measurement defaults say the same)
    host_cfg.write_text('[analysis]\ntip_radius = 57e-9\npoisson = 0.5\ntip_shape = '
                        '"sphere"\ncantilever_model = "oscillator"\n'
                        'piezo_actuates = "tip"\n')
    target = subprocess.Popen([sys.executable, "-m", "spmdaq", "emulate", "--config",
                               str(SAMPLE), "--tcp", "127.0.0.1:0", "--clock", "freerun"],
                              stdout=subprocess.PIPE, text=True)
    try:
        line = target.stdout.readline()
        assert line.startswith("listening "), line
        url = line.split()[1]
        summary = run_map(MapOptions(site="blend", grid=(NX, NY), size=(L, L), device=url,
                                     config=str(host_cfg), out=str(tmp_path / "map.h5")))
    finally:
        target.terminate()
        target.wait(20)
    assert summary["time_per_pixel_s"] <= 1.0
    out = analyze_map(tmp_path / "map.h5", phases=2)
    got = check_acceptance(out, tomllib.loads(SAMPLE.read_text()))
    print("outside:", summary["time_per_pixel_s"], summary["elapsed_s"], got)
    assert got["labels"] >= 0.98
    assert max(got["J_err"]) <= 0.03

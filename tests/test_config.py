"""Emulator configuration: public keys, overrides, refusals that name the key."""

from __future__ import annotations

import subprocess
import sys
import tomllib

import pytest

import firmware_sim as fs

PUBLIC_KEYS = [
    "daq.sample_rate", "piezo.gain_nm_per_volt", "piezo.resonance_hz", "piezo.damping_ratio",
    "cantilever.spring_constant", "cantilever.invols_nm_per_volt", "cantilever.tip_radius",
    "samples.pdms.J0", "samples.pdms.Ji", "samples.pdms.tau_i", "samples.pdms.poisson",
    "samples.sapphire.youngs_modulus", "samples.sapphire.poisson", "noise.deflection_rms",
    "noise.seed",
]


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "spmdaq", *args], capture_output=True,
                          text=True, timeout=120)


def test_public_keys_and_seed_defaults():
    cfg = fs.load_config()
    for key in PUBLIC_KEYS:
        assert key in cfg
    assert cfg["daq.sample_rate"] == 50e3
    assert cfg["cantilever.spring_constant"] == 0.065
    assert cfg["cantilever.invols_nm_per_volt"] == 85.0
    assert cfg["cantilever.tip_radius"] == 57e-9
    assert cfg["piezo.resonance_hz"] == 3700.0
    assert cfg["samples.pdms.J0"] + sum(cfg["samples.pdms.Ji"]) == pytest.approx(1.62e-6)
    assert cfg["noise.deflection_rms"] == 2e-11


def test_file_overrides_a_subset(tmp_path):
    path = tmp_path / "plant.toml"
    path.write_text("[piezo]\nresonance_hz = 2500.0\n[noise]\nseed = 7\n")
    cfg = fs.load_config(path)
    assert cfg["piezo.resonance_hz"] == 2500.0 and cfg["noise.seed"] == 7
    assert cfg["piezo.damping_ratio"] == fs.load_config()["piezo.damping_ratio"]


@pytest.mark.parametrize(("text", "key"), [
    ("[piezo]\nresonanse_hz = 1.0\n", "piezo.resonanse_hz"),
    ("[bogus]\nx = 1\n", "bogus.x"),
    ("[daq]\nsample_rate = 5e3\n", "daq.sample_rate"),
    ("[daq]\nsample_rate = 300e3\n", "daq.sample_rate"),
    ("[samples.pdms]\ntau_i = [1e-3, -2e-3, 1e-3, 1e-3]\n", "samples.pdms.tau_i"),
    ("[samples.pdms]\nJi = []\ntau_i = []\n", "samples.pdms.Ji"),
    ("[samples.pdms]\nJi = [-1e-6, -1e-6]\n", "samples.pdms.Ji"),
    ("[cantilever]\nspring_constant = -0.1\n", "cantilever.spring_constant"),
    ("[cantilever]\nspring_constant = \"soft\"\n", "cantilever.spring_constant"),
    ("[noise]\nseed = 1.5\n", "noise.seed"),
    ("[engine]\nclock = \"fast\"\n", "engine.clock"),
])
def test_bad_values_are_refused_naming_the_key(tmp_path, text, key):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(fs.ConfigError, match=key.replace(".", r"\.")):
        fs.load_config(path)


def test_replace_checks_too():
    with pytest.raises(fs.ConfigError, match="piezo.damping_ratio"):
        fs.load_config().replace(**{"piezo.damping_ratio": 2.0})


def test_print_config_is_the_full_loadable_default(tmp_path):
    out = run_cli("emulate", "--print-config")
    assert out.returncode == 0, out.stderr
    printed = tomllib.loads(out.stdout)
    assert printed["piezo"]["resonance_hz"] == 3700.0
    path = tmp_path / "printed.toml"
    path.write_text(out.stdout)
    assert dict(fs.load_config(path)) == dict(fs.load_config())
    # With an override the effective config is printed, and it loads back to the same.
    over = tmp_path / "over.toml"
    over.write_text("[piezo]\ndamping_ratio = 0.05\n")
    out2 = run_cli("emulate", "--config", str(over), "--print-config")
    path.write_text(out2.stdout)
    assert fs.load_config(path)["piezo.damping_ratio"] == 0.05


def test_cli_reports_bad_config_without_traceback(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[daq]\nsample_rate = 1.0\n")
    out = run_cli("emulate", "--config", str(path), "--print-config")
    assert out.returncode == 2
    assert "daq.sample_rate" in out.stderr and "Traceback" not in out.stderr

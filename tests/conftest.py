"""Shared fixtures: emulated targets started the way a user starts them."""

from __future__ import annotations

import signal
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

#: The issue-10 realistic bench inside today's realistic.toml: point-mass lever, Sneddon sphere,
#: creep-form contact, DMT adhesion 0.2 nN on PDMS, no piezo creep, drift or z nonlinearity,
#: no unit-to-unit variation. Tests of a detector or law tuned on that bench pin it.
ISSUE10 = {"cantilever.model": "point_mass", "cantilever.tip_shape": "sphere",
           "contact.model": "creep_form", "variation.seed": -1,
           "samples.pdms.adhesion_force": 0.2e-9, "samples.pdms.work_of_adhesion": 0.0,
           "piezo.creep_per_decade": 0.0, "piezo.z_sensor_nonlinearity": 0.0,
           "noise.z_drift_rate": 0.0, "noise.z_drift_random_walk": 0.0}

#: ISSUE10 as the tables of a bench file (for a config without those tables), with the host
#: told the same bench: an oscillator lever read at its end (thermal factor 1), the sphere,
#: the creep-form relation, DMT adhesion, and an exactly nominal unit (nothing for the tip or
#: z-sensor calibrations to find).
ISSUE10_TOML = """
[cantilever]
model = "point_mass"
tip_shape = "sphere"
[contact]
model = "creep_form"
[piezo]
creep_per_decade = 0.0
z_sensor_nonlinearity = 0.0
[noise]
z_drift_rate = 0.0
z_drift_random_walk = 0.0
[variation]
seed = -1
[calibration]
thermal_correction = 1.0
tip = false
zsensor = false
[analysis]
tip_shape = "sphere"
cantilever_model = "oscillator"
receding_contact = "creep_form"
adhesion_model = "dmt"
"""


@contextmanager
def emulate(*args: str, startup: float = 60.0) -> Iterator[tuple[str, subprocess.Popen]]:
    """Run `spmdaq emulate ARGS` as its own process; yield (url, process); stop it after."""
    proc = subprocess.Popen([sys.executable, "-m", "spmdaq", "emulate", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        if not line.startswith("listening "):
            proc.kill()
            raise RuntimeError(f"emulate did not start: {line!r} {proc.stderr.read()!r}")
        yield line.split()[1], proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)
        proc.stdout.close()
        proc.stderr.close()


@pytest.fixture
def emulated():
    """Factory fixture: `with emulated("--tcp", "127.0.0.1:0") as (url, proc): ...`."""
    return emulate


#: A short `spmdaq measure` run (0.5 s copies, 1 s thermal) on the embedded emulator.
SHORT = "[excitation]\nduration = 0.5\n[calibration]\nthermal_duration = 1.0\n"

#: The seed's idealisation (firmware_sim/configs/seed_ideal.toml: quasi-static lever, no creep,
#: drift or adhesion; its plant ~10x cheaper to step), for tests of plumbing, not of the twin.
SEED_IDEAL_TOML = (Path(__file__).resolve().parents[1] / "firmware_sim" / "configs"
                   / "seed_ideal.toml").read_text()


@pytest.fixture(scope="session")
def two_measures(tmp_path_factory):
    """Two `spmdaq measure` of SHORT started together in one directory (the default --out):
    (root, [(pid, returncode, stdout, stderr)]). The winner's root/run.h5 is the suite's one
    complete SHORT record: read-only for its users (copy it to change or resume it)."""
    root = tmp_path_factory.mktemp("together")
    (root / "short.toml").write_text(SHORT)
    args = [sys.executable, "-m", "spmdaq", "measure", "--config", "short.toml"]
    procs = [subprocess.Popen(args, cwd=root, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(2)]
    results = []
    for p in procs:
        out, err = p.communicate(timeout=600)
        results.append((p.pid, p.returncode, out, err))
    return root, results



#: Test files whose tests run whole measurements (minutes each on 2 cores): collected first,
#: so that the two pytest-xdist workers do not finish the suite on one of them alone.
SLOW_FILES = ("test_measure.py", "test_resume.py", "test_nidaqmx_measure.py", "test_faults.py",
              "test_plots.py", "test_twin_analysis_e2e.py", "test_fuzz.py", "test_map.py",
              "test_calibration.py", "test_cli_errors.py", "test_console.py")


#: Session-scoped records of this file shared by tests of several files: the tests that use
#: one run in one xdist group (named after the fixture), so one worker makes it once.
SHARED = ("two_measures",)


def pytest_collection_modifyitems(config, items):
    """Parallel runs (pytest-xdist, `--dist loadgroup`): a test that uses a shared session
    record (SHARED) runs in that record's group; otherwise a test that uses a module-scoped
    fixture of its file runs on the worker that has that fixture (one xdist group per such
    file, so an expensive record is made once); the slow files go first. Tests keep their
    order within a file."""
    for item in items:
        defs = getattr(item, "_fixtureinfo", None)
        if defs is None:
            continue
        shared = [name for name in SHARED if name in defs.names_closure]
        if shared:
            item.add_marker(pytest.mark.xdist_group(shared[0]))
        elif any(fd.scope == "module" and fd.baseid.split("::")[0] == item.nodeid.split("::")[0]
               for fds in defs.name2fixturedefs.values() for fd in fds):
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::")[0]))
    rank = {name: i for i, name in enumerate(SLOW_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


def pytest_configure(config):
    """Before pytest-xdist starts its workers (this runs in the controller first): compile or
    load the emulator's numba kernels once. On a fresh clone every emulated target would
    otherwise compile them at start-up, two or more at the same time under xdist, slowly
    enough to miss the host's 30 s Hello."""
    if hasattr(config, "workerinput"):
        return  # a worker: the controller has warmed the cache
    import numpy as np

    from firmware_sim import parse_config
    from firmware_sim.plant import Plant

    cfg = parse_config({})
    for site in ("pdms", "sapphire"):
        plant = Plant(cfg, site=site, stage_z=-cfg[f"samples.{site}.surface_height"])
        plant.run(np.full(256, 1.5))

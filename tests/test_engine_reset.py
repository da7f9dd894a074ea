"""`Engine.reset` is a power cycle: no sample rate an earlier task set survives it.

The reference is a freshly constructed engine (a target just powered up) from the same
configuration and seed: after reset, whatever ran before (a probe at another rate), the same
run and the same stage motion give bit-identical samples. This is what makes a host's latency
probe at a low rate (the nidaqmx backend's) invisible to the measurement after its reset.
"""

from __future__ import annotations

import numpy as np

from firmware_sim.config import load_config
from firmware_sim.engine import Engine

RATE = 50e3


def drive(n: int) -> np.ndarray:
    t = np.arange(n) / RATE
    return 0.3 * np.sin(2 * np.pi * 230 * t) * np.minimum(t / 0.01, 1.0)


def session(engine: Engine):
    """What a host does after its reset: a stage motion, then a finite run."""
    moved = engine.move_stage_z(engine.plant.stage_z + 0.2e-6)
    out = engine.run_finite(drive(6000))
    return engine.sample_rate, len(moved.ai_codes), out.ai_codes.copy(), out.zsensor_codes.copy()


def test_reset_returns_to_the_power_up_rate_and_samples():
    config = load_config(None)
    assert config["daq.sample_rate"] == RATE
    fresh = Engine(config, clock="freerun", seed=0)
    want = session(fresh)

    probed = Engine(config, clock="freerun", seed=0)
    probed.set_sample_rate(10e3)  # e.g. a latency probe at 10 kS/s
    probed.run_finite(np.zeros(3700))
    probed.reset(0)
    assert probed.sample_rate == RATE and probed.config["daq.sample_rate"] == RATE
    got = session(probed)
    assert got[:2] == want[:2]  # the stage motion stepped as many samples, at the same rate
    np.testing.assert_array_equal(got[2], want[2])
    np.testing.assert_array_equal(got[3], want[3])


def test_a_rate_set_after_reset_still_applies():
    config = load_config(None)
    a = Engine(config, clock="freerun", seed=0)
    a.set_sample_rate(25e3)
    b = Engine(config, clock="freerun", seed=0)
    b.set_sample_rate(10e3)
    b.run_finite(np.zeros(500))
    b.reset(0)
    b.set_sample_rate(25e3)
    assert b.sample_rate == a.sample_rate == 25e3
    np.testing.assert_array_equal(a.run_finite(drive(4000)).ai_codes,
                                  b.run_finite(drive(4000)).ai_codes)

"""Indentation from the two captures: the checks that refuse misaligned or unloaded data."""

from __future__ import annotations

import numpy as np
import pytest

from spmdaq.analysis.indentation import AlignmentError, indentation_from_captures


def captures(n=4000, seed=0):
    rng = np.random.default_rng(seed)
    z = 1e-9 * np.convolve(rng.standard_normal(n), np.ones(20) / 20, mode="same")
    d_s = 60e-9 + z  # sapphire: the surface motion
    h = 55e-9 + 0.3 * z  # PDMS indents by a part of it
    d_p = d_s - h + 55e-9 - 45e-9  # static offsets chosen below
    return z, d_s, d_p


def test_indentation_is_the_difference_plus_the_static_part():
    z, d_s, d_p = captures()
    ao = np.linspace(0, 1, len(z))
    ind = indentation_from_captures(d_pdms=d_p, d_sapphire=d_s, z_pdms=z + 5e-9,
                                    z_sapphire=z + 5e-9, contact_pdms=-50e-9,
                                    contact_sapphire=-55e-9, spring_constant=0.065,
                                    ao_pdms=ao, ao_sapphire=ao.copy())
    # static = (5 + 50) - (5 + 55) = -5 nm on top of d_s - d_p
    np.testing.assert_allclose(ind.indentation, d_s - d_p - 5e-9)
    np.testing.assert_allclose(ind.force, 0.065 * d_p)
    assert ind.lag_samples == 0


def test_different_drives_shifted_captures_and_no_load_are_refused():
    z, d_s, d_p = captures()
    ao = np.linspace(0, 1, len(z))
    kw = dict(d_pdms=d_p, d_sapphire=d_s, contact_pdms=-50e-9, contact_sapphire=-55e-9,
              spring_constant=0.065)
    with pytest.raises(AlignmentError, match="same drive"):
        indentation_from_captures(z_pdms=z, z_sapphire=z, ao_pdms=ao, ao_sapphire=ao * 1.01,
                                  **kw)
    with pytest.raises(AlignmentError, match="lag of 3"):
        indentation_from_captures(z_pdms=np.roll(z, 3), z_sapphire=z, ao_pdms=ao,
                                  ao_sapphire=ao, **kw)
    with pytest.raises(AlignmentError, match="nm apart"):
        indentation_from_captures(z_pdms=z + 5e-9, z_sapphire=z, ao_pdms=ao, ao_sapphire=ao,
                                  **kw)
    with pytest.raises(AlignmentError, match="not under load"):
        indentation_from_captures(d_pdms=d_s + 1e-6, d_sapphire=d_s, z_pdms=z, z_sapphire=z,
                                  contact_pdms=0.0, contact_sapphire=0.0, spring_constant=0.065)

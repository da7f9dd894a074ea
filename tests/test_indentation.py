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


def test_indentation_and_force_recover_the_truth_of_a_forward_model():
    """Captures generated from a chosen truth with the contact geometry (surface pushed past
    the free tip by z - z_contact = deflection + indentation; sapphire rigid): the function
    must return that indentation and force k x deflection, not a restatement of itself."""
    rng = np.random.default_rng(4)
    n, k = 4000, 0.065
    z = 30e-9 + 1e-9 * np.convolve(rng.standard_normal(n), np.ones(20) / 20, mode="same")
    # the truth: PDMS indentation 40 nm static plus a lagged, scaled part of the motion
    h_true = 40e-9 + 0.6 * np.convolve(z - z.mean(), np.ones(15) / 15, mode="same")
    zc_pdms, zc_sapphire = -25e-9, -8e-9  # contact points of the two force curves
    d_sapphire = z - zc_sapphire  # rigid: the tip rides the surface
    d_pdms = z - zc_pdms - h_true
    force_true = k * (z - zc_pdms - h_true)  # Hooke on the PDMS deflection
    ao = np.linspace(0, 1, n)
    ind = indentation_from_captures(d_pdms=d_pdms, d_sapphire=d_sapphire, z_pdms=z,
                                    z_sapphire=z.copy(), contact_pdms=zc_pdms,
                                    contact_sapphire=zc_sapphire, spring_constant=k,
                                    ao_pdms=ao, ao_sapphire=ao.copy())
    np.testing.assert_allclose(ind.indentation, h_true, rtol=0, atol=1e-15)
    np.testing.assert_allclose(ind.force, force_true, rtol=1e-12)
    assert ind.static_indentation == pytest.approx(h_true.mean(), abs=1e-15)
    assert ind.normal_load == pytest.approx(force_true.mean(), rel=1e-12)
    assert ind.lag_samples == 0
    # a contact point off by 2 nm moves the whole indentation by those 2 nm
    off = indentation_from_captures(d_pdms=d_pdms, d_sapphire=d_sapphire, z_pdms=z,
                                    z_sapphire=z.copy(), contact_pdms=zc_pdms - 2e-9,
                                    contact_sapphire=zc_sapphire, spring_constant=k)
    np.testing.assert_allclose(off.indentation, h_true + 2e-9, rtol=0, atol=1e-15)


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

"""Pure viscoelastic-analysis numerics: Prony series, Lee-Radok estimation, Prony fitting.

All functions work on numpy arrays in SI units (N, m, s, Hz, Pa, 1/Pa) and do no I/O.
See docs/analysis.md for the equations and conventions.
"""

from .lee_radok import (
    ComplianceSpectrum,
    contact_constant,
    default_segment_length,
    estimate_complex_compliance,
    estimate_complex_compliance_periodic,
)
from .prony import (
    SEED_PDMS,
    PronySeries,
    complex_compliance,
    creep_compliance,
    instantaneous_compliance,
    instantaneous_modulus,
    relaxed_modulus,
)
from .prony_fit import PronyFit, coherence_weights, default_tau_bounds, fit_prony

__all__ = [
    "SEED_PDMS",
    "ComplianceSpectrum",
    "PronyFit",
    "PronySeries",
    "coherence_weights",
    "complex_compliance",
    "contact_constant",
    "creep_compliance",
    "default_segment_length",
    "default_tau_bounds",
    "estimate_complex_compliance",
    "estimate_complex_compliance_periodic",
    "fit_prony",
    "instantaneous_compliance",
    "instantaneous_modulus",
    "relaxed_modulus",
]

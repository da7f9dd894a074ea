"""Contact mechanics as data: tip geometry functions f(h) (Sneddon), DMT adhesion, and
viscoelastic material models (Prony, KWW) as frozen specs registered once.

Pure numerics over numpy arrays, SI units; used by the analysis (spmdaq.analysis).
"""

from .adhesion import contact_force, pull_off_force
from .geometry import TIP_SHAPES, TipShape, geometry_function, tip_shape
from .materials import MATERIALS, MaterialModel, kww_realisation, kww_series, material

__all__ = ["MATERIALS", "TIP_SHAPES", "MaterialModel", "TipShape", "contact_force",
           "geometry_function", "kww_realisation", "kww_series", "material", "pull_off_force",
           "tip_shape"]

"""The fitting energy: batched over a population (GA) and with its analytic gradient (SGD).

See :class:`Objective` for the definition and :mod:`engine.objective._params` for the parameter
vector ``x = [α, β, ρ]``.
"""

from ._objective import Objective, euler_matrices
from ._multi import MultiLayout, MultiPhotoObjective
from ._params import (LIGHT_NAMES, N_RHO, POSE_NAMES, RHO, RHO_NAMES, ParameterLayout,
                      direction_angles, light_direction)

__all__ = ["Objective", "MultiPhotoObjective", "MultiLayout", "ParameterLayout", "RHO_NAMES", "RHO", "N_RHO", "POSE_NAMES", "LIGHT_NAMES",
           "light_direction", "direction_angles", "euler_matrices"]

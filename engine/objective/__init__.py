"""The fitting energy: batched over a population (GA) and with its analytic gradient (SGD).

See :class:`Objective` for the definition and :mod:`engine.objective._params` for the parameter
vector ``x = [α, β, ρ]``.
"""

from ._consistency import PhotoConsistency
from ._information import BLOCK_LENGTHS, block_scale, score_noise
from ._kernel import preload as preload_kernels
from ._objective import Objective, euler_matrices, set_population_threads
from ._multi import MultiLayout, MultiPhotoObjective
from ._params import (LIGHT_NAMES, N_RHO, POSE_NAMES, RHO, RHO_NAMES, ParameterLayout,
                      direction_angles, light_direction)

__all__ = ["Objective", "MultiPhotoObjective", "MultiLayout", "ParameterLayout", "RHO_NAMES", "RHO", "N_RHO", "POSE_NAMES", "LIGHT_NAMES",
           "light_direction", "direction_angles", "euler_matrices", "PhotoConsistency", "BLOCK_LENGTHS",
           "block_scale", "score_noise", "preload_kernels", "set_population_threads"]

"""``engine.fit(image, model, method="ga"|"sgd", ...) -> FitResult``: one API for both fitting engines.

Data flow, one private module per part::

    _pipeline  photo ─► landmarks ─► initial pose (+ linear landmark shape) ─► objective ─► light
    _stages    ─► optimiser (GA | SGD runner), coarse-to-fine stages
    _pipeline  ─► FitResult (coefficients, camera, light, mesh, energy history, timings)

``_options`` holds :class:`FitOptions` and the GA defaults, ``_result`` :class:`FitResult` and
:class:`FitProgress`.
"""

from ._options import (GA_DEFAULTS, GA_DEFAULTS_PHOTO_ONLY, GA_GENERATIONS, METHODS, SGD_DEFAULTS, FitError,
                       FitOptions)
from ._multi import fit_multi
from ._pipeline import fit
from ._result import LANDMARK_SOURCES, FitProgress, FitResult, PhotoFit

__all__ = ["fit", "fit_multi", "PhotoFit", "FitOptions", "FitProgress", "FitResult", "FitError", "METHODS", "GA_DEFAULTS",
           "GA_DEFAULTS_PHOTO_ONLY", "GA_GENERATIONS", "SGD_DEFAULTS", "LANDMARK_SOURCES"]

"""``engine.fit(photo | [photos], model, method="ga"|"sgd", ...) -> FitResult``: one pipeline for one
photo or several, both fitting engines.

Data flow, one private module per part::

    _landmarks   photo ─► landmarks (given, detected or none) and their noise
    _start       ─► initial pose (the landmarks' MAP pose, focal and shape) ─► the photo's energy term
    _noise       ─► the photo term's noise, measured on its residuals (EM)
    _one_moment  ─► photos of one moment compared with each other
    _stages      ─► optimiser (GA | SGD runner), coarse-to-fine stages
    _identity_check  ─► several photos: a photo of somebody else left out
    _pipeline    ─► FitResult (the shared face, one PhotoFit per photo)

``_options`` holds :class:`FitOptions` and the optimisers' defaults, ``_result`` :class:`FitResult`,
:class:`PhotoFit` and :class:`FitProgress`, ``_expression`` the model as the fit sees it,
``_resolution`` the pixels a fit works at, ``_robust`` the photo term's robust likelihood.
"""

from ._options import (GA_DEFAULTS, GA_DEFAULTS_PHOTO_ONLY, GA_GENERATIONS, METHODS, SGD_DEFAULTS, FitError,
                       FitOptions)
from ._pipeline import fit
from ._result import LANDMARK_SOURCES, FitProgress, FitResult, PhotoFit

__all__ = ["fit", "PhotoFit", "FitOptions", "FitProgress", "FitResult", "FitError", "METHODS", "GA_DEFAULTS",
           "GA_DEFAULTS_PHOTO_ONLY", "GA_GENERATIONS", "SGD_DEFAULTS", "LANDMARK_SOURCES"]

"""facefit's numerical engine: pure numpy/scipy, no web or queue imports.

Data flow, one sub-package per step::

    io / landmarks  →  pose  →  render + objective  →  optimise (ga | sgd)  →  output (glb, report)

and, offline, ``model.build`` turns prototype scans into the morphable model every fit uses.
"""

from .model import ModelFormatError, MorphableModel, load_model

__all__ = ["MorphableModel", "ModelFormatError", "load_model"]

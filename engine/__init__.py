"""facefit's numerical engine: pure numpy/scipy, no web or queue imports.

Data flow, one sub-package per step::

    io (photo) → landmarks → pose (initial camera) → render + objective → optimise (ga | sgd)
        → output (mesh.glb, report.json, overlay.png, neutral.glb)

and, offline, ``registration`` brings prototype scans into one topology and ``model.build_model``
turns them into the morphable model every fit uses; ``metrics`` is the benchmark's scan-to-mesh
error and ``bench`` the benchmarks.

The public names below are loaded lazily (PEP 562, :mod:`engine._lazy`) so that ``import engine``
stays cheap for the web service, which needs only the image loader and the model type;
``__init__.pyi`` lists them for type checkers.
"""

from engine._lazy import attach

__getattr__, __dir__, __all__ = attach(__name__, {
    # the morphable model
    "MorphableModel": "engine.model", "ModelFormatError": "engine.model", "load_model": "engine.model",
    "synthetic_model": "engine.model", "build_model": "engine.model",
    # input
    "load_image": "engine.io", "ImageError": "engine.io", "read_pts": "engine.io",
    "detect_landmarks": "engine.landmarks", "validate_landmarks": "engine.landmarks",
    "parse_landmarks": "engine.landmarks", "NoFaceError": "engine.landmarks",
    # fitting
    "fit": "engine.fitting", "FitOptions": "engine.fitting", "FitResult": "engine.fitting",
    "FitProgress": "engine.fitting", "FitError": "engine.fitting", "PhotoFit": "engine.fitting",
    # (not ``render``: that name is the sub-package engine.render, which import sets on engine)
    "Camera": "engine.render", "Light": "engine.render", "project": "engine.render",
    "estimate_pose": "engine.pose",
    "GeneticOptimizer": "engine.optimise", "genetic_minimize": "engine.optimise",
    "StochasticGradientDescent": "engine.optimise", "sgd_minimize": "engine.optimise",
    # output and evaluation
    "export_glb": "engine.output", "make_report": "engine.output", "render_overlay": "engine.output",
    "write_outputs": "engine.output", "scan_to_mesh_error": "engine.metrics",
})

"""The morphable model: its type and file format (:mod:`._format`), and how it is built from
prototype scans (:func:`build_model`: :mod:`engine.registration`, then :mod:`._procrustes` and
:mod:`._pca`) or imported from published models (:mod:`._importers`); an expression space from the
ICT-FaceKit shapes (:func:`add_ict_expressions`, :mod:`._expressions`).

The names are loaded lazily (:mod:`engine._lazy`): a fit needs the file format alone, and the
builders import scipy's sparse solvers and spatial trees; ``__init__.pyi`` lists them."""

from engine._lazy import attach

__getattr__, __dir__, __all__ = attach(__name__, {
    # the type and its file
    "MorphableModel": "._format", "ModelFormatError": "._format", "load_model": "._format",
    "SCHEMA": "._format", "SCHEMA_VERSION": "._format",
    "ModelHeader": "._header", "read_model_header": "._header",
    "synthetic_model": "._synthetic",
    # building and importing
    "build_model": "._build", "BuildReport": "._build", "LICENCE": "._build",
    "generalised_procrustes": "._procrustes", "canonical_frame": "._procrustes",
    "pca": "._pca", "PcaResult": "._pca",
    "import_ict": "._importers", "import_sfm": "._importers", "read_eos_model": "._importers",
    "SKIN_GREY": "._importers",
    "add_ict_expressions": "._expressions", "transfer_ict_shapes": "._expressions",
    "lip_gaps": "._neutralise", "lip_gap_per_sigma": "._neutralise",
})

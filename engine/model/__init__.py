"""The morphable model: its type and file format (:mod:`._format`), and how it is built from
prototype scans (:func:`build_model`: :mod:`engine.registration`, then :mod:`._procrustes` and
:mod:`._pca`) or imported from published models (:mod:`._importers`); an expression space from the
ICT-FaceKit shapes (:func:`add_ict_expressions`, :mod:`._expressions`)."""

from ._build import LICENCE, BuildReport, build_model
from ._expressions import add_ict_expressions, transfer_ict_shapes
from ._format import SCHEMA, SCHEMA_VERSION, ModelFormatError, MorphableModel, load_model
from ._header import ModelHeader, read_model_header
from ._importers import SKIN_GREY, import_ict, import_sfm, read_eos_model
from ._pca import PcaResult, pca
from ._procrustes import canonical_frame, generalised_procrustes
from ._synthetic import synthetic_model

__all__ = ["MorphableModel", "ModelFormatError", "load_model", "synthetic_model", "SCHEMA", "SCHEMA_VERSION",
           "ModelHeader", "read_model_header",
           "build_model", "BuildReport", "LICENCE", "generalised_procrustes", "canonical_frame", "pca",
           "PcaResult", "import_ict", "import_sfm", "read_eos_model", "SKIN_GREY", "add_ict_expressions",
           "transfer_ict_shapes"]

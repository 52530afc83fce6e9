"""The morphable model: its type and file format (:mod:`._format`), and how it is built
from prototype scans (:mod:`engine.model.build`)."""

from ._format import SCHEMA, SCHEMA_VERSION, ModelFormatError, MorphableModel, load_model
from ._synthetic import synthetic_model

__all__ = ["MorphableModel", "ModelFormatError", "load_model", "synthetic_model", "SCHEMA", "SCHEMA_VERSION"]

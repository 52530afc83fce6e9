# the public names of engine.model for type checkers; at run time they are imported lazily (engine/_lazy.py)
from ._build import BuildReport as BuildReport
from ._build import LICENCE as LICENCE
from ._build import build_model as build_model
from ._expressions import add_ict_expressions as add_ict_expressions
from ._expressions import transfer_ict_shapes as transfer_ict_shapes
from ._format import ModelFormatError as ModelFormatError
from ._format import MorphableModel as MorphableModel
from ._format import SCHEMA as SCHEMA
from ._format import SCHEMA_VERSION as SCHEMA_VERSION
from ._format import load_model as load_model
from ._header import ModelHeader as ModelHeader
from ._header import read_model_header as read_model_header
from ._importers import SKIN_GREY as SKIN_GREY
from ._importers import import_ict as import_ict
from ._importers import import_sfm as import_sfm
from ._importers import read_eos_model as read_eos_model
from ._neutralise import lip_gap_per_sigma as lip_gap_per_sigma
from ._neutralise import lip_gaps as lip_gaps
from ._pca import PcaResult as PcaResult
from ._pca import pca as pca
from ._procrustes import canonical_frame as canonical_frame
from ._procrustes import generalised_procrustes as generalised_procrustes
from ._synthetic import synthetic_model as synthetic_model

__all__ = ["BuildReport", "LICENCE", "ModelFormatError", "ModelHeader", "MorphableModel",
           "PcaResult", "SCHEMA", "SCHEMA_VERSION", "SKIN_GREY", "add_ict_expressions",
           "build_model", "canonical_frame", "generalised_procrustes", "import_ict", "import_sfm",
           "lip_gap_per_sigma", "lip_gaps", "load_model", "pca", "read_eos_model", "read_model_header", "synthetic_model",
           "transfer_ict_shapes"]

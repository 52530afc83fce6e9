# the public names of engine for type checkers; at run time they are imported lazily (engine/_lazy.py)
from .fitting import FitError as FitError
from .fitting import FitOptions as FitOptions
from .fitting import FitProgress as FitProgress
from .fitting import FitResult as FitResult
from .fitting import PhotoFit as PhotoFit
from .fitting import fit as fit
from .io import ImageError as ImageError
from .io import load_image as load_image
from .io import read_pts as read_pts
from .landmarks import NoFaceError as NoFaceError
from .landmarks import detect_landmarks as detect_landmarks
from .landmarks import parse_landmarks as parse_landmarks
from .landmarks import validate_landmarks as validate_landmarks
from .metrics import scan_to_mesh_error as scan_to_mesh_error
from .model import ModelFormatError as ModelFormatError
from .model import MorphableModel as MorphableModel
from .model import build_model as build_model
from .model import load_model as load_model
from .model import synthetic_model as synthetic_model
from .optimise import GeneticOptimizer as GeneticOptimizer
from .optimise import StochasticGradientDescent as StochasticGradientDescent
from .optimise import genetic_minimize as genetic_minimize
from .optimise import sgd_minimize as sgd_minimize
from .output import export_glb as export_glb
from .output import make_report as make_report
from .output import render_overlay as render_overlay
from .output import write_outputs as write_outputs
from .pose import estimate_pose as estimate_pose
from .render import Camera as Camera
from .render import Light as Light
from .render import project as project

__all__ = [
    "Camera",
    "FitError",
    "FitOptions",
    "FitProgress",
    "FitResult",
    "PhotoFit",
    "GeneticOptimizer",
    "ImageError",
    "Light",
    "ModelFormatError",
    "MorphableModel",
    "NoFaceError",
    "StochasticGradientDescent",
    "build_model",
    "detect_landmarks",
    "estimate_pose",
    "export_glb",
    "fit",
    "genetic_minimize",
    "load_image",
    "load_model",
    "make_report",
    "parse_landmarks",
    "project",
    "read_pts",
    "render_overlay",
    "scan_to_mesh_error",
    "sgd_minimize",
    "synthetic_model",
    "validate_landmarks",
    "write_outputs",
]

# the public names of engine.registration for type checkers; NricpRegistration, ict_template and
# PatchResampler are imported lazily at run time (engine/_lazy.py)
from ._base import RegisteredFace as RegisteredFace
from ._base import Registration as Registration
from ._base import write_registered as write_registered
from ._nricp import NricpRegistration as NricpRegistration
from ._nricp import ScanSurface as ScanSurface
from ._nricp import graph_laplacian as graph_laplacian
from ._nricp import ict_template as ict_template
from ._pool import register_scans as register_scans
from ._registry import REGISTRATIONS as REGISTRATIONS
from ._registry import RegistrationUnavailable as RegistrationUnavailable
from .resample import PatchResampler as PatchResampler

__all__ = [
    "NricpRegistration",
    "PatchResampler",
    "REGISTRATIONS",
    "RegisteredFace",
    "Registration",
    "RegistrationUnavailable",
    "ScanSurface",
    "graph_laplacian",
    "ict_template",
    "register_scans",
    "write_registered",
]

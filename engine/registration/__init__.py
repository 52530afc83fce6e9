"""Registration: bringing prototype scans into one common mesh topology (dense correspondence).

Two methods implement the :class:`Registration` contract:

* ``"resample"`` — the paper's feature-based patch resampling, :class:`PatchResampler`
  (:mod:`engine.registration.resample`, ``docs/resample.md``);
* ``"nricp"`` — the baseline non-rigid ICP of the ICT-FaceKit template,
  :class:`NricpRegistration` (``docs/model.md``).

:data:`REGISTRATIONS` maps the names to the classes, :func:`register_scans` runs one over many
scans in a process pool; :func:`engine.model.build_model` then removes the pose and does PCA.

>>> from engine.registration import REGISTRATIONS, register_scans
>>> registration = REGISTRATIONS["nricp"]()
>>> registration.prepare(scans[:8])                         # doctest: +SKIP
>>> faces, failures = register_scans(registration, paths)    # doctest: +SKIP

The two method classes are imported on first use, so that one whose code cannot be imported
leaves the other usable (:class:`RegistrationUnavailable` says which).
"""

from engine._lazy import attach

from ._base import RegisteredFace, Registration, write_registered
from ._pool import register_scans
from ._registry import REGISTRATIONS, RegistrationUnavailable

__getattr__, __dir__, __all__ = attach(
    __name__,
    {"NricpRegistration": "._nricp", "ict_template": "._nricp", "graph_laplacian": "._nricp",
     "ScanSurface": "._nricp", "PatchResampler": ".resample"},
    eager=("RegisteredFace", "Registration", "write_registered", "register_scans", "REGISTRATIONS",
           "RegistrationUnavailable"),
)

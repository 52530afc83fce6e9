"""The registration contract shared by the correspondence methods (resampling, NICP).

A registration brings every prototype scan into one common mesh topology: the same vertices
(in the same order, each at "the same place" on every face), triangles and landmark vertex ids.
:func:`engine.model.build_model` runs it over all scans in a process pool
(:func:`engine.registration.register_scans`), then removes each scan's pose by Procrustes and
does PCA.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from engine.io import Scan


@dataclass
class RegisteredFace:
    """One scan in the common topology.

    Attributes
    ----------
    name : str
        The scan's name (``scan_XXX``).
    vertices : (N, 3) float64
        Vertex positions in the scan's own coordinates (mm).
    colours : (N, 3) float64
        RGB in [0, 1], sampled from the scan's surface.
    landmark_error_mm : float
        Mean distance of the 68 landmark vertices to the scan's annotated landmarks.
    extra : dict
        Method-specific diagnostics (iterations, residuals, seconds...).
    """

    name: str
    vertices: np.ndarray
    colours: np.ndarray
    landmark_error_mm: float
    extra: dict | None = None


class Registration(Protocol):
    """What a correspondence method provides (must be picklable: it runs in a process pool).

    Attributes
    ----------
    name : str
        ``"resample"`` or ``"nricp"``.
    triangles : (F, 3) int
        Valid after :meth:`prepare`; counter-clockwise seen from outside (+z).
    landmarks : (68,) int
        Vertex ids of the 68 iBUG landmarks in the common topology.
    uv : (N, 2) array or None
        Optional texture coordinates.
    prepare_scans : int or None, optional attribute
        How many scans :meth:`prepare` wants to see (spread over the set; ``None`` = all).
        :func:`build_model` passes 10 when the attribute is missing.

    Optionally a method ``parameters() -> dict`` (JSON-serialisable) whose result goes into
    the model's provenance.
    """

    name: str
    triangles: np.ndarray
    landmarks: np.ndarray
    uv: np.ndarray | None

    def prepare(self, scans: list[Scan]) -> None:
        """Fix the common topology (may look at a few scans)."""

    def register(self, scan: Scan) -> RegisteredFace:
        """Bring one scan into the common topology."""


def write_registered(path: str | Path, face: RegisteredFace, triangles: np.ndarray) -> None:
    """Write a registered face (common topology, scan coordinates, vertex colours) as binary PLY."""
    import trimesh

    rgba = np.concatenate([np.round(np.clip(face.colours, 0, 1) * 255),
                           np.full((len(face.vertices), 1), 255)], 1).astype(np.uint8)
    mesh = trimesh.Trimesh(face.vertices, triangles, vertex_colors=rgba, process=False)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mesh.export(path, file_type="ply")


__all__ = ["RegisteredFace", "Registration", "write_registered"]

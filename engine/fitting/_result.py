"""What :func:`engine.fit` returns (:class:`FitResult`) and reports on the way (:class:`FitProgress`)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import OptimizeResult

from ..render import Camera, Light

__all__ = ["FitResult", "FitProgress", "PhotoFit", "LANDMARK_SOURCES"]

#: Values of :attr:`FitResult.landmarks_source` for a fit with landmarks (None: photo only).
LANDMARK_SOURCES = ("given", "detected")


@dataclass
class FitProgress:
    """What the progress callback receives (about once per generation / every 10 SGD iterations)."""

    method: str
    fraction: float
    iteration: int
    best_energy: float
    evaluations: int
    seconds: float


@dataclass
class FitResult:
    """The outcome of :func:`engine.fit` (see ``docs/INTERFACES.md`` §5).

    ``landmarks2d_input`` are the landmarks the fit used and ``landmarks_source`` where they came
    from: ``"given"`` by the caller, ``"detected"`` by :func:`engine.landmarks.detect_landmarks`, or
    None for a photo-only fit. ``timings`` holds the wall seconds of each pipeline step
    (``landmarks``, ``pose``, ``objective``, ``light``, ``optimise``; they do not overlap) and
    ``total`` / ``cpu_total`` for the whole fit.
    """

    method: str
    alpha: np.ndarray
    beta: np.ndarray
    camera: Camera
    light: Light
    vertices: np.ndarray
    colours: np.ndarray
    energy: float
    energy_history: np.ndarray
    history: dict
    evaluations: int
    seconds: float
    timings: dict
    landmarks2d_input: np.ndarray | None
    landmarks2d_fitted: np.ndarray
    landmark_residuals_px: np.ndarray
    options: dict
    stopped: bool
    optimizer_result: OptimizeResult
    parameters: dict = field(default_factory=dict)   # every ρ entry by name, for reports
    landmarks_source: str | None = None              # "given", "detected", or None (photo only)
    landmark_convention: str | None = None           # "2d" (jaw on the contour), "3d", or None
    landmark_vertices: np.ndarray | None = None      # the model vertex each landmark was tied to
    focal_source: str | None = None                  # "given", "exif:…", "prior", "search", "default"
    noise: dict = field(default_factory=dict)        # the photo term's noise estimate and the MAP unit λ
    expression: np.ndarray = field(default_factory=lambda: np.zeros(0))   # expression coefficients (σ units)
    expression_names: tuple = ()                     # the model's names of those components
    photos: list = field(default_factory=list)       # several photos (issue 8): one PhotoFit each, in order
    warnings: list = field(default_factory=list)     # e.g. a photo that looks like somebody else

    @property
    def n_photos(self) -> int:
        return max(1, len(self.photos))

    def to_trimesh(self, model=None):
        """The fitted face as a :class:`trimesh.Trimesh` with vertex colours (model coordinates, mm)."""
        import trimesh

        if model is None:
            raise ValueError("to_trimesh needs the model (for its triangles)")
        rgba = np.concatenate([np.round(np.clip(self.colours, 0, 1) * 255),
                               np.full((len(self.vertices), 1), 255)], 1).astype(np.uint8)
        return trimesh.Trimesh(self.vertices, model.triangles, vertex_colors=rgba, process=False)


@dataclass
class PhotoFit:
    """One photo of a multi-photo fit (``FitResult.photos``; see ``engine.fitting._multi``).

    ``result`` is that photo's view as a single-photo :class:`FitResult` (shared identity and
    colour, its own camera, light, expression and landmarks; its ``energy`` is the photo's data
    energy), so the overlay and texture code take it as they take a one-photo fit.
    ``energy_parts`` holds its ``colour`` and ``landmarks`` terms and its ``photo_weight``; ``score``
    the identity check's excess in nats per shared coefficient (``engine.fitting._multi.identity_check``),
    ``outlier`` whether it was left out of the shared identity.
    """

    index: int
    name: str
    result: FitResult
    expression: np.ndarray | None
    energy_parts: dict
    score: float = float("nan")
    outlier: bool = False

"""What :func:`engine.fit` returns (:class:`FitResult`, one :class:`PhotoFit` per photo) and reports on
the way (:class:`FitProgress`)."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy.optimize import OptimizeResult

from ..render import Camera, Light

__all__ = ["FitResult", "FitProgress", "PhotoFit", "LANDMARK_SOURCES"]

#: Values of :attr:`PhotoFit.landmarks_source` for a photo with landmarks (None: photo only).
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


def _not_checked() -> dict:
    """The identity account of a photo no check looked at (one photo, or the check off)."""
    return {"decision": "not_checked", "ratio": None, "cut": None, "strong": None, "nats": None,
            "expected_nats": None, "compared_with": []}


@dataclass
class PhotoFit:
    """One photo of a fit: how the shared face is seen in it.

    Attributes
    ----------
    index, name : int, str
        The photo's place in the fit (0-based) and how warnings name it.
    camera : Camera
        Its camera, in the photo's own pixels.
    light : Light
    vertices : (N, 3) ndarray
        The shared identity with this photo's expression (mm, model coordinates).
    expression : (n_expression,) ndarray
        Its expression, in the model's coefficients (empty for a model without an expression space).
    parameters : dict
        Every rendering parameter ρ by name.
    landmarks2d_input, landmarks2d_fitted : (68, 2) ndarray or None
        The landmarks the fit used (None: photo only) and the fitted landmark vertices projected.
    landmark_residuals_px : (68,) ndarray
        Their distances (NaN without landmarks).
    landmarks_source : {"given", "detected"} or None
    landmark_convention : {"2d", "3d"} or None
    landmark_vertices : (68,) int ndarray
        The model vertex each landmark was tied to (the jaw's follow the contour for 2D landmarks).
    focal_source : str
        ``"given"``, ``"exif:…"``, ``"prior"`` or ``"default"`` (photo only).
    noise : dict
        The photo term's noise estimate (:class:`engine.fitting._noise.PhotoNoise` as a dict).
    energy : float
        The photo's data energy at the fit (colour + landmark terms).
    colours : (N, 3) ndarray
        The shared colour model's vertex colours (linear RGB in [0, 1]), as the overlay renders them.
    energy_parts : dict
        Its ``colour`` and ``landmarks`` terms, ``visible_fraction``, ``photo_weight`` and, with several
        photos, the identity check's figures.
    score : float
        The identity check's excess in nats per shared coefficient (NaN for one photo).
    outlier : bool
        Whether the identity check left it out of the shared identity and colour.
    faces : dict or None
        Detected landmarks: the faces the detector found, ``{"count", "box_used", "boxes", "scores",
        "detector"}`` (boxes ``(left, top, right, bottom)`` in the photo's own pixels, largest first;
        ``box_used`` the one fitted); None for given landmarks or none.
    identity : dict
        The identity check's account of it (``report.json`` ``photos[].identity``): ``decision``
        (``"same"``, ``"doubtful"``: kept with a warning, ``"left_out"``, ``"not_checked"``: one photo
        or the check off), the statistic ``ratio`` (D / E₀), its ``cut`` and ``strong`` threshold,
        ``nats`` (D), ``expected_nats`` (E₀), ``compared_with`` (the other photos' names).
    """

    index: int
    name: str
    camera: Camera
    light: Light
    vertices: np.ndarray
    expression: np.ndarray
    parameters: dict
    landmarks2d_input: np.ndarray | None
    landmarks2d_fitted: np.ndarray
    landmark_residuals_px: np.ndarray
    landmarks_source: str | None
    landmark_convention: str | None
    landmark_vertices: np.ndarray
    focal_source: str | None
    noise: dict
    energy: float
    energy_parts: dict
    colours: np.ndarray
    score: float = float("nan")
    outlier: bool = False
    faces: dict | None = None
    identity: dict = field(default_factory=_not_checked)


def _first(name: str, doc: str):
    return property(lambda self: getattr(self.views[0], name), doc=f"The first photo's {doc} (``views[0]``).")


@dataclass
class FitResult:
    """The outcome of :func:`engine.fit`: the shared face and one :class:`PhotoFit` per photo.

    The shared parts are the identity ``alpha``, the colour ``beta`` and ``colours``, the optimiser's
    record and the fit's options; ``views`` holds each photo's camera, light, expression and
    landmarks, in the photos' order. The single-photo accessors (``camera``, ``light``, ``vertices``,
    ``expression``, ``landmarks2d_input``, …) are the first photo's. ``timings`` holds the wall
    seconds of each pipeline step (they do not overlap) and ``total`` / ``cpu_total`` for the fit.
    """

    method: str
    alpha: np.ndarray
    beta: np.ndarray
    colours: np.ndarray
    energy: float
    energy_history: np.ndarray
    history: dict
    evaluations: int
    seconds: float
    timings: dict
    options: dict
    stopped: bool
    optimizer_result: OptimizeResult
    views: list
    expression_names: tuple = ()
    warnings: list = field(default_factory=list)
    consistency: dict = field(default_factory=dict)   # photos of one moment: their comparison's figures

    camera = _first("camera", "camera")
    light = _first("light", "light")
    vertices = _first("vertices", "face, with its expression")
    expression = _first("expression", "expression")
    parameters = _first("parameters", "rendering parameters")
    landmarks2d_input = _first("landmarks2d_input", "input landmarks")
    landmarks2d_fitted = _first("landmarks2d_fitted", "fitted landmarks")
    landmark_residuals_px = _first("landmark_residuals_px", "landmark residuals")
    landmarks_source = _first("landmarks_source", "landmark source")
    landmark_convention = _first("landmark_convention", "landmark convention")
    landmark_vertices = _first("landmark_vertices", "landmark vertices")
    focal_source = _first("focal_source", "focal source")
    noise = _first("noise", "photo noise")

    @property
    def n_photos(self) -> int:
        return len(self.views)

    def with_view(self, index: int = 0, **changes) -> "FitResult":
        """A copy with photo ``index``'s :class:`PhotoFit` fields changed (``dataclasses.replace`` of it)."""
        views = list(self.views)
        views[index] = replace(views[index], **changes)
        return replace(self, views=views)

    def to_trimesh(self, model=None):
        """The fitted face as a :class:`trimesh.Trimesh` with vertex colours (model coordinates, mm)."""
        import trimesh

        if model is None:
            raise ValueError("to_trimesh needs the model (for its triangles)")
        rgba = np.concatenate([np.round(np.clip(self.colours, 0, 1) * 255),
                               np.full((len(self.vertices), 1), 255)], 1).astype(np.uint8)
        return trimesh.Trimesh(self.vertices, model.triangles, vertex_colors=rgba, process=False)

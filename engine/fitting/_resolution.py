"""The pixels a fit works at: photos beyond ``FitOptions.max_pixels`` in all are fitted at one smaller
scale (the colour term samples the same K points in each photo; more resolution only costs memory),
and the result is given in each photo's own pixels."""

from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np

from ._result import FitResult

__all__ = ["working_scales", "downscale", "to_work", "in_photo_pixels"]


def working_scales(shapes, max_pixels: int) -> list[float]:
    """Per photo the factor its width and height are fitted at: 1 when all photos together have at
    most ``max_pixels``, else one common factor (rounded to whole pixels per photo) that brings them there."""
    total = sum(int(h) * int(w) for h, w, *_ in shapes)
    if total <= max_pixels:
        return [1.0] * len(shapes)
    s = math.sqrt(max_pixels / total)
    return [max(16, round(w * s)) / w for h, w, *_ in shapes]


def downscale(photo: np.ndarray, s: float) -> np.ndarray:
    """The photo at scale ``s`` (area interpolation: an anti-aliased reduction)."""
    if s == 1.0:
        return photo
    h, w = photo.shape[:2]
    size = (int(round(w * s)), max(16, int(round(h * s))))
    return cv2.resize(photo, size, interpolation=cv2.INTER_AREA)


def to_work(points, s: float) -> np.ndarray:
    """Pixel positions (0-based, integer = pixel centre) in a photo scaled by ``s``."""
    return (np.asarray(points, np.float64) + 0.5) * s - 0.5


def in_photo_pixels(result: FitResult, scales, shapes) -> FitResult:
    """The fit at the working resolution given in each photo's own pixels (camera, landmarks, face boxes)."""
    if all(s == 1.0 for s in scales):
        return result

    def back(view, s: float, shape):
        if s == 1.0:
            return view
        cam = view.camera
        camera = replace(cam, focal=cam.focal / s, cx=(cam.cx + 0.5) / s - 0.5, cy=(cam.cy + 0.5) / s - 0.5,
                         width=int(shape[1]), height=int(shape[0]))
        px = lambda a: None if a is None else (np.asarray(a, np.float64) + 0.5) / s - 0.5  # noqa: E731
        res = view.landmark_residuals_px
        faces = view.faces and {**view.faces, "box_used": px(view.faces["box_used"]), "boxes": px(view.faces["boxes"])}
        return replace(view, camera=camera, landmarks2d_input=px(view.landmarks2d_input),
                       landmarks2d_fitted=px(view.landmarks2d_fitted),
                       landmark_residuals_px=None if res is None else np.asarray(res) / s,
                       noise={**(view.noise or {}), "fitted_at_scale": s}, faces=faces)
    return replace(result, views=[back(v, scales[v.index], shapes[v.index]) for v in result.views])

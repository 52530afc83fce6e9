"""The overlay picture (``overlay.png``): the fitted face rendered over the photo, outlined, with landmarks."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

#: Opacity of the rendered face over the photo inside its silhouette.
OVERLAY_OPACITY = 0.5
#: Largest overlay (width × height): a bigger photo's overlay is drawn at one smaller scale.
OVERLAY_MAX_PIXELS = 2_000_000
INPUT_COLOUR = (40, 220, 40)    # RGB: the landmarks the fit was given (or detected)
FITTED_COLOUR = (255, 50, 50)   # RGB: the fitted mesh's landmarks, projected
OUTLINE_COLOUR = (255, 215, 0)  # RGB: the fitted face's silhouette, its eyes' and mouth's openings


def overlay_size(width: int, height: int, max_pixels: int = OVERLAY_MAX_PIXELS) -> tuple[int, int]:
    """``(width, height)`` the overlay of a ``width × height`` photo is drawn at: the photo's own, or
    scaled down to at most ``max_pixels`` (aspect kept to the pixel)."""
    if max_pixels < 1:
        raise ValueError(f"max_pixels must be at least 1, got {max_pixels}")
    if width * height <= max_pixels:
        return int(width), int(height)
    s = math.sqrt(max_pixels / (width * height))
    return max(1, math.floor(width * s)), max(1, math.floor(height * s))


def _face_window(camera, vertices: np.ndarray):
    """The camera cropped to the face's projected bounding box (rendering cost follows the face, not the
    photo), and the box's top-left pixel; None when the face is not in the picture."""
    xc = camera.to_camera(vertices)
    front = xc[:, 2] > 1e-6
    if not np.any(front):
        return None
    uv = camera.focal * xc[front, :2] / xc[front, 2:3] + (camera.cx, camera.cy)
    x0, y0 = np.maximum(np.floor(uv.min(0)).astype(int), 0)
    x1 = min(int(np.ceil(uv[:, 0].max())), camera.width - 1)
    y1 = min(int(np.ceil(uv[:, 1].max())), camera.height - 1)
    if x1 < x0 or y1 < y0:
        return None
    return replace(camera, cx=camera.cx - x0, cy=camera.cy - y0, width=x1 - x0 + 1, height=y1 - y0 + 1), (x0, y0)


def overlay_image(image: np.ndarray, result, model, *, opacity: float = OVERLAY_OPACITY, outline: bool = True,
                  draw_landmarks: bool = True, legend: bool = True,
                  max_pixels: int = OVERLAY_MAX_PIXELS) -> np.ndarray:
    """The overlay as an ``(H, W, 3)`` uint8 RGB array (see :func:`render_overlay`).

    Parameters
    ----------
    image : (H, W, 3) uint8
        The photo (RGB); resized to the fit's camera if its size differs.
    result : FitResult or PhotoFit
        The fit (its first photo) or one photo's view: camera, light, vertices, landmarks.
    model : MorphableModel
        Triangles and landmark vertices.
    opacity : float
        The rendered face's weight over the photo inside its silhouette.
    outline : bool
        Draw the silhouette's outline (and the outlines of the mesh's openings, eyes and mouth).
    draw_landmarks, legend : bool
        Draw the landmark dots and lines; the legend naming what is drawn.
    max_pixels : int
        Largest overlay (width × height); a larger camera image is drawn at one smaller scale
        (:func:`overlay_size`), the landmarks mapped to it.

    Returns
    -------
    (H', W', 3) uint8
        ``(H', W')`` is :func:`overlay_size` of the camera's image size.
    """
    import cv2

    from engine.render import render

    photo = np.asarray(image)
    if photo.ndim != 3 or photo.shape[2] != 3 or photo.dtype != np.uint8:
        raise ValueError(f"the photo must be (H, W, 3) uint8 RGB, got {photo.shape} {photo.dtype}")
    if not 0.0 <= opacity <= 1.0:
        raise ValueError(f"opacity must be in [0, 1], got {opacity}")
    camera = result.camera
    width, height = overlay_size(camera.width, camera.height, max_pixels)
    sx, sy = width / camera.width, height / camera.height
    if photo.shape[:2] != (height, width):
        shrink = width * height < photo.shape[0] * photo.shape[1]
        photo = cv2.resize(photo, (width, height), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    # pixel centres are integers: a point's position scales about the pixels' corner (-0.5, -0.5)
    drawn = replace(camera, focal=camera.focal * sx, cx=(camera.cx + 0.5) * sx - 0.5, cy=(camera.cy + 0.5) * sy - 0.5,
                    width=width, height=height)
    canvas = np.ascontiguousarray(photo[..., ::-1])     # BGR for cv2
    vertices = np.asarray(result.vertices, np.float64)
    window = _face_window(drawn, vertices)
    if window is not None:
        sub, (x0, y0) = window
        face = render(vertices, result.colours, model.triangles, sub, getattr(result, "light", None))
        region = canvas[y0:y0 + sub.height, x0:x0 + sub.width]
        mask = face.mask
        mixed = (1.0 - opacity) * region[mask] + (opacity * 255.0) * face.image[mask][:, ::-1]
        region[mask] = np.round(np.clip(mixed, 0, 255)).astype(np.uint8)
        if outline:
            contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_LIST, cv2.CHAIN_APPROX_SIMPLE,
                                           offset=(x0, y0))
            thick = max(1, round(max(width, height) / 640))
            cv2.drawContours(canvas, contours, -1, OUTLINE_COLOUR[::-1], thick, cv2.LINE_AA)
    radius = max(1, round(max(width, height) / 256))
    if draw_landmarks:
        given = getattr(result, "landmarks2d_input", None)
        fitted = getattr(result, "landmarks2d_fitted", None)
        if fitted is None:
            fitted = camera.project(vertices[np.asarray(model.landmarks)])
        fitted = _scaled(fitted, sx, sy)
        if given is not None:
            given = _scaled(given, sx, sy)
            for a, b in zip(given, fitted):
                if np.isfinite(a).all() and np.isfinite(b).all():
                    cv2.line(canvas, _pt(a), _pt(b), (200, 200, 200), 1, cv2.LINE_AA)
            for p in given:
                if np.isfinite(p).all():
                    cv2.circle(canvas, _pt(p), radius + 1, INPUT_COLOUR[::-1], -1, cv2.LINE_AA)
        for p in fitted:
            if np.isfinite(p).all():
                cv2.circle(canvas, _pt(p), radius, FITTED_COLOUR[::-1], -1, cv2.LINE_AA)
    if legend:
        entries = [("fitted face outline", OUTLINE_COLOUR)] if outline and window is not None else []
        if draw_landmarks:
            if getattr(result, "landmarks2d_input", None) is not None:
                entries.append(("input landmarks", INPUT_COLOUR))
            entries.append(("fitted landmarks", FITTED_COLOUR))
        scale = max(0.35, height / 1200)
        thick = max(1, round(scale * 2))
        y = int(22 * scale / 0.5)
        for text, colour in entries:
            cv2.putText(canvas, text, (8, y), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), thick + 2, cv2.LINE_AA)
            cv2.putText(canvas, text, (8, y), cv2.FONT_HERSHEY_SIMPLEX, scale, colour[::-1], thick, cv2.LINE_AA)
            y += int(22 * scale / 0.5)
    return canvas[..., ::-1].copy()


def _scaled(points, sx: float, sy: float) -> np.ndarray:
    """Pixel positions in the camera's image → in the overlay drawn at ``(sx, sy)`` of its size."""
    return (np.asarray(points, np.float64) + 0.5) * (sx, sy) - 0.5


def _pt(p) -> tuple[int, int]:
    return int(round(float(p[0]))), int(round(float(p[1])))


def render_overlay(image: np.ndarray, result, model, **kwargs) -> bytes:
    """PNG of the fitted face (rendered with the fitted camera and light) blended over the photo.

    Inside the fitted face's silhouette the render and the photo are mixed half and half
    (``opacity``), and the silhouette and the mesh's openings (eyes, mouth) are outlined in yellow,
    so a misplaced face shows as doubled features and an outline off the face's edge. Green dots:
    the landmarks the fit used (given or detected), red dots: the fitted mesh's landmarks projected
    with the fitted camera, grey lines join each pair. Without input landmarks (photo-only fit)
    only the red dots are drawn. A photo over ``max_pixels`` (default :data:`OVERLAY_MAX_PIXELS`)
    is drawn at one smaller scale. Keyword arguments are those of :func:`overlay_image`.
    """
    import cv2

    rgb = overlay_image(image, result, model, **kwargs)
    ok, data = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
    if not ok:  # pragma: no cover
        raise RuntimeError("PNG encoding failed")
    return data.tobytes()


__all__ = ["render_overlay", "overlay_image", "overlay_size", "OVERLAY_MAX_PIXELS", "OVERLAY_OPACITY"]

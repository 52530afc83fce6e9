"""The overlay picture (``overlay.png``): the fitted face rendered over the photo, with landmarks."""

from __future__ import annotations

import numpy as np

#: Opacity of the rendered face over the photo.
OVERLAY_OPACITY = 0.65
INPUT_COLOUR = (40, 220, 40)    # RGB: the landmarks the fit was given (or detected)
FITTED_COLOUR = (255, 50, 50)   # RGB: the fitted mesh's landmarks, projected


def overlay_image(image: np.ndarray, result, model, *, opacity: float = OVERLAY_OPACITY,
                  draw_landmarks: bool = True, legend: bool = True) -> np.ndarray:
    """The overlay as an ``(H, W, 3)`` uint8 RGB array (see :func:`render_overlay`)."""
    import cv2

    from engine.render import render

    photo = np.asarray(image)
    if photo.ndim != 3 or photo.shape[2] != 3 or photo.dtype != np.uint8:
        raise ValueError(f"the photo must be (H, W, 3) uint8 RGB, got {photo.shape} {photo.dtype}")
    camera = result.camera
    height, width = photo.shape[:2]
    sx = sy = 1.0
    if (camera.height, camera.width) != (height, width):
        # The fit saw a resized photo: draw at the camera's resolution, map landmarks accordingly.
        photo = cv2.resize(photo, (camera.width, camera.height), interpolation=cv2.INTER_AREA)
        sx, sy = camera.width / width, camera.height / height
    rendered = render(result.vertices, result.colours, model.triangles, camera, getattr(result, "light", None))
    out = photo.astype(np.float32) / 255.0
    mask = rendered.mask
    out[mask] = (1.0 - opacity) * out[mask] + opacity * rendered.image[mask]
    canvas = np.ascontiguousarray(np.round(np.clip(out, 0, 1) * 255).astype(np.uint8)[..., ::-1])  # BGR for cv2
    radius = max(1, round(max(canvas.shape[:2]) / 256))
    if draw_landmarks:
        given = getattr(result, "landmarks2d_input", None)
        fitted = getattr(result, "landmarks2d_fitted", None)
        if fitted is None:
            fitted = camera.project(np.asarray(result.vertices)[np.asarray(model.landmarks)])
        fitted = np.asarray(fitted, np.float64) * (sx, sy)
        if given is not None:
            given = np.asarray(given, np.float64) * (sx, sy)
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
        scale = max(0.35, canvas.shape[0] / 1200)
        thick = max(1, round(scale * 2))
        y = int(22 * scale / 0.5)
        entries = [("fitted landmarks", FITTED_COLOUR)]
        if getattr(result, "landmarks2d_input", None) is not None:
            entries.insert(0, ("input landmarks", INPUT_COLOUR))
        for text, colour in entries if draw_landmarks else []:
            cv2.putText(canvas, text, (8, y), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), thick + 2, cv2.LINE_AA)
            cv2.putText(canvas, text, (8, y), cv2.FONT_HERSHEY_SIMPLEX, scale, colour[::-1], thick, cv2.LINE_AA)
            y += int(22 * scale / 0.5)
    return canvas[..., ::-1].copy()


def _pt(p) -> tuple[int, int]:
    return int(round(float(p[0]))), int(round(float(p[1])))


def render_overlay(image: np.ndarray, result, model, **kwargs) -> bytes:
    """PNG of the fitted face (rendered with the fitted camera and light) blended over the photo.

    Green dots: the landmarks the fit used (given or detected), red dots: the fitted mesh's
    landmarks projected with the fitted camera, grey lines join each pair. Without input
    landmarks (photo-only fit) only the red dots are drawn.
    """
    import cv2

    rgb = overlay_image(image, result, model, **kwargs)
    ok, data = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
    if not ok:  # pragma: no cover
        raise RuntimeError("PNG encoding failed")
    return data.tobytes()


__all__ = ["render_overlay", "overlay_image"]

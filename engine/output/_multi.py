"""The extra artefacts of a fit of several photos (issue 8): ``neutral.glb``, ``overlay_2.png``, …

:func:`extra_exporters` adds them to :data:`engine.output.EXPORTERS` for a result with
``FitResult.photos`` (a single-photo fit's artefacts are unchanged); :func:`multi_report` is the
report's ``photos`` and ``warnings`` sections. ``image`` is then the list of photos, in order.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

__all__ = ["extra_exporters", "multi_report", "overlay_name", "media_type", "photo_views"]


def overlay_name(p: int) -> str:
    """The overlay of photo ``p`` (0-based): ``overlay.png`` for the first, ``overlay_2.png``, …"""
    return "overlay.png" if p == 0 else f"overlay_{p + 1}.png"


def media_type(name: str) -> str | None:
    if name.endswith(".png"):
        return "image/png"
    if name.endswith(".glb"):
        return "model/gltf-binary"
    if name.endswith(".json"):
        return "application/json"
    return None


def _images(image, n: int) -> list:
    if isinstance(image, (list, tuple)):
        if len(image) != n:
            raise ValueError(f"{len(image)} photos given for a fit of {n}")
        return list(image)
    if image is None:
        return [None] * n
    return [image] + [None] * (n - 1)


def photo_views(result, image) -> list:
    """One :class:`PhotoView` per photo of a multi-photo result (each with its own camera and light)."""
    from ._texture import PhotoView

    images = _images(image, len(result.photos))
    if any(im is None for im in images):
        raise ValueError("a texture from the photos needs every photo of the fit")
    return [PhotoView(im, pf.result.camera, pf.result.light) for im, pf in zip(images, result.photos)]


def extra_exporters(result) -> dict:
    """``{name: exporter}`` of a multi-photo result's extra artefacts (empty for one photo)."""
    photos = getattr(result, "photos", None) or []
    if not photos:
        # one photo: the identity alone beside the face with its expression, when one was fitted
        return {"neutral.glb": _neutral_glb_single} if len(getattr(result, "expression", ())) else {}
    table = {"neutral.glb": _neutral_glb}
    for p in range(1, len(photos)):
        table[overlay_name(p)] = _overlay_of(p)
    return table


def identity_vertices(result, model) -> np.ndarray:
    """The fitted identity without the photo's expression: at the expression the fit's prior was
    centred on (the model's neutral one, the mouth closed, or its mean)."""
    centre = None
    if getattr(model, "n_expression", 0) and (result.options or {}).get("expression_prior", "mean") == "neutral":
        centre = model.neutral_expression()
    return np.asarray(model.shape(result.alpha, centre), np.float64)


def _neutral_glb(result, model, image=None, *, texture: str = "photo", **options) -> bytes:
    """The shared identity without a photo's expression (:func:`identity_vertices`)."""
    from ._glb import export_glb

    neutral = replace(result, vertices=identity_vertices(result, model))
    if texture == "model":
        return export_glb(neutral, model)
    return export_glb(neutral, model, photos=photo_views(result, image))


def _neutral_glb_single(result, model, image=None, *, texture: str = "photo", **options) -> bytes:
    """One photo's identity without its expression, textured from the photo seen on the expressive face."""
    from ._glb import export_glb
    from ._texture import PhotoView

    from ._artefacts import single_photo_texture

    neutral = replace(result, vertices=identity_vertices(result, model))
    if texture == "model" or image is None:
        return export_glb(neutral, model)
    photos = [PhotoView(image, result.camera, result.light, result.vertices)]
    # the texture mesh.glb got: the photo sampled on the expressive face it shows, in the shared UVs
    return export_glb(neutral, model, photos=photos, baked=single_photo_texture(result, model, photos, options))


def _overlay_of(p: int):
    def export(result, model, image=None, **options) -> bytes:
        from ._overlay import render_overlay

        im = _images(image, len(result.photos))[p]
        if im is None:
            raise ValueError(f"{overlay_name(p)} needs photo {p + 1} of the fit")
        return render_overlay(im, result.photos[p].result, model)
    return export


def multi_report(result) -> dict:
    """The report's ``photos`` (per photo: camera, light, expression, landmarks, residuals, energy)
    and ``warnings`` sections."""
    from ._report import to_jsonable

    photos = []
    for pf in result.photos:
        r = pf.result
        res = np.asarray(r.landmark_residuals_px, np.float64)
        finite = np.isfinite(res).any()
        photos.append({
            "index": pf.index + 1, "name": pf.name, "overlay": overlay_name(pf.index),
            "camera": {"R": r.camera.R, "t": r.camera.t, "focal": r.camera.focal, "cx": r.camera.cx,
                       "cy": r.camera.cy, "width": r.camera.width, "height": r.camera.height},
            "light": {k: getattr(r.light, k) for k in ("direction", "ambient", "diffuse", "specular", "shininess",
                                                       "gain", "offset", "contrast")},
            "parameters": r.parameters, "expression": pf.expression,
            "landmarks2d": {"input": r.landmarks2d_input, "fitted": r.landmarks2d_fitted,
                            "source": r.landmarks_source or "none"},
            "landmark_residuals_px": {"per_point": res if finite else None,
                                      "mean": float(np.nanmean(res)) if finite else None,
                                      "median": float(np.nanmedian(res)) if finite else None,
                                      "max": float(np.nanmax(res)) if finite else None},
            "focal_source": r.focal_source, "energy": r.energy, "energy_parts": pf.energy_parts,
            "identity_excess_nats": pf.score, "outlier": pf.outlier})
    return to_jsonable({"photos": photos, "warnings": list(result.warnings)})

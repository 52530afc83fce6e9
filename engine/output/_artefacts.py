"""The artefacts of a fit, by file name: ``FitResult`` → bytes through one exporter table.

The command line writes them into a folder (:func:`write_outputs`), the worker stores them
(``worker.tasks``); both go through :func:`export_artefacts`, so the bytes are the same.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from ._glb import export_glb
from ._overlay import OVERLAY_MAX_PIXELS, render_overlay
from ._report import make_report, to_jsonable
from . import _texture
from ._texture import TEXTURES, PhotoView, model_uv

__all__ = ["EXPORTERS", "MEDIA_TYPES", "OUTPUT_NAMES", "export_artefacts", "report_json", "write_outputs",
           "media_type", "overlay_name", "artefact_names", "identity_vertices"]


def overlay_name(p: int) -> str:
    """The overlay of photo ``p`` (0-based): ``overlay.png`` for the first, ``overlay_2.png``, …"""
    return "overlay.png" if p == 0 else f"overlay_{p + 1}.png"


#: Media type of each kind of artefact, by file extension.
_MEDIA_BY_EXTENSION = {".glb": "model/gltf-binary", ".json": "application/json", ".png": "image/png"}


def media_type(name: str) -> str | None:
    """The media type of an artefact's file name (None: not an artefact's)."""
    return next((t for ext, t in _MEDIA_BY_EXTENSION.items() if name.endswith(ext)), None)


def _images(result, image) -> list:
    """One photo (or None) per view of ``result``."""
    n = result.n_photos
    if isinstance(image, (list, tuple)):
        if len(image) != n:
            raise ValueError(f"{len(image)} photos given for a fit of {n}")
        return list(image)
    return [image] + [None] * (n - 1)


def identity_vertices(result, model) -> np.ndarray:
    """The fitted identity without a photo's expression: at the neutral expression the fit's prior is
    centred on (the mouth closed), or the identity alone for a model without an expression space."""
    centre = model.neutral_expression() if getattr(model, "n_expression", 0) else None
    return np.asarray(model.shape(result.alpha, centre), np.float64)


def photo_texture(result, model, image, options):
    """The photos' own texture, baked once per :func:`export_artefacts` call and shared by ``mesh.glb``
    and ``neutral.glb`` (same UVs): each photo sampled on the face as it shows it (its expression)."""
    memo = options.get("memo")
    if memo is not None and "photo_texture" in memo:
        return memo["photo_texture"]
    images = _images(result, image)
    if any(im is None for im in images):
        raise ValueError("mesh.glb with texture='photo' needs every photo the fit was made on; "
                         "pass the photos, or texture='model'")
    photos = [PhotoView(im, v.camera, v.light, v.vertices) for im, v in zip(images, result.views)]
    baked = _texture.bake_photo_texture(result.vertices, result.colours, model.triangles, model_uv(model), photos, size=512)
    if memo is not None:
        memo["photo_texture"] = baked, photos
    return baked, photos


def report_json(result, model, image=None, **options) -> bytes:
    """``report.json``: :func:`make_report` as indented UTF-8 JSON (NaN/inf already ``null``)."""
    report = make_report(result, model)
    return (json.dumps(to_jsonable(report), indent=1, allow_nan=False) + "\n").encode("utf-8")


def _glb(result, model, image, texture: str, options, shown=None, morph_targets=None) -> bytes:
    """``shown`` (default ``result``) as glTF, textured from ``result``'s photos (the face they show)."""
    shown = result if shown is None else shown
    if texture == "model":
        return export_glb(shown, model, morph_targets=morph_targets)
    baked, photos = photo_texture(result, model, image, options)
    return export_glb(shown, model, photos=photos, baked=baked, morph_targets=morph_targets)


def _mesh_glb(result, model, image=None, *, texture: str = "photo", **options) -> bytes:
    """The fitted face with the first photo's expression; the expression components as morph targets."""
    return _glb(result, model, image, texture, options)


def _neutral_glb(result, model, image=None, *, texture: str = "photo", **options) -> bytes:
    """The shared identity without expression (:func:`identity_vertices`), the same texture, no morph targets."""
    neutral = result.with_view(0, vertices=identity_vertices(result, model))
    return _glb(result, model, image, texture, options, shown=neutral, morph_targets=False)


def _overlay_of(p: int):
    def export(result, model, image=None, **options) -> bytes:
        im = _images(result, image)[p]
        if im is None:
            raise ValueError(f"{overlay_name(p)} needs photo {p + 1} of the fit")
        return render_overlay(im, result.views[p], model,
                              max_pixels=options.get("overlay_max_pixels") or OVERLAY_MAX_PIXELS)
    return export


#: File name → ``exporter(result, model, image, **options) -> bytes`` (as trimesh's exporters are keyed
#: by format); each takes the options it knows (``texture``, ``overlay_max_pixels``) and ignores the others.
#: A fit of several photos adds ``overlay_2.png``, … (:func:`artefact_names`).
EXPORTERS: dict[str, Callable[..., bytes]] = {"mesh.glb": _mesh_glb, "report.json": report_json,
                                              "overlay.png": _overlay_of(0), "neutral.glb": _neutral_glb}

#: Media type of each artefact, for whoever serves them.
MEDIA_TYPES = {name: media_type(name) for name in EXPORTERS}

#: The artefacts of every fit, in the order they are made.
OUTPUT_NAMES = tuple(EXPORTERS)


def artefact_names(result) -> tuple[str, ...]:
    """The artefacts of ``result``: :data:`OUTPUT_NAMES`, and one overlay per further photo."""
    return OUTPUT_NAMES + tuple(overlay_name(p) for p in range(1, result.n_photos))


def _exporter(name: str):
    if name in EXPORTERS:
        return EXPORTERS[name]
    if name.startswith("overlay_") and name.endswith(".png") and name[8:-4].isdigit():
        return _overlay_of(int(name[8:-4]) - 1)
    return None


def export_artefacts(result, model, image, names: Iterable[str] | None = None, *,
                     texture: str = "photo", overlay_max_pixels: int = OVERLAY_MAX_PIXELS) -> dict[str, bytes]:
    """The artefacts' bytes, ``{name: bytes}``.

    Parameters
    ----------
    result : FitResult
    model : MorphableModel
        The model the fit used (triangles, UVs, landmark vertices, provenance).
    image : (H, W, 3) uint8 or None, or a list of photos
        The photo; for a fit of several photos the list of them, in order (``overlay_2.png``, … are
        added).
    names : iterable of str, optional
        Which artefacts (default all: :func:`artefact_names`).
    texture : "photo" | "model"
        ``mesh.glb``'s texture: the photo baked in as albedo where the fitted face is visible
        (the model colour elsewhere; ``engine.output.bake_photo_texture``), or the colour
        model's vertex colours only.
    overlay_max_pixels : int
        Largest overlay (width × height); a bigger photo's overlay is drawn at one smaller scale
        (``engine.output.overlay_size``).

    Returns
    -------
    dict
        ``{name: bytes}`` in the order of ``names``.
    """
    known = artefact_names(result)
    names = known if names is None else tuple(names)
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ValueError(f"unknown artefact(s) {unknown}; known: {list(known)}")
    table = {name: _exporter(name) for name in names}
    if texture not in TEXTURES:
        raise ValueError(f"texture must be one of {', '.join(TEXTURES)}, not {texture!r}")
    if int(overlay_max_pixels) < 1:
        raise ValueError(f"overlay_max_pixels must be at least 1, got {overlay_max_pixels}")
    memo: dict = {}                           # work the exporters share (the photo texture)
    options = {"texture": texture, "memo": memo, "overlay_max_pixels": int(overlay_max_pixels)}
    with one_blas_thread():
        # the overlay on a second thread while the meshes bake (both mostly in numpy and OpenCV,
        # which release the interpreter lock); each artefact's bytes are made as on one thread
        aside = None
        if "overlay.png" in names and len(names) > 1:
            from concurrent.futures import ThreadPoolExecutor
            pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="facefit-overlay")
            aside = pool.submit(table["overlay.png"], result, model, image, **options)
            pool.shutdown(wait=False)
        try:
            return {name: aside.result() if aside is not None and name == "overlay.png"
                    else table[name](result, model, image, **options) for name in names}
        finally:
            if aside is not None:
                aside.cancel() or aside.exception()     # never leave it running past the BLAS limit


def one_blas_thread():
    """BLAS on one thread while exporting: its products are (M, 3) @ (3, 3), where threads cost more
    than they share (the products are the same on any number of threads)."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - threadpoolctl missing: as many threads as BLAS likes
        from contextlib import nullcontext
        return nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


def write_outputs(result, model, image, out_dir: str | os.PathLike, *,
                  names: Iterable[str] | None = None, texture: str = "photo",
                  overlay_max_pixels: int = OVERLAY_MAX_PIXELS) -> dict[str, Path]:
    """Write the artefacts (:func:`export_artefacts`, same ``names``, ``texture`` and
    ``overlay_max_pixels``) into ``out_dir`` (created if needed).

    Returns
    -------
    dict
        ``{name: path}``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {}
    for name, data in export_artefacts(result, model, image, names, texture=texture,
                                       overlay_max_pixels=overlay_max_pixels).items():
        paths[name] = out / name
        paths[name].write_bytes(data)
    return paths

"""The artefacts of a fit, by file name: ``FitResult`` → bytes through one exporter table.

The command line writes them into a folder (:func:`write_outputs`), the worker stores them
(``worker.tasks``); both go through :func:`export_artefacts`, so the bytes are the same.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Callable, Iterable

from ._glb import export_glb
from ._multi import extra_exporters, multi_report, photo_views
from ._overlay import render_overlay
from ._report import make_report
from ._texture import TEXTURES, PhotoView

__all__ = ["EXPORTERS", "MEDIA_TYPES", "OUTPUT_NAMES", "export_artefacts", "report_json", "write_outputs"]


def report_json(result, model, image=None, **options) -> bytes:
    """``report.json``: :func:`make_report` as indented UTF-8 JSON (NaN/inf already ``null``)."""
    report = make_report(result, model)
    if getattr(result, "photos", None):       # several photos (issue 8): per-photo sections
        report.update(multi_report(result))
    return (json.dumps(report, indent=1, allow_nan=False) + "\n").encode("utf-8")


def _mesh_glb(result, model, image=None, *, texture: str = "photo", **options) -> bytes:
    if texture == "model":
        return export_glb(result, model)
    if image is None:
        raise ValueError("mesh.glb with texture='photo' needs the photo the fit was made on; "
                         "pass the image, or texture='model'")
    if getattr(result, "photos", None):       # several photos (issue 8): one view per photo
        return export_glb(result, model, photos=photo_views(result, image))
    photos = [PhotoView(image, result.camera, result.light)]
    return export_glb(result, model, photos=photos, baked=single_photo_texture(result, model, photos, options))


def single_photo_texture(result, model, photos, options):
    """The photo texture of a one-photo fit, baked once per :func:`export_artefacts` call (``mesh.glb``
    and ``neutral.glb`` share it: same UVs, same photo seen on the same fitted face)."""
    memo = options.get("memo")
    if memo is not None and "photo_texture" in memo:
        return memo["photo_texture"]
    from ._texture import bake_photo_texture, model_uv

    uv = model_uv(model)
    baked = bake_photo_texture(result.vertices, result.colours, model.triangles, uv, photos, size=512)
    if memo is not None:
        memo["photo_texture"] = baked
    return baked


def _overlay_png(result, model, image, **options) -> bytes:
    if isinstance(image, (list, tuple)):      # several photos (issue 8): the first one's
        image = image[0]
    if image is None:
        raise ValueError("overlay.png needs the photo the fit was made on")
    return render_overlay(image, result, model)


#: File name → ``exporter(result, model, image, **options) -> bytes`` (as trimesh's exporters are keyed
#: by format); each takes the options it knows (``texture``) and ignores the others.
EXPORTERS: dict[str, Callable[..., bytes]] = {"mesh.glb": _mesh_glb, "report.json": report_json,
                                              "overlay.png": _overlay_png}

#: Media type of each artefact, for whoever serves them.
MEDIA_TYPES = {"mesh.glb": "model/gltf-binary", "report.json": "application/json", "overlay.png": "image/png"}

#: The artefacts of a fit, in the order they are made.
OUTPUT_NAMES = tuple(EXPORTERS)


def export_artefacts(result, model, image, names: Iterable[str] | None = None, *,
                     texture: str = "photo") -> dict[str, bytes]:
    """The artefacts' bytes, ``{name: bytes}``.

    Parameters
    ----------
    result : FitResult
    model : MorphableModel
        The model the fit used (triangles, UVs, landmark vertices, provenance).
    image : (H, W, 3) uint8 or None, or a list of photos
        The photo (for ``overlay.png``); for a fit of several photos the list of them, in order
        (``neutral.glb``, ``overlay_2.png``, … are added: :mod:`engine.output._multi`).
    names : iterable of str, optional
        Which artefacts (keys of :data:`EXPORTERS`; default all).
    texture : "photo" | "model"
        ``mesh.glb``'s texture: the photo baked in as albedo where the fitted face is visible
        (the model colour elsewhere; ``engine.output.bake_photo_texture``), or the colour
        model's vertex colours only.

    Returns
    -------
    dict
        ``{"mesh.glb": bytes, "report.json": bytes, "overlay.png": bytes}`` (or the ``names`` asked for).
    """
    table = {**EXPORTERS, **extra_exporters(result)}   # + neutral.glb, overlay_2.png, … for several photos
    names = tuple(table) if names is None else tuple(names)
    unknown = [n for n in names if n not in table]
    if unknown:
        raise ValueError(f"unknown artefact(s) {unknown}; known: {list(table)}")
    if texture not in TEXTURES:
        raise ValueError(f"texture must be one of {', '.join(TEXTURES)}, not {texture!r}")
    memo: dict = {}                           # work the exporters share (the photo texture)
    with _one_blas_thread():
        # the overlay on a second thread while the meshes bake (both mostly in numpy and OpenCV,
        # which release the interpreter lock); each artefact's bytes are made as on one thread
        aside = None
        if "overlay.png" in names and len(names) > 1:
            from concurrent.futures import ThreadPoolExecutor
            pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="facefit-overlay")
            aside = pool.submit(table["overlay.png"], result, model, image, texture=texture, memo=memo)
            pool.shutdown(wait=False)
        try:
            return {name: aside.result() if aside is not None and name == "overlay.png"
                    else table[name](result, model, image, texture=texture, memo=memo) for name in names}
        finally:
            if aside is not None:
                aside.cancel() or aside.exception()     # never leave it running past the BLAS limit


def _one_blas_thread():
    """BLAS on one thread while exporting: its products are (M, 3) @ (3, 3), where threads cost more
    than they share (the products are the same on any number of threads)."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - threadpoolctl missing: as many threads as BLAS likes
        from contextlib import nullcontext
        return nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


def write_outputs(result, model, image, out_dir: str | os.PathLike, *,
                  names: Iterable[str] | None = None, texture: str = "photo") -> dict[str, Path]:
    """Write the artefacts (:func:`export_artefacts`, same ``names`` and ``texture``) into ``out_dir``
    (created if needed).

    Returns
    -------
    dict
        ``{"mesh.glb": path, "report.json": path, "overlay.png": path}``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {}
    for name, data in export_artefacts(result, model, image, names, texture=texture).items():
        paths[name] = out / name
        paths[name].write_bytes(data)
    return paths

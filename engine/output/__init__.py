"""Outputs of a fit: the textured mesh (``mesh.glb``), the report (``report.json``), the overlay (``overlay.png``).

``mesh.glb``'s texture is the photo's own (:func:`bake_photo_texture`, ``texture="photo"``, the
default) or the colour model's (``texture="model"``); its expression components are morph targets
(:func:`expression_morph_targets`, with the sliders' directions :func:`expression_controls`).

:func:`export_artefacts` turns a ``FitResult`` into each artefact's bytes through :data:`EXPORTERS`
(keyed by file name); :func:`write_outputs` writes them into a folder.
"""

from __future__ import annotations

from ._artefacts import (EXPORTERS, MEDIA_TYPES, OUTPUT_NAMES, artefact_names, export_artefacts, media_type,
                         one_blas_thread, overlay_name, report_json, write_outputs)
from ._glb import MM_TO_METRES, bake_texture, export_glb, srgb_to_linear, write_glb
from ._morph import MorphTargets, expression_controls, expression_morph_targets
from ._overlay import OVERLAY_MAX_PIXELS, overlay_image, overlay_size, render_overlay
from ._report import REPORT_KEYS, REPORT_VERSION, facefit_version, make_report, to_jsonable
from ._texture import (TEXTURES, PhotoTexture, PhotoView, bake_photo_texture, bilinear, disc_uv, prepare_bake,
                       texel_surface)

__all__ = ["export_glb", "write_glb", "bake_texture", "srgb_to_linear", "MM_TO_METRES", "make_report",
           "REPORT_KEYS", "REPORT_VERSION", "to_jsonable", "facefit_version", "render_overlay", "overlay_image",
           "overlay_size", "OVERLAY_MAX_PIXELS", "write_outputs", "export_artefacts", "report_json", "EXPORTERS",
           "MEDIA_TYPES", "OUTPUT_NAMES",
           "bake_photo_texture", "disc_uv", "prepare_bake", "texel_surface", "PhotoView", "PhotoTexture",
           "TEXTURES", "bilinear", "one_blas_thread", "artefact_names", "media_type", "overlay_name",
           "MorphTargets", "expression_controls", "expression_morph_targets"]

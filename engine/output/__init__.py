"""Outputs of a fit: the textured mesh (``mesh.glb``), the report (``report.json``), the overlay (``overlay.png``)."""

from __future__ import annotations

import json
import os
from pathlib import Path

from ._glb import MM_TO_METRES, bake_texture, export_glb, srgb_to_linear, write_glb
from ._overlay import overlay_image, render_overlay
from ._report import REPORT_KEYS, REPORT_VERSION, facefit_version, make_report, to_jsonable

#: The files :func:`write_outputs` writes.
OUTPUT_NAMES = ("mesh.glb", "report.json", "overlay.png")


def write_outputs(result, model, image, out_dir: str | os.PathLike, *,
                  landmarks_source: str | None = None) -> dict[str, Path]:
    """Write ``mesh.glb``, ``report.json`` and ``overlay.png`` into ``out_dir`` (created if needed).

    ``landmarks_source`` ("given", "detected" or "none") is recorded in the report.

    Returns
    -------
    dict
        ``{"mesh.glb": path, "report.json": path, "overlay.png": path}``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {name: out / name for name in OUTPUT_NAMES}
    export_glb(result, model, paths["mesh.glb"])
    paths["report.json"].write_text(json.dumps(make_report(result, model, landmarks_source=landmarks_source), indent=1, allow_nan=False) + "\n",
                                    encoding="utf-8")
    paths["overlay.png"].write_bytes(render_overlay(image, result, model))
    return paths


__all__ = ["export_glb", "write_glb", "bake_texture", "srgb_to_linear", "MM_TO_METRES", "make_report",
           "REPORT_KEYS", "REPORT_VERSION", "to_jsonable", "facefit_version", "render_overlay", "overlay_image",
           "write_outputs", "OUTPUT_NAMES"]

"""Benchmark of the patch-resampling correspondence (``python -m engine.bench.resample_quality``).

Registers scans with :class:`engine.model.build._resample.PatchResampler`, reports seconds per scan, the
registered-landmark error against the annotated landmarks, the vertex / triangle counts, and renders the
mean of the registered scans (after similarity Procrustes) frontally and in profile to ``out/``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def _vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    face_normals = np.cross(vertices[triangles[:, 1]] - vertices[triangles[:, 0]],
                            vertices[triangles[:, 2]] - vertices[triangles[:, 0]])
    normals = np.zeros_like(vertices)
    for corner in range(3):
        np.add.at(normals, triangles[:, corner], face_normals)
    return normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)


def render_orthographic(vertices: np.ndarray, triangles: np.ndarray, colours: np.ndarray | None = None,
                        *, view: str = "front", size: int = 512, samples_per_pixel: float = 6.0,
                        rng: np.random.Generator | None = None) -> np.ndarray:
    """Render a mesh orthographically with Lambert shading; returns an RGB uint8 image.

    The triangles are splatted as random barycentric samples (about ``samples_per_pixel`` per covered
    pixel) into a z-buffer, so no rasteriser is needed. ``view`` is ``"front"`` (looking down -z) or
    ``"profile"`` (the subject's right side, looking down +x... i.e. from -x).
    """
    rng = np.random.default_rng(0) if rng is None else rng
    vertices = np.asarray(vertices, np.float64)
    if view == "profile":
        # rotate so that the subject's right cheek (-x) faces the camera (+z)
        rotation = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
        vertices = vertices @ rotation.T
    elif view != "front":
        raise ValueError(f"view must be 'front' or 'profile', not {view!r}")
    normals = _vertex_normals(vertices, triangles)
    lo, hi = vertices[:, :2].min(0), vertices[:, :2].max(0)
    scale = 0.92 * size / (hi - lo).max()
    centre = (lo + hi) / 2
    pix = (vertices[:, :2] - centre) * scale + size / 2
    pix[:, 1] = size - 1 - pix[:, 1]  # image y down
    tri_pix = pix[triangles]
    area = 0.5 * np.abs(np.cross(tri_pix[:, 1] - tri_pix[:, 0], tri_pix[:, 2] - tri_pix[:, 0]))
    counts = np.maximum(1, np.ceil(area * samples_per_pixel)).astype(np.int64)
    tri_ids = np.repeat(np.arange(len(triangles)), counts)
    r1, r2 = rng.random(len(tri_ids)), rng.random(len(tri_ids))
    flip = r1 + r2 > 1
    r1[flip], r2[flip] = 1 - r1[flip], 1 - r2[flip]
    bary = np.stack([1 - r1 - r2, r1, r2], 1)
    corners = triangles[tri_ids]
    p2 = np.einsum("nk,nkd->nd", bary, pix[corners])
    depth = np.einsum("nk,nk->n", bary, vertices[corners, 2])
    normal = np.einsum("nk,nkd->nd", bary, normals[corners])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    if colours is None:
        albedo = np.full((len(tri_ids), 3), 0.8)
    else:
        albedo = np.einsum("nk,nkd->nd", bary, np.asarray(colours, np.float64)[corners])
    light = np.array([0.3, 0.4, 1.0]) / np.linalg.norm([0.3, 0.4, 1.0])
    shade = 0.15 + 0.85 * np.clip(np.abs(normal @ light), 0, 1)
    rgb = np.clip(albedo * shade[:, None], 0, 1)
    ix = np.clip(np.round(p2).astype(np.int64), 0, size - 1)
    flat = ix[:, 1] * size + ix[:, 0]
    order = np.lexsort((-depth, flat))  # per pixel, the nearest (largest z) sample first
    flat_sorted = flat[order]
    first = np.r_[True, flat_sorted[1:] != flat_sorted[:-1]]
    image = np.full((size * size, 3), 1.0)
    image[flat_sorted[first]] = rgb[order[first]]
    return (image.reshape(size, size, 3) * 255).round().astype(np.uint8)


def save_png(path: str | Path, image_rgb: np.ndarray) -> None:
    import cv2

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), image_rgb[:, :, ::-1])

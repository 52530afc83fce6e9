"""A small synthetic morphable model with a face-like surface, for tests and examples.

It is not built from data: the mean is a smooth height field (an ellipsoidal cap with a nose and
brow ridge, about the size of a face, mm) on a regular grid, the bases are smooth random fields
orthonormalised by QR, and the 68 landmarks are the grid vertices nearest a procedural iBUG layout
(jaw arc, brows, nose, eyes, lips in the usual order). Deterministic for a given seed.
"""

from __future__ import annotations

import numpy as np

from ._format import MorphableModel


def ibug_layout_2d() -> np.ndarray:
    """A procedural frontal iBUG-68 layout in mm (x to the subject's left, y up), 0-based order."""
    pts = []
    # 0..16 jaw: an arc from the right ear (x<0) under the chin to the left ear
    for a in np.linspace(np.pi * 0.98, np.pi * 0.02, 17):
        pts.append((-68 * np.cos(a), 5 - 70 * np.sin(a) ** 1.3))
    # 17..21 right brow, 22..26 left brow (image left to right = subject right to left)
    for x in np.linspace(-52, -12, 5):
        pts.append((x, 38 + 6 * np.cos((x + 32) / 20)))
    for x in np.linspace(12, 52, 5):
        pts.append((x, 38 + 6 * np.cos((x - 32) / 20)))
    # 27..30 nose bridge, 31..35 nostrils
    for y in np.linspace(25, -8, 4):
        pts.append((0.0, y))
    for x in np.linspace(-14, 14, 5):
        pts.append((x, -16 + 3 * abs(x) / 14))
    # 36..41 right eye, 42..47 left eye (corner, top, top, corner, bottom, bottom)
    for cx in (-32.0, 32.0):
        for a in np.deg2rad([180, 120, 60, 0, 300, 240]):
            pts.append((cx + 13 * np.cos(a), 22 + 5 * np.sin(a)))
    # 48..59 outer lip, 60..67 inner lip
    for a in np.deg2rad(np.linspace(180, -150, 12)):
        pts.append((26 * np.cos(a), -40 + 11 * np.sin(a)))
    for a in np.deg2rad([180, 135, 90, 45, 0, -45, -90, -135]):
        pts.append((20 * np.cos(a), -40 + 3 * np.sin(a)))
    return np.array(pts, dtype=np.float64)


def synthetic_model(n_shape: int = 20, n_colour: int = 20, resolution: int = 48,
                    seed: int = 0, n_expression: int = 0) -> MorphableModel:
    """A deterministic face-like model with ``resolution²`` vertices and smooth random bases.

    ``n_expression > 0`` adds an expression space: the first component opens the jaw (everything
    below the mouth moves down and back, more towards the chin), the others are smooth random
    fields orthogonalised against it. The identity and colour arrays do not depend on it.
    """
    rng = np.random.default_rng(seed)
    u = np.linspace(-1.0, 1.0, resolution)
    gx, gy = np.meshgrid(u * 80.0, u * 100.0)  # face about 160 × 200 mm
    r2 = (gx / 85.0) ** 2 + (gy / 110.0) ** 2
    z = 60.0 * np.sqrt(np.clip(1.0 - r2, 0.05, None))
    z += 22.0 * np.exp(-((gx / 9.0) ** 2 + ((gy + 2) / 22.0) ** 2))          # nose
    z += 6.0 * np.exp(-(((gy - 35) / 6.0) ** 2)) * (np.abs(gx) < 55)          # brow ridge
    z -= 6.0 * np.exp(-(((np.abs(gx) - 32) / 12.0) ** 2 + ((gy - 22) / 8.0) ** 2))  # eye sockets
    mean = np.stack([gx, gy, z], -1).reshape(-1, 3)
    n = len(mean)

    idx = np.arange(resolution * resolution).reshape(resolution, resolution)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    # grid rows go up in y, so (a, b, d) is counter-clockwise seen from +z
    triangles = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3),
                                np.stack([a, d, c], -1).reshape(-1, 3)])

    def smooth_basis(k: int) -> np.ndarray:
        # random low-frequency fields (products of cosines) orthonormalised by QR
        if k == 0:
            return np.zeros((0, n, 3))
        fx = rng.integers(0, 4, (k, 3))
        fy = rng.integers(0, 4, (k, 3))
        ph = rng.uniform(0, 2 * np.pi, (k, 3, 2))
        ux, uy = (gx / 80.0).ravel(), (gy / 100.0).ravel()
        fields = (np.cos(np.pi * fx[..., None] * ux + ph[..., 0, None])
                  * np.cos(np.pi * fy[..., None] * uy + ph[..., 1, None]))   # (k, 3, n)
        fields += 0.05 * rng.standard_normal(fields.shape)
        flat = fields.transpose(0, 2, 1).reshape(k, -1)
        q, _ = np.linalg.qr(flat.T)
        return q.T.reshape(k, n, 3)

    shape_basis = smooth_basis(n_shape)
    shape_std = (np.sqrt(n) * 4.0 / np.arange(1, n_shape + 1) ** 0.8) if n_shape else np.zeros(0)
    base = np.array([0.78, 0.58, 0.48])
    shade = 0.08 * np.exp(-((gx / 9.0) ** 2 + ((gy + 2) / 22.0) ** 2)).ravel()[:, None]
    lips = 0.15 * np.exp(-((gx / 24.0) ** 2 + ((gy + 40) / 7.0) ** 2)).ravel()[:, None]
    colour_mean = np.clip(base + shade - lips * np.array([0.0, 1.0, 0.8]), 0, 1)
    colour_basis = smooth_basis(n_colour)
    colour_std = (np.sqrt(n) * 0.05 / np.arange(1, n_colour + 1) ** 0.8) if n_colour else np.zeros(0)

    expression = {}
    if n_expression:
        # a jaw opening: below the lip line (y < -40 mm) the surface moves down and a little back
        below = np.clip((-40.0 - gy.ravel()) / 60.0, 0.0, 1.0) * (np.abs(gx.ravel()) < 70)
        jaw = np.stack([np.zeros(n), -below, -0.3 * below], 1).reshape(-1)
        fields = np.concatenate([jaw[None], smooth_basis(n_expression - 1).reshape(n_expression - 1, -1)])
        q, _ = np.linalg.qr(fields.T)
        q = q.T * np.sign(np.sum(q.T * fields, 1))[:, None]  # jaw component keeps its direction
        names = ["jaw_open"] + [f"synthetic_{k:02d}" for k in range(1, n_expression)]
        expression = dict(expression_basis=q.reshape(n_expression, n, 3),
                          expression_std=np.sqrt(n) * 3.0 / np.arange(1, n_expression + 1),
                          expression_names=names)
    layout = ibug_layout_2d()
    d2 = ((mean[None, :, :2] - layout[:, None, :]) ** 2).sum(-1)
    landmarks = np.argmin(d2, axis=1)
    uv = np.stack([(gx.ravel() / 160.0) + 0.5, (gy.ravel() / 200.0) + 0.5], -1)
    return MorphableModel(mean, shape_basis, shape_std, colour_mean, colour_basis, colour_std,
                          triangles, landmarks, uv=uv, **expression,
                          provenance={"method": "synthetic", "seed": seed, "licence": "MIT",
                                      "note": "procedural test model, not built from data"},
                          name="synthetic")

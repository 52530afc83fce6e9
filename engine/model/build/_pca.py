"""Pose removal (generalised Procrustes) and PCA of registered faces.

Procrustes: **rigid** by default. The scans are metric (mm) and a face's size is part of its
identity; a similarity Procrustes would normalise every face to the mean size and the model
could no longer say how big a face is (its 3D output would not be in true mm). Rigid alignment
removes only what is truly nuisance, each scan's pose. (``"similarity"`` is available for
comparison; the benchmark metric itself is scale-invariant.)

Canonical frame: after alignment the mean is put in the project's model frame, independent of
the scans' poses: origin at the centroid of the 51 inner landmarks, x from the right-eye to the
left-eye centre (subject's left), y up (from the mouth towards the eyes, orthogonalised), z = x × y
out of the face.

PCA: SVD of the centred data matrix ``X − X̄`` (n × 3N), so the basis rows are unit-norm and
mutually orthogonal and ``std = singular value / sqrt(n − 1)``; at most ``n − 1`` components are
meaningful.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from engine.metrics import umeyama


@dataclass
class PcaResult:
    """Mean, unit-norm basis ``(K, N, 3)``, standard deviations ``(K,)`` and total variance."""

    mean: np.ndarray
    basis: np.ndarray
    std: np.ndarray
    total_variance: float


def canonical_frame(mean_shape: np.ndarray, landmarks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation and origin putting a face in the model frame (see the module docstring).

    Returns ``(rotation (3, 3), origin (3,))`` such that ``(x − origin) @ rotation.T`` is canonical.
    """
    lm = mean_shape[landmarks]
    x_axis = lm[42:48].mean(0) - lm[36:42].mean(0)
    x_axis /= np.linalg.norm(x_axis)
    up = lm[36:48].mean(0) - lm[48:68].mean(0)
    y_axis = up - x_axis * (up @ x_axis)
    y_axis /= np.linalg.norm(y_axis)
    z_axis = np.cross(x_axis, y_axis)
    return np.stack([x_axis, y_axis, z_axis]), lm[17:68].mean(0)


def generalised_procrustes(shapes: np.ndarray, landmarks: np.ndarray, *, mode: str = "rigid",
                           iterations: int = 20, tolerance: float = 1e-6) -> tuple[np.ndarray, dict]:
    """Align shapes ``(n, N, 3)`` to their (iterated) mean; returns the aligned shapes and a report.

    Parameters
    ----------
    shapes : (n, N, 3)
        Faces in one topology, each in its own pose.
    landmarks : (68,) int
        Landmark vertex ids (used for the canonical frame of the final mean).
    mode : {"rigid", "similarity"}
        Transformations allowed per shape.
    iterations, tolerance
        Stop when the mean moves less than ``tolerance`` (RMS mm) or after ``iterations``.
    """
    if mode not in ("rigid", "similarity"):
        raise ValueError(f"procrustes mode must be 'rigid' or 'similarity', got {mode!r}")
    shapes = np.asarray(shapes, np.float64)
    if shapes.ndim != 3 or shapes.shape[2] != 3 or len(shapes) < 1:
        raise ValueError(f"shapes must be (n, N, 3), got {shapes.shape}")
    aligned = shapes - shapes.mean(axis=1, keepdims=True)
    reference = aligned[0].copy()
    rms_change = np.inf
    done = 0
    for done in range(1, iterations + 1):
        for i in range(len(aligned)):
            s, r, t = umeyama(aligned[i], reference, scaling=mode == "similarity")
            aligned[i] = s * aligned[i] @ r.T + t
        mean = aligned.mean(0)
        if mode == "similarity":  # fix the gauge: the mean keeps the first shape's size
            mean *= np.sqrt(np.sum(reference ** 2) / np.sum(mean ** 2))
        rms_change = float(np.sqrt(np.mean(np.sum((mean - reference) ** 2, 1))))
        reference = mean
        if rms_change < tolerance:
            break
    # final pass against the converged mean, then the canonical frame
    for i in range(len(aligned)):
        s, r, t = umeyama(aligned[i], reference, scaling=mode == "similarity")
        aligned[i] = s * aligned[i] @ r.T + t
    rot, origin = canonical_frame(aligned.mean(0), landmarks)
    aligned = (aligned - origin) @ rot.T
    return aligned, {"mode": mode, "iterations": done, "final_rms_change_mm": rms_change}


def pca(data: np.ndarray, n_components: int) -> PcaResult:
    """PCA of ``data (n, N, 3)`` by SVD of the centred data matrix.

    Keeps ``min(n_components, n − 1)`` components (and no more than the data's rank allows).
    """
    data = np.asarray(data, np.float64)
    n = len(data)
    if n < 2:
        raise ValueError(f"PCA needs at least 2 faces, got {n}")
    if n_components < 1:
        raise ValueError(f"n_components must be at least 1, got {n_components}")
    mean = data.mean(0)
    centred = (data - mean).reshape(n, -1)
    _, sing, vt = np.linalg.svd(centred, full_matrices=False)
    k = min(int(n_components), n - 1, len(sing))
    variances = sing ** 2 / (n - 1)
    total = float(np.sum(variances))
    # a deterministic sign: the largest-magnitude entry of each component is positive
    flip = np.sign(vt[np.arange(len(vt)), np.argmax(np.abs(vt), axis=1)])
    vt = vt * np.where(flip == 0, 1.0, flip)[:, None]
    return PcaResult(mean=mean, basis=vt[:k].reshape(k, *mean.shape), std=np.sqrt(variances[:k]),
                     total_variance=total)


__all__ = ["PcaResult", "generalised_procrustes", "canonical_frame", "pca"]

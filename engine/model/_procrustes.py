"""Pose removal of registered faces: generalised Procrustes, then the model's canonical frame.

**Rigid** by default. The scans are metric (mm) and a face's size is part of its identity; a
similarity Procrustes would normalise every face to the mean size and the model could no longer
say how big a face is (its 3D output would not be in true mm). Rigid alignment removes only what is
truly nuisance, each scan's pose. (``"similarity"`` is available for comparison; the benchmark
metric itself is scale-invariant.)

Canonical frame: after alignment the mean is put in the project's model frame, independent of
the scans' poses: origin at the centroid of the 51 inner landmarks, x from the right-eye to the
left-eye centre (subject's left), y up (from the mouth towards the eyes, orthogonalised), z = x × y
out of the face.
"""

from __future__ import annotations

import numpy as np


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


def _align_each(shapes: np.ndarray, reference: np.ndarray, scaling: bool) -> None:
    """Move every shape (in place) onto ``reference`` by its least-squares rigid or similarity map."""
    from engine.metrics import umeyama  # scipy: imported when building, `import engine.model` stays light

    for i in range(len(shapes)):
        s, r, t = umeyama(shapes[i], reference, scaling=scaling)
        shapes[i] = s * shapes[i] @ r.T + t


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
        _align_each(aligned, reference, mode == "similarity")
        mean = aligned.mean(0)
        if mode == "similarity":  # fix the gauge: the mean keeps the first shape's size
            mean *= np.sqrt(np.sum(reference ** 2) / np.sum(mean ** 2))
        rms_change = float(np.sqrt(np.mean(np.sum((mean - reference) ** 2, 1))))
        reference = mean
        if rms_change < tolerance:
            break
    # final pass against the converged mean, then the canonical frame
    _align_each(aligned, reference, mode == "similarity")
    rot, origin = canonical_frame(aligned.mean(0), landmarks)
    aligned = (aligned - origin) @ rot.T
    return aligned, {"mode": mode, "iterations": done, "final_rms_change_mm": rms_change}


__all__ = ["generalised_procrustes", "canonical_frame"]

"""Contour landmarks: jaw points 1–17 of a 2D annotation matched to the model's occluding contour.

A detector, or a person annotating a photo, puts the 17 jaw points on the face's outline as it
appears in the photo (the "2D convention"); on a turned face the far side's outline is the
cheek's silhouette, not the jaw vertices that the model's landmarks name. So for 2D-convention
landmarks each jaw point is tied, at the current pose, to the silhouette vertex of a fixed row of
candidates ("landmark marching", Zhu et al., 3DDFA, CVPR 2016, §3.2; eos's contour fitting does
the same with nearest contour vertices). The rows are built once from the model's mean: for jaw
landmark ``j`` the vertices near the line from the face centre through ``j`` (in the frontal
x–y plane), on the outer part of the face. At a pose the silhouette vertex of a row is the one
that projects furthest out along the row's direction in the image.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: 0-based jaw landmarks (iBUG 1–17).
JAW = np.arange(17)


@dataclass(frozen=True)
class ContourRows:
    """Candidate vertex rows of the jaw landmarks.

    Attributes
    ----------
    rows : list of (n_j,) int arrays
        Candidate vertex ids of jaw landmark ``j`` (the landmark's own vertex included).
    directions : (17, 3) array
        The outward direction of each row in model coordinates (unit, in the x–y plane).
    """

    rows: tuple
    directions: np.ndarray
    vertices: np.ndarray            # all candidate ids, concatenated
    offsets: np.ndarray             # row j is vertices[offsets[j]:offsets[j + 1]]

    @classmethod
    def from_model(cls, model, *, band: float | None = None, inner: float = 0.55) -> "ContourRows":
        """Rows from the model's mean shape and landmark vertices.

        Parameters
        ----------
        band : float, optional
            Half-width (mm) of a row across its direction (default: half the median spacing of
            neighbouring jaw landmarks, so rows tile the jaw without gaps).
        inner : float
            A candidate lies at least this fraction of the landmark's distance from the centre
            out along the row (keeps rows on the cheek and jaw, off the nose and mouth).
        """
        mean = np.asarray(model.shape_mean, np.float64)
        lm = np.asarray(model.landmarks)
        jaw = mean[lm[JAW]]
        # the centre: mid-height of the jaw's two upper ends, on the face's symmetry line
        centre = np.array([0.5 * (jaw[0, 0] + jaw[16, 0]), 0.5 * (jaw[0, 1] + jaw[16, 1])])
        spacing = np.median(np.linalg.norm(np.diff(jaw[:, :2], axis=0), axis=1))
        band = 0.5 * spacing if band is None else float(band)
        rel = mean[:, :2] - centre
        rows, dirs = [], []
        for j in JAW:
            d = jaw[j, :2] - centre
            reach = np.linalg.norm(d)
            d = d / reach
            t = np.array([-d[1], d[0]])
            along, across = rel @ d, rel @ t
            sel = np.flatnonzero((np.abs(across - (jaw[j, :2] - centre) @ t) <= band) & (along >= inner * reach))
            sel = np.union1d(sel, [lm[j]])
            rows.append(sel.astype(np.int64))
            dirs.append([d[0], d[1], 0.0])
        offsets = np.concatenate([[0], np.cumsum([len(r) for r in rows])])
        return cls(tuple(rows), np.asarray(dirs), np.concatenate(rows), offsets)

    def select(self, vertices: np.ndarray, camera) -> np.ndarray:
        """The silhouette vertex id of every row for a shape seen by ``camera`` → ``(17,)`` ids.

        Parameters
        ----------
        vertices : (N, 3) array
            The current shape (all model vertices, model coordinates).
        camera : engine.render.Camera
        """
        return self.select_from(np.asarray(vertices, np.float64)[self.vertices], camera)

    def select_from(self, cand: np.ndarray, camera) -> np.ndarray:
        """:meth:`select` given only the candidates' positions (``(len(vertices), 3)``, in order)."""
        uv = camera.project(cand)
        counts = np.diff(self.offsets)
        row_of = np.repeat(np.arange(len(counts)), counts)
        # each row's outward direction in the image: a short step along it from the row's centroid
        p = np.add.reduceat(cand, self.offsets[:-1], axis=0) / counts[:, None]
        a, b = camera.project(p), camera.project(p + 10.0 * self.directions)
        dirn = (b - a) / np.maximum(np.linalg.norm(b - a, axis=1, keepdims=True), 1e-9)
        score = np.nan_to_num(np.einsum("ij,ij->i", uv, dirn[row_of]), nan=-np.inf)  # behind the camera: never
        best = np.maximum.reduceat(score, self.offsets[:-1])
        first = np.flatnonzero(score >= best[row_of])
        rows, pick = np.unique(row_of[first], return_index=True)
        out = self.vertices[self.offsets[:-1]].copy()          # a row with no finite score keeps its first
        out[rows] = self.vertices[first[pick]]
        return out

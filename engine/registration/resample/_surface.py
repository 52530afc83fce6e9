"""Closest points on a scan's surface, vectorised (the projection step of the resampling).

For each query point the candidate triangles are those around its ``k`` nearest scan vertices (a KD-tree
query); the exact closest point on each candidate is computed in one batch (Ericson, *Real-Time Collision
Detection*, 5.1.5) and the nearest candidate wins. On a scan-like mesh (no sliver triangles much longer
than their neighbours) this equals the exact closest point almost always and costs a few tens of ms for
10k points, an order of magnitude less than a BVH query in pure Python.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from engine.metrics import _triangle_regions  # Ericson's region tests, one copy for both closest-point queries


class SurfaceProjector:
    """Closest-point queries and colour look-ups on one triangle mesh.

    Parameters
    ----------
    vertices : (V, 3) float
    faces : (F, 3) int
    colours : (V, 3) float, optional
    k : int
        How many nearest vertices supply candidate triangles.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, colours: np.ndarray | None = None, k: int = 3):
        self.vertices = np.asarray(vertices, np.float64)
        self.faces = np.asarray(faces, np.int64)
        self.colours = None if colours is None else np.asarray(colours, np.float64)
        self.k = int(k)
        self.tree = cKDTree(self.vertices)
        # vertex -> incident faces, padded to the largest valence with the vertex's first face
        n_vertices = len(self.vertices)
        corner_vertex = self.faces.ravel()
        corner_face = np.repeat(np.arange(len(self.faces)), 3)
        order = np.argsort(corner_vertex, kind="stable")
        corner_vertex, corner_face = corner_vertex[order], corner_face[order]
        degree = np.bincount(corner_vertex, minlength=n_vertices)
        start = np.concatenate([[0], np.cumsum(degree)[:-1]])
        width = max(1, int(degree.max()))
        slot = np.arange(len(corner_vertex)) - start[corner_vertex]
        table = np.full((n_vertices, width), -1, np.int64)
        table[corner_vertex, slot] = corner_face
        first = np.where(degree > 0, table[:, 0], 0)
        table = np.where(table < 0, first[:, None], table)
        self.vertex_faces = table
        self.isolated = degree == 0
        # per-face data of the closest-point test, computed once
        # (float32: a face is ~100 mm from the origin, so positions keep ~1e-5 mm; twice as fast)
        tri = self.vertices[self.faces]
        ab, ac = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
        self._a = tri[:, 0].astype(np.float32)
        self._ab = ab.astype(np.float32)
        self._ac = ac.astype(np.float32)
        self._products = np.stack([np.einsum("ij,ij->i", ab, ab), np.einsum("ij,ij->i", ab, ac),
                                   np.einsum("ij,ij->i", ac, ac)], 1).astype(np.float32)
        face_normals = np.cross(self.vertices[self.faces[:, 1]] - self.vertices[self.faces[:, 0]],
                                self.vertices[self.faces[:, 2]] - self.vertices[self.faces[:, 0]])
        normals = np.zeros_like(self.vertices)
        for corner in range(3):
            np.add.at(normals, self.faces[:, corner], face_normals)  # area-weighted
        self.vertex_normals = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)

    def closest(self, points: np.ndarray, chunk: int = 8192, k: int | None = None):
        """Closest surface points: returns ``(points (N, 3), face ids (N,), barycentric (N, 3))``.

        ``k`` overrides the number of nearest vertices searched (1 suffices for points already within
        a fraction of an edge length of the surface, as in the relaxation sweeps)."""
        points = np.asarray(points, np.float64)
        k = self.k if k is None else int(k)
        out_p = np.empty_like(points)
        out_f = np.empty(len(points), np.int64)
        out_b = np.empty((len(points), 3))
        for s in range(0, len(points), chunk):
            q = points[s:s + chunk]
            _, nearest = self.tree.query(q, k=k)
            nearest = nearest.reshape(len(q), -1)
            candidates = self.vertex_faces[nearest].reshape(len(q), -1)  # (n, k * width)
            a, ab, ac = self._a[candidates], self._ab[candidates], self._ac[candidates]
            ap = q.astype(np.float32)[:, None, :] - a
            d1 = ab[..., 0] * ap[..., 0] + ab[..., 1] * ap[..., 1] + ab[..., 2] * ap[..., 2]
            d2 = ac[..., 0] * ap[..., 0] + ac[..., 1] * ap[..., 1] + ac[..., 2] * ap[..., 2]
            products = self._products[candidates]
            v, w = _triangle_regions(d1, d2, products[..., 0], products[..., 2], products[..., 1])
            offset = v[..., None] * ab + w[..., None] * ac - ap    # foot - q
            best = np.argmin(offset[..., 0] ** 2 + offset[..., 1] ** 2 + offset[..., 2] ** 2, 1)
            rows = np.arange(len(q))
            # the foot from the float64 triangle, exact to rounding
            vb, wb = v[rows, best].astype(np.float64), w[rows, best].astype(np.float64)
            f = candidates[rows, best]
            tri = self.vertices[self.faces[f]]
            out_p[s:s + chunk] = (1 - vb - wb)[:, None] * tri[:, 0] + vb[:, None] * tri[:, 1] + wb[:, None] * tri[:, 2]
            out_f[s:s + chunk] = f
            out_b[s:s + chunk] = np.stack([1 - vb - wb, vb, wb], 1)
        return out_p, out_f, out_b

    def project(self, points: np.ndarray) -> np.ndarray:
        """Closest surface points only."""
        return self.closest(points)[0]

    def project_near(self, points: np.ndarray) -> np.ndarray:
        """Closest surface points of points already near the surface (one nearest vertex searched)."""
        return self.closest(points, k=1)[0]

    def project_near_with_normals(self, points: np.ndarray):
        """Like :meth:`project_near`, also returning the interpolated unit surface normals there."""
        foot, face_ids, bary = self.closest(points, k=1)
        normals = np.einsum("nj,njd->nd", bary, self.vertex_normals[self.faces[face_ids]])
        return foot, normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)

    def colour_at(self, face_ids: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """Barycentric interpolation of the vertex colours."""
        if self.colours is None:
            return np.full((len(face_ids), 3), 0.5)
        return np.einsum("nj,njd->nd", bary, self.colours[self.faces[face_ids]])

"""The baseline correspondence: non-rigid ICP of a template face onto every scan.

Template
    The ICT-FaceKit neutral face (``../shared/models/ict-facekit``, MIT): its full face area
    (vertices ``[:9409]``, triangles ``[:18460]``), cm → mm, with its 68 landmark vertex ids. The
    ICT face has open eyes (two holes) while the scans have closed eye surfaces, so the two eye
    openings are filled (a ring of new vertices plus a fan), and the mouth slit is kept open
    (most scans have the mouth open and a hole there). :meth:`NricpRegistration.prepare` then
    registers a few scans and **crops** the template to the vertices that found scan surface in
    at least ``coverage`` of them (the ICT face area reaches beyond the scanned region: ears,
    temples, under the chin), keeping the largest connected piece. That cropped mesh is the
    common topology.

Registration of one scan
    1. similarity (Umeyama) of the template's 68 landmark vertices to the scan's annotated
       landmarks, refined by three trimmed similarity-ICP steps;
    2. non-rigid ICP: per iteration, the closest point on the scan surface for every template
       vertex (rejecting points on the scan's boundary — the mouth hole and the outer border —,
       too far, or with incompatible normals) and a sparse linear solve for the vertex
       displacements ``D``::

           min Σ w_i |x0_i + d_i − c_i|² + α Σ_edges |d_i − d_j|² + β Σ_landmarks |x0_l + d_l − p_l|²

       with the stiffness ``α`` and landmark weight ``β`` decreasing over the stages (the
       "optimal step" schedule of Amberg et al. 2007, on per-vertex displacements with a
       membrane term instead of per-vertex affine transforms).
    3. colours by closest-point barycentric sampling of the scan's vertex colours.

Per-vertex displacements, not ``trimesh.registration.nricp_amberg``'s per-vertex affine transforms:
a 16× smaller system keeps the build within its time target (``docs/model.md``; build figures from
``python -m engine.bench.model_quality``).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import splu

from engine._paths import shared_dir
from engine.io import Scan
from engine.metrics import SurfaceQuery, umeyama
from engine.render import boundary_loops

from ._base import RegisteredFace

#: (stiffness α, landmark weight β, max correspondence distance mm, iterations) per stage
DEFAULT_SCHEDULE: tuple[tuple[float, float, float, int], ...] = (
    (50.0, 10.0, 20.0, 2),
    (20.0, 10.0, 10.0, 2),
    (8.0, 10.0, 6.0, 2),
    (3.0, 10.0, 4.0, 3),
    (1.0, 10.0, 3.0, 2),
    (0.3, 10.0, 2.0, 2),
)

def ict_template(folder: str | Path | None = None, area: str = "full") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ICT-FaceKit neutral face area in mm with the eye openings filled.

    Parameters
    ----------
    folder : path, optional
        Folder holding ``ict_face_light.npz`` (default ``<shared>/models/ict-facekit``).
    area : {"full", "narrow"}
        The full face area (9409 vertices) or the narrow one (6706).

    Returns
    -------
    vertices (N, 3) float64 mm, triangles (F, 3) int64, landmarks (68,) int64
    """
    folder = Path(folder) if folder is not None else shared_dir() / "models" / "ict-facekit"
    path = folder / "ict_face_light.npz"
    if not path.exists():
        raise FileNotFoundError(f"ICT-FaceKit arrays not found at {path}; pass template_dir=")
    with np.load(path, allow_pickle=False) as data:
        if area == "full":
            n_v, n_t = int(data["face_area_count"]), 18460
        elif area == "narrow":
            n_v, n_t = int(data["narrow_face_count"]), 13120
        else:
            raise ValueError(f"area must be 'full' or 'narrow', got {area!r}")
        vertices = data["neutral"][:n_v].astype(np.float64) * 10.0  # cm -> mm
        triangles = data["faces"][:n_t].astype(np.int64)
        landmarks = data["landmarks68"].astype(np.int64)
    vertices, triangles = _fill_eye_holes(vertices, triangles, vertices[landmarks])
    return vertices, triangles, landmarks


def _zip_rings(outer_ids, outer_t, inner_ids, inner_t):
    """Triangles joining two closed rings running the same way (params ``t`` ascending in [0, 1)).

    Outer-ring edges are traversed against the ring's direction (the ring is a hole boundary
    whose existing triangles traverse it forwards), inner-ring edges forwards, so the strip is
    consistently oriented with the surrounding surface.
    """
    n_o, n_i = len(outer_ids), len(inner_ids)
    ta = np.append(outer_t, outer_t[0] + 1.0)
    tb = np.append(inner_t, inner_t[0] + 1.0)
    tris = []
    i = j = 0
    while i < n_o or j < n_i:
        if j >= n_i or (i < n_o and ta[i + 1] <= tb[j + 1]):
            tris.append((outer_ids[(i + 1) % n_o], outer_ids[i % n_o], inner_ids[j % n_i]))
            i += 1
        else:
            tris.append((outer_ids[i % n_o], inner_ids[j % n_i], inner_ids[(j + 1) % n_i]))
            j += 1
    return np.array(tris, np.int64)


def fill_hole(vertices: np.ndarray, loop: np.ndarray, rings: int = 3,
              shrink: float = 0.6) -> tuple[np.ndarray, np.ndarray]:
    """Close a boundary loop with concentric rings (fewer vertices each) and a small centre fan.

    Returns the new vertices (appended after ``vertices``) and the new triangles. No vertex gets
    a high valence and there are no slivers (unlike a single fan), so closest-point queries and
    the Laplacian behave.
    """
    pos = vertices[loop]
    seg = np.linalg.norm(np.roll(pos, -1, 0) - pos, axis=1)
    t_loop = np.concatenate([[0.0], np.cumsum(seg)[:-1]]) / seg.sum()
    centre = pos.mean(0)
    n = len(vertices)
    new_pos, tris = [], []
    outer_ids, outer_t = loop, t_loop
    count = len(loop)
    for r in range(1, rings + 1):
        count = max(4, int(round(count * shrink)))
        t = (np.arange(count) + 0.5) / count
        # points at params t along the loop polyline, pulled towards the centre
        j = np.searchsorted(t_loop, t, side="right") - 1
        frac = (t - t_loop[j]) / np.where(seg[j] > 0, seg[j] / seg.sum(), 1.0)
        on_loop = pos[j] + frac[:, None] * (np.roll(pos, -1, 0)[j] - pos[j])
        ring = centre + (1.0 - r / (rings + 1.0)) * (on_loop - centre)
        ids = n + np.arange(count)
        n += count
        new_pos.append(ring)
        tris.append(_zip_rings(outer_ids, outer_t, ids, t))
        outer_ids, outer_t = ids, t
    centre_id = n
    new_pos.append(centre[None])
    nxt = np.roll(outer_ids, -1)
    tris.append(np.stack([nxt, outer_ids, np.full(len(outer_ids), centre_id)], 1))
    return np.concatenate(new_pos), np.concatenate(tris)


def _fill_eye_holes(vertices, triangles, landmark_positions, strip_rings=1):
    """Close the two boundary loops around the eyes (the scans have closed eye surfaces)."""
    eye_centres = [landmark_positions[36:42].mean(0), landmark_positions[42:48].mean(0)]
    loops = boundary_loops(triangles, len(vertices))
    for centre in eye_centres:
        # the loop whose centroid is closest to the eye centre (and small: not the outer border)
        loop = min((lp for lp in loops if len(lp) < 120),
                   key=lambda lp: np.linalg.norm(vertices[lp].mean(0) - centre))
        # the ICT eyelid margin curls into the eye socket; cut away the triangles on it so the
        # fill starts from the outer lid surface (no crease where lid and fill meet)
        for _ in range(strip_rings):
            triangles = triangles[~np.any(np.isin(triangles, loop), axis=1)]
            loop = min((lp for lp in boundary_loops(triangles, len(vertices)) if len(lp) < 120),
                       key=lambda lp: np.linalg.norm(vertices[lp].mean(0) - centre))
        new_v, new_t = fill_hole(vertices, loop)
        vertices = np.concatenate([vertices, new_v])
        triangles = np.concatenate([triangles, new_t])
    return vertices, triangles


def vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (unit length; zero for unused vertices)."""
    tv = vertices[triangles]
    fn = np.cross(tv[:, 1] - tv[:, 0], tv[:, 2] - tv[:, 0])
    normals = np.zeros_like(vertices)
    for k in range(3):
        for axis in range(3):
            normals[:, axis] += np.bincount(triangles[:, k], fn[:, axis], minlength=len(vertices))
    norm = np.linalg.norm(normals, axis=1, keepdims=True)
    return normals / np.where(norm > 0, norm, 1.0)


def graph_laplacian(triangles: np.ndarray, n_vertices: int) -> sp.csr_matrix:
    """Uniform (combinatorial) Laplacian ``deg − adjacency`` of the mesh's edge graph."""
    edges = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    edges = np.unique(np.sort(edges, 1), axis=0)
    adj = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n_vertices,) * 2)
    adj = (adj + adj.T).tocsr()
    deg = np.asarray(adj.sum(1)).ravel()
    return (sp.diags(deg) - adj).tocsr()


class ScanSurface:
    """A scan prepared for repeated closest-point queries, with its boundary marked."""

    def __init__(self, scan: Scan, query: SurfaceQuery | None = None):
        self.scan = scan
        self.query = query if query is not None else SurfaceQuery(scan.vertices, scan.faces)
        f = np.asarray(scan.faces, np.int64)
        # edge opposite corner j of each triangle: (j+1, j+2)
        opp = np.stack([np.sort(f[:, [1, 2]], 1), np.sort(f[:, [2, 0]], 1), np.sort(f[:, [0, 1]], 1)], 1)
        flat = opp.reshape(-1, 2)
        _, inverse, counts = np.unique(flat, axis=0, return_inverse=True, return_counts=True)
        self.opposite_edge_is_boundary = (counts[inverse.ravel()] == 1).reshape(-1, 3)
        self.boundary_vertex = np.zeros(len(scan.vertices), bool)
        self.boundary_vertex[flat[counts[inverse.ravel()] == 1].ravel()] = True
        tv = scan.vertices[f]
        fn = np.cross(tv[:, 1] - tv[:, 0], tv[:, 2] - tv[:, 0])
        self.face_normals = fn / np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-12)

    def closest(self, points: np.ndarray):
        """Closest points, distances, normals at them and an on-boundary flag."""
        closest, dist, tri, bary = self.query.query(points)
        zero = bary < 1e-9
        on_edge = np.any(zero & self.opposite_edge_is_boundary[tri], axis=1)
        corner = np.argmax(bary, axis=1)
        at_vertex = np.sum(zero, axis=1) >= 2
        vid = self.scan.faces[tri, corner]
        on_boundary = on_edge | (at_vertex & self.boundary_vertex[vid])
        return closest, dist, self.face_normals[tri], on_boundary, tri, bary

    def colours_at(self, tri: np.ndarray, bary: np.ndarray) -> np.ndarray:
        corner_colours = self.scan.colours[self.scan.faces[tri]]  # (M, 3, 3)
        return np.clip(np.einsum("mk,mki->mi", bary, corner_colours), 0.0, 1.0)


class NricpRegistration:
    """Non-rigid ICP of the (cropped, eye-filled) ICT template onto each scan.

    Parameters
    ----------
    template_dir : path, optional
        ICT-FaceKit folder (default ``<shared>/models/ict-facekit``).
    area : {"full", "narrow"}
        ICT face area to start from (before cropping to the scanned region).
    schedule : sequence of (alpha, beta, max_distance_mm, iterations)
        Stiffness / landmark-weight schedule of the non-rigid stage.
    coverage : float
        Keep template vertices that found scan surface in at least this fraction of the
        :meth:`prepare` scans.
    normal_threshold : float
        Reject correspondences whose scan normal makes a cosine below this with the
        template normal.
    prepare_scans : int
        How many scans :meth:`prepare` registers to decide the crop.
    rigid_iterations : int
        Trimmed similarity-ICP steps before the non-rigid stage.
    crop_smoothing : int
        Rounds of neighbour averaging of the per-vertex coverage before thresholding it.
    border_erosion : int
        Rings of triangles removed along the cropped outer border.
    """

    name = "nricp"

    def __init__(self, template_dir: str | Path | None = None, *, area: str = "full",
                 schedule=DEFAULT_SCHEDULE, coverage: float = 0.5, normal_threshold: float = 0.3,
                 prepare_scans: int = 8, rigid_iterations: int = 3, crop_smoothing: int = 4,
                 border_erosion: int = 0):
        self.template_dir = None if template_dir is None else str(template_dir)
        self.area = area
        self.schedule = tuple(tuple(s) for s in schedule)
        self.coverage = float(coverage)
        self.normal_threshold = float(normal_threshold)
        self.prepare_scans = int(prepare_scans)
        self.rigid_iterations = int(rigid_iterations)
        self.crop_smoothing = int(crop_smoothing)
        self.border_erosion = int(border_erosion)
        self.template: np.ndarray | None = None
        self.triangles: np.ndarray | None = None
        self.landmarks: np.ndarray | None = None
        self.uv = None
        self._laplacian = None
        #: for every template vertex, its index in :func:`ict_template`'s vertices (the crop's map;
        #: ids >= the ICT face-area count are eye-fill vertices): the expression transfer uses it
        self.template_ids: np.ndarray | None = None

    def parameters(self) -> dict:
        return {"template": "ICT-FaceKit neutral face area (MIT), eye openings filled, cropped to "
                            "the scanned region", "area": self.area,
                "schedule (alpha, beta, max_distance_mm, iterations)": [list(s) for s in self.schedule],
                "coverage": self.coverage, "normal_threshold": self.normal_threshold,
                "prepare_scans": self.prepare_scans, "rigid_iterations": self.rigid_iterations,
                "crop_smoothing": self.crop_smoothing, "border_erosion": self.border_erosion,
                "template_vertices": None if self.template is None else int(len(self.template))}

    # ----------------------------------------------------------------- topology
    def _set_template(self, vertices, triangles, landmarks):
        self.template = np.asarray(vertices, np.float64)
        self.triangles = np.asarray(triangles, np.int64)
        self.landmarks = np.asarray(landmarks, np.int64)
        self._laplacian = graph_laplacian(self.triangles, len(self.template))

    def prepare(self, scans: list[Scan]) -> None:
        """Load the template, register ``scans`` with it, re-define its landmark vertices and crop
        it to the scanned region.

        The ICT landmark vertices do not follow the scans' annotation convention everywhere
        (after registration the ICT jaw vertices are about 13 mm and the brow vertices 5 mm from
        the annotated points; eyes, nose and mouth agree within 2-3 mm). So the first pass uses
        only landmarks 27..67 (nose, eyes, mouth) as correspondences, and then every landmark is
        re-defined as the template vertex closest, on average over these scans, to the
        annotated landmark. The second pass (:meth:`register`) uses all 68 re-defined ones.
        """
        self._set_template(*ict_template(self.template_dir, self.area))
        self.template_ids = np.arange(len(self.template))
        if not scans:
            return
        hits = np.zeros(len(self.template))
        lm_dist = np.zeros((68, len(self.template)))
        trusted = np.arange(27, 68)
        for scan in scans:
            x, _, valid = self._register_vertices(scan, ScanSurface(scan), landmark_subset=trusted)
            hits += valid
            lm_dist += np.linalg.norm(x[None, :, :] - scan.landmarks[:, None, :], axis=2)
        # a few rounds of neighbour averaging of the coverage, so the crop line is smooth rather
        # than following single vertices (a ragged border of spikes otherwise)
        frac = hits / len(scans)
        lap = self._laplacian
        degree = lap.diagonal()
        adjacency = sp.diags(degree) - lap
        for _ in range(self.crop_smoothing):
            frac = 0.5 * frac + 0.5 * (adjacency @ frac) / np.maximum(degree, 1)
        covered = frac >= self.coverage
        # Remove only uncovered regions reachable from the template's outer border: the inner
        # lips are "uncovered" too (their closest scan point is on the mouth hole's rim), but
        # they belong to the face.
        n = len(self.template)
        tri = self.triangles
        edges = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
        both = ~covered[edges[:, 0]] & ~covered[edges[:, 1]]
        adj = sp.coo_matrix((np.ones(both.sum()), (edges[both, 0], edges[both, 1])), shape=(n, n))
        _, label = connected_components(adj, directed=False)
        outer = max(boundary_loops(tri, n), key=len)
        outside_labels = np.unique(label[outer[~covered[outer]]])
        keep = covered | ~np.isin(label, outside_labels)
        tri = tri[np.all(keep[tri], axis=1)]
        # erode the outer border by one ring: its vertices have scan data in only some scans and
        # elsewhere are extrapolated by the membrane alone, which leaves spikes along the border
        for _ in range(self.border_erosion):
            outer_loop = max(boundary_loops(tri, n), key=len)
            tri = tri[~np.any(np.isin(tri, outer_loop), axis=1)]
        # the largest connected piece (cropping can leave islands)
        adj = sp.coo_matrix((np.ones(len(tri) * 3), (tri.ravel(), np.roll(tri, 1, 1).ravel())), shape=(n, n))
        _, label = connected_components(adj, directed=False)
        used = np.unique(tri)
        biggest = np.bincount(label[used]).argmax()
        tri = tri[label[tri[:, 0]] == biggest]
        used = np.unique(tri)
        in_mesh = np.zeros(n, bool)
        in_mesh[used] = True
        new_landmarks = np.argmin(np.where(in_mesh[None, :], lm_dist, np.inf), axis=1)
        remap = np.full(n, -1, np.int64)
        remap[used] = np.arange(len(used))
        self.landmark_shift_mm = np.linalg.norm(self.template[new_landmarks] - self.template[self.landmarks], axis=1)
        self._set_template(self.template[used], remap[tri], remap[new_landmarks])
        self.template_ids = self.template_ids[used]

    # ------------------------------------------------------------- registration
    def _register_vertices(self, scan: Scan, surface: ScanSurface, landmark_subset=None):
        if self.template is None:
            raise RuntimeError("call prepare() before register()")
        x_tpl = self.template
        subset = np.arange(68) if landmark_subset is None else np.asarray(landmark_subset)
        lm = self.landmarks[subset]
        target_lm = np.asarray(scan.landmarks, np.float64)[subset]
        s, r, t = umeyama(x_tpl[lm], target_lm)
        x0 = s * x_tpl @ r.T + t
        n = len(x0)
        # 1. trimmed similarity ICP (landmarks included with a fixed weight)
        for _ in range(self.rigid_iterations):
            c, dist, nrm, bnd, _, _ = surface.closest(x0)
            ok = ~bnd & (dist < 10.0)
            if ok.sum() < 50:
                break
            src = np.concatenate([x0[ok], x0[lm]])
            dst = np.concatenate([c[ok], target_lm])
            w = np.concatenate([np.ones(ok.sum()), np.full(len(lm), 0.2 * ok.sum() / len(lm))])
            s2, r2, t2 = umeyama(src, dst, weights=w)
            x0 = s2 * x0 @ r2.T + t2
        # 2. non-rigid stage
        lap = self._laplacian
        sel = sp.coo_matrix((np.ones(len(lm)), (lm, lm)), shape=(n, n)).tocsr()
        x = x0.copy()
        valid = np.zeros(n, bool)
        iterations = 0
        for alpha, beta, max_dist, iters in self.schedule:
            for _ in range(int(iters)):
                iterations += 1
                c, dist, nrm, bnd, _, _ = surface.closest(x)
                normals = vertex_normals(x, self.triangles)
                valid = (~bnd) & (dist < max_dist) & (np.sum(normals * nrm, 1) > self.normal_threshold)
                w = valid.astype(np.float64)
                a = sp.diags(w + 1e-6) + alpha * lap + beta * sel
                rhs = w[:, None] * (c - x0)
                rhs[lm] += beta * (target_lm - x0[lm])
                d = splu(a.tocsc()).solve(rhs)
                x = x0 + d
        return x, iterations, valid

    def register(self, scan: Scan) -> RegisteredFace:
        """Deform the template onto ``scan`` (scan coordinates), sample its colours."""
        start = time.perf_counter()
        surface = ScanSurface(scan)
        x, iterations, valid = self._register_vertices(scan, surface)
        _, dist, _, _, tri, bary = surface.closest(x)
        colours = surface.colours_at(tri, bary)
        lm_err = float(np.mean(np.linalg.norm(x[self.landmarks] - scan.landmarks, axis=1)))
        return RegisteredFace(
            name=scan.name, vertices=x, colours=colours, landmark_error_mm=lm_err,
            extra={"iterations": iterations, "seconds": time.perf_counter() - start,
                   "valid_fraction": float(valid.mean()),
                   "median_distance_mm": float(np.median(dist[valid])) if valid.any() else float("nan")})


__all__ = ["NricpRegistration", "ScanSurface", "ict_template", "vertex_normals", "graph_laplacian"]

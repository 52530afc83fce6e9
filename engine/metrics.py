"""The benchmark's 3D error: scan-to-mesh distance after landmark + trimmed-ICP similarity alignment.

Definition (``../shared/README.md``, in the manner of the NoW benchmark):

1. align the reconstruction to the ground truth with a similarity transform (Umeyama) computed
   from the 51 inner landmarks (iBUG 18..68, 0-based 17..67);
2. refine by ICP: for every ground-truth vertex take the closest point on the reconstructed
   **surface**, drop the worst 5 %, re-solve the similarity; repeat until converged or capped;
3. the error is the distance of every ground-truth vertex to the reconstructed surface (mm):
   mean, median and 90th percentile.

The closest-point query is the hot path (10+ queries per evaluation). trimesh's exact query costs
about 0.7 s for 14k points; :class:`SurfaceQuery` instead takes the ``k`` nearest reconstruction
vertices (KD-tree) and evaluates the exact point-triangle distance to every triangle incident to
them, vectorised (about 20x faster). For a reasonably regular mesh (and the final error by
default) this gives the exact closest point; ``exact=True`` uses trimesh for the final distances.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

#: 0-based ids of the 51 inner iBUG landmarks used for the initial alignment.
INNER_LANDMARKS = np.arange(17, 68)


@dataclass
class ScanToMeshError:
    """Result of :func:`scan_to_mesh_error`.

    Attributes
    ----------
    mean, median, p90 : float
        Statistics of ``distances`` (mm, ground-truth units).
    distances : (M,) ndarray
        Distance of every ground-truth vertex to the aligned reconstructed surface.
    scale, rotation, translation : float, (3, 3), (3,)
        The similarity mapping reconstruction coordinates to ground-truth coordinates:
        ``x_gt = scale * rotation @ x_recon + translation``.
    iterations : int
        ICP iterations run.
    landmark_rmse : float
        RMS distance of the 51 inner landmarks after the initial (landmark-only) alignment.
    """

    mean: float
    median: float
    p90: float
    distances: np.ndarray
    scale: float
    rotation: np.ndarray
    translation: np.ndarray
    iterations: int = 0
    landmark_rmse: float = float("nan")
    history: list[float] = field(default_factory=list)

    def transform(self, points: np.ndarray) -> np.ndarray:
        """Apply the fitted similarity to reconstruction-space ``points``."""
        return self.scale * np.asarray(points, np.float64) @ self.rotation.T + self.translation

    def as_dict(self) -> dict:
        return {"mean": self.mean, "median": self.median, "p90": self.p90, "scale": self.scale,
                "iterations": self.iterations, "landmark_rmse": self.landmark_rmse}


def umeyama(source: np.ndarray, target: np.ndarray, *, scaling: bool = True,
            weights: np.ndarray | None = None) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity ``target ≈ s R source + t`` (Umeyama 1991).

    Parameters
    ----------
    source, target : (M, 3) arrays
        Corresponding points.
    scaling : bool
        Solve for the scale (similarity) or keep ``s = 1`` (rigid).
    weights : (M,) array, optional
        Non-negative point weights.

    Returns
    -------
    scale, rotation, translation
    """
    src = np.asarray(source, np.float64)
    dst = np.asarray(target, np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise ValueError(f"umeyama needs two (M>=3, 3) arrays of equal shape, got {src.shape} and {dst.shape}")
    w = np.full(len(src), 1.0 / len(src)) if weights is None else np.asarray(weights, np.float64) / np.sum(weights)
    mu_s = w @ src
    mu_d = w @ dst
    sc = src - mu_s
    dc = dst - mu_d
    cov = (dc * w[:, None]).T @ sc
    u, d, vt = np.linalg.svd(cov)
    sign = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:  # a reflection: flip the weakest axis
        sign[2] = -1.0
    rotation = (u * sign) @ vt
    if scaling:
        var_s = w @ np.sum(sc ** 2, axis=1)
        scale = float(np.sum(d * sign) / var_s) if var_s > 0 else 1.0
    else:
        scale = 1.0
    translation = mu_d - scale * rotation @ mu_s
    return scale, rotation, translation


def closest_points_on_triangles(points: np.ndarray, a: np.ndarray, b: np.ndarray,
                                c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closest point on triangle ``(a, b, c)`` to ``points``, element-wise (Ericson, RTCD 5.1.5).

    All arrays are ``(..., 3)`` and broadcast. Returns ``(closest (..., 3), barycentric (..., 3))``.
    Degenerate triangles are handled (the result then lies on an edge or a vertex).
    """
    p = points
    ab = b - a
    ac = c - a
    ap = p - a
    d1 = np.einsum("...i,...i->...", ab, ap)
    d2 = np.einsum("...i,...i->...", ac, ap)
    bp = p - b
    d3 = np.einsum("...i,...i->...", ab, bp)
    d4 = np.einsum("...i,...i->...", ac, bp)
    cp = p - c
    d5 = np.einsum("...i,...i->...", ab, cp)
    d6 = np.einsum("...i,...i->...", ac, cp)

    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2

    shape = np.broadcast(d1, d3).shape
    # Start with the interior solution, then overwrite by region (vertex/edge regions take priority).
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v = np.where(denom != 0, vb / denom, 0.0)
        w = np.where(denom != 0, vc / denom, 0.0)
        u = 1.0 - v - w
        bary = np.stack([u, v, w], axis=-1)

        # edge BC
        e_bc = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
        den = (d4 - d3) + (d5 - d6)
        t = np.where(den > 0, (d4 - d3) / den, 0.0)
        bary = np.where(e_bc[..., None], np.stack([np.zeros(shape), 1 - t, t], -1), bary)
        # edge AC
        e_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        den = d2 - d6
        t = np.where(den > 0, d2 / den, 0.0)
        bary = np.where(e_ac[..., None], np.stack([1 - t, np.zeros(shape), t], -1), bary)
        # edge AB
        e_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        den = d1 - d3
        t = np.where(den > 0, d1 / den, 0.0)
        bary = np.where(e_ab[..., None], np.stack([1 - t, t, np.zeros(shape)], -1), bary)
    one = np.ones(shape)
    zero = np.zeros(shape)
    # vertex regions
    in_c = (d6 >= 0) & (d5 <= d6)
    bary = np.where(in_c[..., None], np.stack([zero, zero, one], -1), bary)
    in_b = (d3 >= 0) & (d4 <= d3)
    bary = np.where(in_b[..., None], np.stack([zero, one, zero], -1), bary)
    in_a = (d1 <= 0) & (d2 <= 0)
    bary = np.where(in_a[..., None], np.stack([one, zero, zero], -1), bary)

    closest = bary[..., 0:1] * a + bary[..., 1:2] * b + bary[..., 2:3] * c
    return closest, bary


def _triangle_regions(d1, d2, aa, bb, ab_ac):
    """Barycentric ``(v, w)`` of the closest point given ``d1 = ab·ap``, ``d2 = ac·ap`` and the
    triangle's ``|ab|², |ac|², ab·ac`` (Ericson's region tests rewritten on these five scalars)."""
    d3 = d1 - aa
    d4 = d2 - ab_ac
    d5 = d1 - ab_ac
    d6 = d2 - bb
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        ok = denom != 0
        v = np.where(ok, vb / denom, 0.0)
        w = np.where(ok, vc / denom, 0.0)
        # edge BC
        num = d4 - d3
        den = num + (d5 - d6)
        m = (va <= 0) & (num >= 0) & ((d5 - d6) >= 0)
        t = np.where(den > 0, num / den, 0.0)
        v = np.where(m, 1 - t, v)
        w = np.where(m, t, w)
        # edge AC
        m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        den = d2 - d6
        t = np.where(den > 0, d2 / den, 0.0)
        v = np.where(m, 0.0, v)
        w = np.where(m, t, w)
        # edge AB
        m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        den = d1 - d3
        t = np.where(den > 0, d1 / den, 0.0)
        v = np.where(m, t, v)
        w = np.where(m, 0.0, w)
    # vertex regions
    m = (d6 >= 0) & (d5 <= d6)
    v = np.where(m, 0.0, v)
    w = np.where(m, 1.0, w)
    m = (d3 >= 0) & (d4 <= d3)
    v = np.where(m, 1.0, v)
    w = np.where(m, 0.0, w)
    m = (d1 <= 0) & (d2 <= 0)
    v = np.where(m, 0.0, v)
    w = np.where(m, 0.0, w)
    return v, w


class SurfaceQuery:
    """Closest points on a triangle mesh's surface, fast (KD-tree candidates + exact triangle test).

    The candidates of a query point are the triangles incident to its ``k`` nearest mesh
    vertices (a CSR vertex → triangle table, so a high-valence vertex costs only its own
    triangles). On meshes without slivers this finds the exact closest point (the tests compare
    with trimesh); a very long thin triangle far from all of its vertices can be missed.

    Parameters
    ----------
    vertices : (N, 3) array
    triangles : (F, 3) int array
    k : int
        Number of nearest vertices whose incident triangles are tested.
    """

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray, k: int = 4):
        self.vertices = np.asarray(vertices, np.float64)
        self.triangles = np.asarray(triangles, np.int64)
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3:
            raise ValueError(f"vertices must be (N, 3), got {self.vertices.shape}")
        if self.triangles.ndim != 2 or self.triangles.shape[1] != 3 or len(self.triangles) == 0:
            raise ValueError(f"triangles must be a non-empty (F, 3) array, got {self.triangles.shape}")
        if self.triangles.min() < 0 or self.triangles.max() >= len(self.vertices):
            raise ValueError("triangles refer to vertices that do not exist")
        # Only vertices used by a triangle are candidates (a stray vertex has no surface).
        used = np.unique(self.triangles)
        self._used = used
        self.tree = cKDTree(self.vertices[used])
        self.k = int(min(k, len(used)))
        # vertex -> incident triangles as CSR
        flat_v = self.triangles.ravel()
        order = np.argsort(flat_v, kind="stable")
        self._csr_triangles = np.repeat(np.arange(len(self.triangles)), 3)[order]
        counts = np.bincount(flat_v, minlength=len(self.vertices))
        self._csr_start = np.concatenate([[0], np.cumsum(counts)[:-1]])
        self._valence = counts
        tv = self.vertices[self.triangles]
        self._a = tv[:, 0]
        self._ab = tv[:, 1] - tv[:, 0]
        self._ac = tv[:, 2] - tv[:, 0]
        self._aa = np.sum(self._ab ** 2, 1)
        self._bb = np.sum(self._ac ** 2, 1)
        self._ab_ac = np.sum(self._ab * self._ac, 1)

    def query(self, points: np.ndarray, k: int | None = None,
              chunk: int = 8192) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Closest surface points to ``points`` (``k`` overrides the number of candidate vertices).

        Returns
        -------
        closest : (M, 3), distance : (M,), triangle : (M,) int, barycentric : (M, 3)
        """
        pts = np.asarray(points, np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points must be (M, 3), got {pts.shape}")
        m = len(pts)
        tri = np.empty(m, np.int64)
        v_best = np.empty(m)
        w_best = np.empty(m)
        kk = self.k if k is None else int(min(k, len(self._used)))
        for lo in range(0, m, chunk):
            p = pts[lo:lo + chunk]
            _, nn = self.tree.query(p, k=kk)
            nn = self._used[nn.reshape(len(p), -1)].ravel()
            lens = self._valence[nn]
            total = int(lens.sum())
            # gather the CSR rows of all neighbours into one flat candidate list
            offsets = np.cumsum(lens) - lens
            cand = self._csr_triangles[np.repeat(self._csr_start[nn] - offsets, lens) + np.arange(total)]
            owner = np.repeat(np.repeat(np.arange(len(p)), kk), lens)
            ap = p[owner] - self._a[cand]
            d1 = np.einsum("ci,ci->c", self._ab[cand], ap)
            d2 = np.einsum("ci,ci->c", self._ac[cand], ap)
            aa = self._aa[cand]
            bb = self._bb[cand]
            ab_ac = self._ab_ac[cand]
            v, w = _triangle_regions(d1, d2, aa, bb, ab_ac)
            # |ap - v ab - w ac|² from the scalars already at hand
            dsq = (np.einsum("ci,ci->c", ap, ap) - 2 * v * d1 - 2 * w * d2
                   + v * v * aa + 2 * v * w * ab_ac + w * w * bb)
            # per point, the first candidate reaching the minimum (candidates are grouped by point)
            seg = np.concatenate([[0], np.cumsum(np.bincount(owner, minlength=len(p)))[:-1]])
            best = np.minimum.reduceat(dsq, seg)
            hit = np.flatnonzero(dsq <= best[owner])
            _, first = np.unique(owner[hit], return_index=True)
            pick = hit[first]
            tri[lo:lo + chunk] = cand[pick]
            v_best[lo:lo + chunk] = v[pick]
            w_best[lo:lo + chunk] = w[pick]
        closest = self._a[tri] + v_best[:, None] * self._ab[tri] + w_best[:, None] * self._ac[tri]
        dist = np.linalg.norm(closest - pts, axis=1)
        bary = np.stack([1 - v_best - w_best, v_best, w_best], 1)
        return closest, dist, tri, bary


def _landmark_positions(vertices: np.ndarray, landmarks: np.ndarray) -> np.ndarray:
    lm = np.asarray(landmarks)
    if lm.shape == (68,) and lm.dtype.kind in "iu":
        if lm.min() < 0 or lm.max() >= len(vertices):
            raise ValueError("recon_landmarks68 vertex ids are outside the reconstruction's vertices")
        return vertices[lm]
    if lm.shape == (68, 3):
        return lm.astype(np.float64)
    raise ValueError(f"landmarks must be 68 vertex ids or (68, 3) positions, got shape {lm.shape}")


def _similarity_vector(scale, rot, trans):
    from scipy.spatial.transform import Rotation

    # rotation and log-scale in mm at a 100 mm lever arm, so the three parts are comparable
    return np.concatenate([[100.0 * np.log(scale)], 100.0 * Rotation.from_matrix(rot).as_rotvec(), trans])


def _similarity_from_vector(vec):
    from scipy.spatial.transform import Rotation

    return float(np.exp(vec[0] / 100.0)), Rotation.from_rotvec(vec[1:4] / 100.0).as_matrix(), vec[4:].copy()


def _trimmed_icp(q, gv, scale, rot, trans, max_iterations, keep_n, tolerance, accelerate):
    """Trimmed point-to-point similarity ICP of the reconstruction (``q``) onto ``gv``."""
    history: list[float] = []
    best_err = np.inf
    fallback = None          # the plain (un-extrapolated) state, if the current one is extrapolated
    prev_step = None
    iterations = 0
    while iterations < max_iterations:
        iterations += 1
        # Query in reconstruction coordinates: the inverse similarity maps the gt points there and
        # nearest-point relations are preserved (uniform scale), so the tree is built only once.
        local = ((gv - trans) @ rot) / scale
        closest, dist, _, _ = q.query(local)
        dist = dist * scale
        keep = np.argpartition(dist, keep_n - 1)[:keep_n] if keep_n < len(gv) else np.arange(len(gv))
        err = float(np.mean(dist[keep]))
        if fallback is not None and err > best_err:
            # the extrapolation did not help: go back to the plain step and stop extrapolating
            scale, rot, trans = fallback
            fallback, prev_step = None, None
            continue
        fallback = None
        history.append(err)
        if best_err - err < tolerance:
            best_err = min(best_err, err)
            break
        best_err = err
        new = umeyama(closest[keep], gv[keep])
        if not accelerate:
            scale, rot, trans = new
            continue
        v_old = _similarity_vector(scale, rot, trans)
        v_new = _similarity_vector(*new)
        step = v_new - v_old
        scale, rot, trans = new
        if prev_step is not None:
            n_step, n_prev = np.linalg.norm(step), np.linalg.norm(prev_step)
            cos = step @ prev_step / max(n_step * n_prev, 1e-12)
            if cos > 0.95 and 0 < n_step < n_prev:
                ratio = n_step / n_prev
                lam = min(ratio / (1.0 - ratio), 20.0)  # the remaining geometric series, capped
                fallback = new
                scale, rot, trans = _similarity_from_vector(v_new + lam * step)
                prev_step = None
                continue
        prev_step = step
    if fallback is not None:  # stopped on an unevaluated extrapolation: use the plain state
        scale, rot, trans = fallback
    return scale, rot, trans, iterations, history


def scan_to_mesh_error(recon_vertices: np.ndarray, recon_triangles: np.ndarray,
                       recon_landmarks68: np.ndarray, gt_vertices: np.ndarray,
                       gt_landmarks68: np.ndarray, *, icp_iterations: int = 30, trim: float = 0.05,
                       tolerance: float = 1e-4, exact: bool = False, accelerate: bool = True,
                       query: SurfaceQuery | None = None) -> ScanToMeshError:
    """The benchmark's scan-to-mesh error of a reconstruction against a ground-truth mesh.

    Parameters
    ----------
    recon_vertices, recon_triangles : (N, 3), (F, 3)
        The reconstructed mesh (any units consistent with the ground truth after scaling; the
        similarity absorbs scale).
    recon_landmarks68 : (68,) int vertex ids or (68, 3) positions
        The reconstruction's 68 iBUG landmarks.
    gt_vertices : (M, 3)
        Ground-truth vertices (mm); every one of them is measured.
    gt_landmarks68 : (68, 3)
        Ground-truth 3D landmarks (mm).
    icp_iterations : int
        Cap on trimmed-ICP iterations after the landmark alignment (0 = landmarks only); with
        the acceleration the ICP typically converges (``tolerance``) after 10-18.
    trim : float
        Fraction of the worst correspondences dropped in every ICP re-solve.
    tolerance : float
        Stop when the trimmed mean distance improves by less than this (mm).
    exact : bool
        Compute the final distances with trimesh's exact closest-point query (slower).
    accelerate : bool
        Extrapolate the similarity along consistent ICP steps (Besl & McKay 1992, section IV-B)
        and keep the extrapolation only when it lowers the trimmed error. Point-to-point ICP
        creeps towards its fixed point (measured: 10 plain iterations leave the mean-face error
        of a dev face at 1.75 mm where 30 reach 1.22 mm); this reaches the same fixed point in a
        few iterations, so the figure no longer depends on the cap.
    query : SurfaceQuery, optional
        A prepared query structure for ``recon_vertices``/``recon_triangles`` (reuse it when
        scoring several ground truths against one reconstruction).

    Returns
    -------
    ScanToMeshError
    """
    rv = np.asarray(recon_vertices, np.float64)
    gv = np.asarray(gt_vertices, np.float64)
    if gv.ndim != 2 or gv.shape[1] != 3 or len(gv) < 3:
        raise ValueError(f"gt_vertices must be (M, 3), got {gv.shape}")
    if not (np.all(np.isfinite(rv)) and np.all(np.isfinite(gv))):
        raise ValueError("vertices contain NaN or infinite values")
    if not 0 <= trim < 1:
        raise ValueError(f"trim must be in [0, 1), got {trim}")
    src_lm = _landmark_positions(rv, recon_landmarks68)[INNER_LANDMARKS]
    dst_lm = _landmark_positions(gv, gt_landmarks68)[INNER_LANDMARKS]
    scale, rot, trans = umeyama(src_lm, dst_lm)
    lm_rmse = float(np.sqrt(np.mean(np.sum((scale * src_lm @ rot.T + trans - dst_lm) ** 2, 1))))

    q = query if query is not None else SurfaceQuery(rv, recon_triangles)
    keep_n = max(3, int(np.ceil((1.0 - trim) * len(gv))))
    scale, rot, trans, iterations, history = _trimmed_icp(q, gv, scale, rot, trans, icp_iterations, keep_n,
                                                          tolerance, accelerate)

    local = ((gv - trans) @ rot) / scale
    if exact:
        import trimesh

        mesh = trimesh.Trimesh(rv, np.asarray(recon_triangles), process=False)
        _, dist, _ = trimesh.proximity.closest_point(mesh, local)
    else:
        _, dist, _, _ = q.query(local, k=2 * q.k)  # more candidates: the reported figure is exact
    dist = np.asarray(dist) * scale
    return ScanToMeshError(mean=float(np.mean(dist)), median=float(np.median(dist)),
                           p90=float(np.percentile(dist, 90)), distances=dist, scale=float(scale),
                           rotation=rot, translation=trans, iterations=iterations,
                           landmark_rmse=lm_rmse, history=history)


__all__ = ["scan_to_mesh_error", "ScanToMeshError", "umeyama", "SurfaceQuery",
           "closest_points_on_triangles", "INNER_LANDMARKS"]

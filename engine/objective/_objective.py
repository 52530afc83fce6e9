"""The fitting energy ``E(α, β, ρ)``, batched over a population, and its analytic gradient.

``E = E_I + w_α ‖α‖² + w_β ‖β‖² + w_lm E_lm`` with

* ``E_I``: the mean over ``K`` sampled surface points of ``‖I_photo(p) − I_model(p)‖²`` (RGB in
  [0, 1], summed over channels); a point that leaves the image, goes behind the camera or turns
  away from the camera costs a fixed ``penalty`` instead, so ``E`` stays defined everywhere;
* ``E_lm``: the mean over the 68 landmarks of the squared distance (px) between the projected
  landmark vertex and the given 2D landmark, divided by the squared face size (px) of the given
  landmarks (so it does not depend on the image resolution).

The sample points are drawn (by :meth:`Objective.resample`) from the pixels covered by a z-buffer
render of a reference estimate, so they are visible and area-weighted in the image; by default
one from each of ``K`` equal runs of a Z-order curve through those pixels (stratified sampling: an
even cover of the face, so the energy a draw estimates varies less between draws). A point is a
barycentric combination of its triangle's 3 vertices, so its rows of the shape and colour bases
are precombined once: synthesising ``P`` faces at ``K`` points is two ``(P, k) @ (k, 3K)`` GEMMs.
Normals follow each member's shape: the area-weighted vertex normal is bilinear in the vertex
positions, so about the reference shape of the sample it is linearised in ``α`` and synthesised
by a third GEMM like the shape (then normalised per point, rotated by the member's pose). Without
that, shading — the photo's main cue to the shape between landmarks — would not depend on ``α``
within a stage. The gradient differentiates the same linearised normals, so it is the exact
gradient of the energy that is evaluated.
"""

from __future__ import annotations

import threading

import numpy as np

from ..render import LUMINANCE, Camera, rasterise, vertex_normals
from ._formation import Rendering, euler_matrices, form, forward, project_landmarks
from ._formation import colour_energy as _formation_energy
from ._kernel import HAVE_NUMBA, colour_energy, concurrent_kernels, landmark_energy
from ._params import RHO, ParameterLayout, light_direction

#: How an objective draws its sample points (:meth:`Objective.resample`).

_R = RHO

#: Populations up to this size reuse one set of GEMM output buffers (larger, rare calls such as
#: the curvature probes allocate their own).
_BUFFER_ROWS = 256

#: Threads that evaluate a population (:func:`set_population_threads`); 1: the caller's alone.
_POPULATION_THREADS = 1
#: Fewest members in each half, and fewest sample points, of a population worth splitting
#: (below, handing over costs what the helper saves; the coarse stages' 500 points gain: docs/speed.md).
_MIN_SPLIT_ROWS = 16
_MIN_SPLIT_POINTS = 400
#: This thread's share of the products' columns (measured in a fit: 0.5 and 0.6 alike, 0.7 slower).
_MAIN_SHARE = 0.5
_HELPER = None
_HELPER_LOCK = threading.Lock()


def set_population_threads(n: int) -> int:
    """Evaluate each population on up to ``n`` threads (1 or 2; returns the previous setting).

    With 2, :meth:`Objective.energy_full` shares a population with a helper thread: it makes the
    second of the two column ranges (sample points) of the three GEMMs, then the colour kernel of
    half of the members (BLAS and numba on one thread each; both release the interpreter lock),
    and this thread the first range and the landmark and prior terms. Every energy is computed
    exactly as on one thread, which makes the same two column ranges one after the other (an
    element of a product, or a member's kernel iteration, does not depend on the others), so only
    the wall time changes. Per process.
    """
    global _POPULATION_THREADS
    previous, _POPULATION_THREADS = _POPULATION_THREADS, max(1, min(int(n), 2))
    return previous


def _helper():
    """The one helper thread of :func:`set_population_threads` (made on first use)."""
    global _HELPER
    with _HELPER_LOCK:
        if _HELPER is None:
            from concurrent.futures import ThreadPoolExecutor
            _HELPER = ThreadPoolExecutor(max_workers=1, thread_name_prefix="facefit-population")
        return _HELPER


def _blend(mean: np.ndarray, corner_rows: list, corners: np.ndarray, bary: np.ndarray):
    """The points' mean ``(3, K)`` and basis rows ``(n, 3, K)``, float64: the barycentric blend of their
    corners' (``corner_rows``: ``(n, 3, K)`` per corner), summed corner by corner as
    ``einsum("kj,nkjc->nck")`` sums them."""
    mu = np.einsum("kj,kjc->ck", bary, mean[corners].astype(np.float64))          # (3, K)
    if corner_rows[0].shape[0] == 0:
        return mu, np.zeros((0, 3, len(corners)))
    rows = corner_rows[0] * bary[:, 0]
    rows += corner_rows[1] * bary[:, 1]
    rows += corner_rows[2] * bary[:, 2]
    return mu, rows


class Objective:
    """The energy of a fit, evaluated for a whole population at once.

    Parameters
    ----------
    model : MorphableModel
    image : (H, W, 3) uint8 or float array
        The photo (RGB; uint8 is scaled to [0, 1]).
    layout : ParameterLayout
        Parameter names, initial values, bounds and free mask (``n_shape``/``n_colour`` may be
        fewer than the model has).
    camera0 : Camera
        The initial pose; ρ's pose entries are offsets from it.
    landmarks2d : (68, 2) array or None
        Given 2D landmarks (0-based px), or None for no landmark term.
    n_points : int
        ``K``, sampled surface points.
    shape_prior, colour_prior : float or array
        ``w_α``, ``w_β``: the prior's weight, one for all components or one per component (an
        identity + expression basis gives each block its own).
    landmark_weight : float
        ``w_lm``.
    landmark_weights : (68,) array, optional
        Relative weight of each landmark (0 leaves one out).
    landmark_sigma : (68,) array, optional
        Noise scale of each landmark (px). The term is the negative log-likelihood
        ``Σ_j ρ(d_j² / σ_j²)`` times ``w_lm``, with ``ρ(q) = q / 2`` (Gaussian, ``landmark_nu``
        None) or the Student-t ``ρ(q) = (ν + 2)/2 · log(1 + q/ν)``. None (callers without a noise
        model): one scale for all, ``σ² = Σ_j w_j · face_size² / 2`` (face size² = the landmarks'
        box area), so the whole term weighs as one error of the face's size.
    landmark_nu : float, optional
        Student-t degrees of freedom of the landmark noise (None: Gaussian).
    focal_prior : (mean, sigma, weight), optional
        Gaussian prior on ``log f`` (f in px): ``weight · ((log f − mean)/sigma)² / 2``.
    penalty : float
        Cost of a point that is not visible (summed-channel squared error units).
    blur_sigma : float
        Gaussian blur (px) of the photo the colour term samples (0 = sharp); see :meth:`set_blur`.
    rng : numpy.random.Generator or int
        For the sampling of points: one from each of ``K`` equal runs of a Z-order curve through the
        covered pixels (:func:`stratified_pixels`), so every pixel is drawn with probability ``K / n``
        as in Blanz & Vetter's random subsets, and the points cover the face evenly.
    """

    def __init__(self, model, image: np.ndarray, layout: ParameterLayout, camera0: Camera,
                 landmarks2d: np.ndarray | None = None, *, n_points: int = 2000,
                 shape_prior: float = 1e-4, colour_prior: float = 1e-4, landmark_weight: float = 1.0,
                 landmark_weights: np.ndarray | None = None, penalty: float = 0.3,
                 blur_sigma: float = 0.0, rng=None, landmark_sigma: np.ndarray | None = None,
                 landmark_nu: float | None = None,
                 focal_prior: tuple[float, float, float] | None = None,
                 cavity: np.ndarray | None = None) -> None:
        self.model = model
        self.layout = layout
        self.ns, self.nc = layout.n_shape, layout.n_colour
        if self.ns > model.n_shape or self.nc > model.n_colour:
            raise ValueError(f"layout asks for {self.ns}/{self.nc} components, the model has "
                             f"{model.n_shape}/{model.n_colour}")
        img = np.asarray(image)
        if img.ndim != 3 or img.shape[2] < 3:
            raise ValueError(f"image must be (H, W, 3), got {img.shape}")
        self.photo = (img[..., :3].astype(np.float32) / 255.0 if img.dtype == np.uint8
                      else img[..., :3].astype(np.float32))
        self.height, self.width = self.photo.shape[:2]
        self.camera0 = camera0
        self.n_points = int(n_points)
        self.shape_prior = np.broadcast_to(np.asarray(shape_prior, np.float64), (self.ns,)).copy()
        self.colour_prior = np.broadcast_to(np.asarray(colour_prior, np.float64), (self.nc,)).copy()
        self.focal_prior = None if focal_prior is None else tuple(float(v) for v in focal_prior)
        self.landmark_weight = float(landmark_weight)
        self.penalty = float(penalty)
        self.rng = np.random.default_rng(rng)
        # the rendered surface: the face, then the triangles spanning its mouth (an unlit cavity)
        cav = np.zeros((0, 3), np.int64) if cavity is None else np.asarray(cavity, np.int64).reshape(-1, 3)
        face = np.asarray(model.triangles, np.int64)
        if len(cav):          # the mesh's own triangles taken as the cavity (a resampled model's) are not face
            n = int(max(face.max(), cav.max())) + 1
            code = lambda t: (t[:, 0] * n + t[:, 1]) * n + t[:, 2]        # noqa: E731
            face = face[~np.isin(code(face), code(cav))]
        self.n_face_triangles = len(face)
        self.surface_triangles = np.concatenate([face, cav])
        self.nfev = 0
        self.use_kernel = HAVE_NUMBA
        self._lum32 = LUMINANCE.astype(np.float32)
        # geometry constants: rotation about the model centroid
        self.pivot = model.shape_mean.astype(np.float64).mean(0)
        self.R0 = camera0.R.copy()
        self.T0 = camera0.R @ self.pivot + camera0.t
        self.f0 = camera0.focal
        # full (unprojected) bases as (k, N, 3), σ-scaled, for sampling rows
        self._shape_basis = model.shape_basis[:self.ns] * model.shape_std[:self.ns, None, None]
        self._colour_basis = model.colour_basis[:self.nc] * model.colour_std[:self.nc, None, None]
        # landmarks: planar rows (k, 3, 68)
        self.landmarks2d = None if landmarks2d is None else np.asarray(landmarks2d, np.float64)
        lm = model.landmarks
        self.set_landmark_vertices(lm)
        self.lm_nu = 0.0                                     # 0: Gaussian
        if self.landmarks2d is not None:
            if self.landmarks2d.shape != (len(lm), 2):
                raise ValueError(f"landmarks2d must be ({len(lm)}, 2), got {self.landmarks2d.shape}")
            w = np.ones(len(lm)) if landmark_weights is None else np.asarray(landmark_weights, float)
            if landmark_sigma is None:         # no noise model: the term weighs as one face-sized error
                span = self.landmarks2d.max(0) - self.landmarks2d.min(0)
                landmark_sigma = np.sqrt(max(span[0] * span[1], 1.0) * w.sum() / 2.0)
            sig = np.broadcast_to(np.asarray(landmark_sigma, np.float64), (len(lm),))
            if not np.all(sig > 0):
                raise ValueError("landmark_sigma must be > 0 px for every landmark")
            self.lm_inv_s2 = w / sig ** 2                      # weight 0 leaves a landmark out
            self.lm_nu = 0.0 if landmark_nu is None or not np.isfinite(landmark_nu) else float(landmark_nu)
        self._blurred: dict[float, np.ndarray] = {}
        self.set_blur(blur_sigma)
        self.resample(layout.x_init)

    # ------------------------------------------------------------ set-up
    def set_landmark_vertices(self, vertex_ids: np.ndarray) -> None:
        """Tie the 68 landmarks to these model vertices (the jaw's contour vertices move with the pose)."""
        ids = np.asarray(vertex_ids, np.int64)
        self.lm_ids = ids
        self.lm_mean = (self.model.shape_mean[ids] - self.pivot).T.astype(np.float64)          # (3, 68)
        self.lm_basis = np.ascontiguousarray(self._shape_basis[:, ids, :].transpose(0, 2, 1), np.float64)  # (k, 3, 68)
        self._lm_basis_flat = np.ascontiguousarray(self.lm_basis.reshape(self.ns, 3 * len(ids)))  # (k, 3·68)
        self._lm_mean_flat = np.ascontiguousarray(self.lm_mean.reshape(-1))

    def set_blur(self, sigma: float) -> None:
        """Sample the colour term from the photo blurred by a Gaussian of ``sigma`` px (coarse-to-fine)."""
        sigma = float(sigma)
        if sigma not in self._blurred:
            if sigma > 0:
                import cv2
                self._blurred[sigma] = cv2.GaussianBlur(self.photo, (0, 0), sigma)
            else:
                self._blurred[sigma] = self.photo
        self.blur_sigma = sigma
        img = self._blurred[sigma]
        self._img_flat = np.ascontiguousarray(img.reshape(-1, 3))
        # planar copies for the fast gather (one 1-D take per channel)
        self._img_planes = [np.ascontiguousarray(img[..., c]).ravel() for c in range(3)]

    def camera_for(self, x_full: np.ndarray) -> Camera:
        """The :class:`Camera` of full parameter vector ``x_full`` (model coordinates → image)."""
        r0 = self.layout.rho0
        rho = np.asarray(x_full, np.float64)[r0:]
        Q = euler_matrices(rho[0:3]) @ self.R0
        T = self.T0 + rho[3:6]
        return Camera(Q, T - Q @ self.pivot, self.f0 * np.exp(rho[_R["log_focal"]]), self.camera0.cx,
                      self.camera0.cy, self.width, self.height)

    def resample(self, x_full: np.ndarray, n_points: int | None = None) -> int:
        """Draw new sample points on the surface visible for ``x_full``; returns how many were drawn.

        The reference shape is rendered with a z-buffer; ``K`` covered pixels are drawn, each with
        probability ``K / n`` (so points are area-weighted in the image and visible; stratified
        along a Z-order curve), and each contributes its triangle and
        barycentric coordinates.
        """
        k = self.n_points if n_points is None else int(n_points)
        x_full = np.asarray(x_full, np.float64)
        alpha = x_full[:self.ns]
        shape, covered, covered_ids, covered_bary = self._visible_surface(x_full)
        self.covered_px = int(len(covered))
        if len(covered) < 10:
            raise ValueError("the face is not visible in the image for the initial pose "
                             f"({len(covered)} pixels covered); check the landmarks or the pose")
        if len(covered) > k:
            pick = stratified_pixels(covered, self.width, k, self.rng)
        else:
            pick = self.rng.choice(covered, size=k, replace=len(covered) < k)
        pick.sort()  # raster order: the photo lookups of neighbouring points share cache lines
        at = np.searchsorted(covered, pick)                            # pick's places among the covered
        tri_ids = covered_ids[at]
        bary = covered_bary[at].astype(np.float64)
        corners = self.surface_triangles[tri_ids]                     # (K, 3)
        self._set_points(corners, bary, shape, alpha, cavity=tri_ids >= self.n_face_triangles)
        return k

    def _visible_surface(self, x_full: np.ndarray):
        """The reference shape of ``x_full`` and its z-buffer render's covered pixels (flat indices,
        their triangles and barycentric coordinates), kept for the last shape and pose: the first
        stage redraws its points on exactly the render the objective was built on."""
        rho = x_full[self.layout.rho0:]
        key = (x_full[:self.ns].tobytes(), rho[0:6].tobytes(), float(rho[_R["log_focal"]]))
        memo = getattr(self, "_surface", None)
        if memo is not None and memo[0] == key:
            return memo[1]
        shape = self.model.shape_mean.astype(np.float64) + np.tensordot(x_full[:self.ns], self._shape_basis, 1)
        cam = self.camera_for(x_full)
        xc = cam.to_camera(shape)
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = cam.focal * xc[:, :2] / xc[:, 2:3] + np.array([cam.cx, cam.cy])
        ras = rasterise(uv, xc[:, 2], self.surface_triangles, self.width, self.height)
        ids = ras.triangle_ids.ravel()
        covered = np.flatnonzero(ids >= 0)
        surface = (shape, covered, ids[covered], ras.barycentric.reshape(-1, 3)[covered])
        self._surface = (key, surface)
        return surface

    def _set_points(self, corners: np.ndarray, bary: np.ndarray, ref_shape: np.ndarray,
                    alpha_ref: np.ndarray | None = None, cavity: np.ndarray | None = None) -> None:
        m = self.model
        k = len(corners)
        self.K = k
        self.corners, self.bary = corners, bary
        self.point_weights = np.ones(k, np.float32)      # new points: no robust weights yet
        # points in the mouth's cavity reflect no light and have no albedo of the colour model
        self.cavity = np.zeros(k, bool) if cavity is None else np.asarray(cavity, bool)
        self.lit = np.where(self.cavity, 0.0, 1.0).astype(np.float32)
        planar_shape, planar_colour = self._planar_bases()
        # each corner's basis rows, (n, 3, K): gathered once, for the shape and for its normals
        shape_rows = [planar_shape[:, :, corners[:, j]] for j in range(3)]
        smu, sb = _blend(m.shape_mean, shape_rows, corners, bary)
        self.alpha_ref = np.zeros(self.ns) if alpha_ref is None else np.asarray(alpha_ref, np.float64)[:self.ns]
        cmu, cb = _blend(m.colour_mean, [planar_colour[:, :, corners[:, j]] for j in range(3)], corners, bary)
        if self.cavity.any():
            cmu[:, self.cavity] = 0.0
            cb[:, :, self.cavity] = 0.0
        self.s_mean = smu - self.pivot[:, None]           # centred at the pivot, (3, K)
        self.s_basis = sb                                 # (ns, 3, K) float64 (gradient path)
        self.c_mean, self.c_basis = cmu, cb
        # float32 planar GEMM operands for the batched path. The mean is the last row of the
        # augmented basis, so `[x, 1] @ basis_aug` gives mean + x·basis in the GEMM itself (free:
        # k = 100 instead of 99) and the fused kernel reads half as many streams;
        # `s_basis32`/`c_basis32` are views of the first rows.
        self._s_aug32 = np.empty((self.ns + 1, 3 * k), np.float32)
        self._s_aug32[:self.ns] = sb.reshape(self.ns, 3 * k)
        self._s_aug32[self.ns] = self.s_mean.reshape(-1)
        self._c_aug32 = np.empty((self.nc + 1, 3 * k), np.float32)
        self._c_aug32[:self.nc] = cb.reshape(self.nc, 3 * k)
        self._c_aug32[self.nc] = cmu.reshape(-1)
        self.s_basis32, self.s_mean32 = self._s_aug32[:self.ns], self._s_aug32[self.ns]
        self.c_basis32, self.c_mean32 = self._c_aug32[:self.nc], self._c_aug32[self.nc]
        self._gemm_out = None                               # the GEMMs' outputs, sized on first use
        n_ref, n_basis = self._normal_rows(corners, bary, ref_shape, shape_rows)
        self.normals = n_ref                                # (3, K) unit, at the reference shape
        self.n_ref, self.n_basis = n_ref, n_basis          # (3, K) and (ns, 3, K)
        # [x, 1] @ _n_aug32 = n_ref + (α − α_ref)·n_basis, the linearised normal of every member
        self._n_aug32 = np.empty((self.ns + 1, 3 * k), np.float32)
        self._n_aug32[:self.ns] = n_basis.reshape(self.ns, 3 * k)
        self._n_aug32[self.ns] = (n_ref - np.tensordot(self.alpha_ref, n_basis, 1)).reshape(-1)

    def _planar_bases(self) -> tuple[np.ndarray, np.ndarray]:
        """The σ-scaled bases as ``(n, 3, N)`` copies (their dtype kept), made on first use: the
        corners' rows then come out planar, as every later step wants them."""
        if getattr(self, "_planar", None) is None:
            self._planar = (np.ascontiguousarray(self._shape_basis.transpose(0, 2, 1)),
                            np.ascontiguousarray(self._colour_basis.transpose(0, 2, 1)))
        return self._planar

    def _normal_rows(self, corners: np.ndarray, bary: np.ndarray, ref_shape: np.ndarray, shape_rows=None):
        """The unit normals at the points and their first-order change with ``α``.

        At the reference shape the normal is the interpolated area-weighted vertex normal; its
        change is that of the point's face normal ``(B − A) × (C − A)``, bilinear in the corners,
        so ``d n̂ / dα_i = (I − n̂ n̂ᵀ) (ΔB_i − ΔA_i) × (C − A) + (B − A) × (ΔC_i − ΔA_i)) / |n|``
        costs K cross products per component instead of one per face. ``shape_rows``: the
        corners' basis rows (``(ns, 3, K)`` each), when the caller has them.
        """
        vn = vertex_normals(ref_shape, self.model.triangles)
        n_ref = np.einsum("kj,kjc->ck", bary, vn[corners])
        n_ref /= np.maximum(np.linalg.norm(n_ref, axis=0, keepdims=True), 1e-12)       # (3, K)
        a, b, c = (ref_shape[corners[:, i]] for i in range(3))
        e1, e2 = b - a, c - a
        fn = np.cross(e1, e2)                                               # (K, 3)
        length = np.maximum(np.linalg.norm(fn, axis=1), 1e-12)
        unit = np.ascontiguousarray((fn / length[:, None]).T)              # (3, K)
        cavity = getattr(self, "cavity", None)
        if cavity is not None and cavity.any():   # the cavity's corners' vertex normals are the lips'
            n_ref[:, cavity] = unit[:, cavity]
        if shape_rows is None:
            shape_rows = [self._planar_bases()[0][:, :, corners[:, j]] for j in range(3)]
        d1 = shape_rows[1] - shape_rows[0]                                  # (ns, 3, K), basis dtype
        d2 = shape_rows[2] - shape_rows[0]
        e1, e2 = np.ascontiguousarray(e1.T), np.ascontiguousarray(e2.T)
        dfn = np.empty((len(d1), 3, len(corners)))
        for i in range(3):
            j, k = (i + 1) % 3, (i + 2) % 3
            # (d1 × e2 + e1 × d2)_i with numpy.cross's own products and differences (the same bits)
            c1 = d1[:, j] * e2[k]
            c1 -= d1[:, k] * e2[j]
            c2 = e1[j] * d2[:, k]
            c2 -= e1[k] * d2[:, j]
            c1 += c2
            c1 /= length
            dfn[:, i] = c1
        along = dfn[:, 0] * unit[0]
        along += dfn[:, 1] * unit[1]
        along += dfn[:, 2] * unit[2]
        for i in range(3):
            dfn[:, i] -= unit[i] * along
        return n_ref, dfn                                                   # (3, K), (ns, 3, K)

    # ----------------------------------------------------------- batched E
    def __call__(self, X: np.ndarray) -> np.ndarray:
        """Energies ``(P,)`` of free-parameter vectors ``X`` ``(P, n_free)``."""
        X = np.atleast_2d(np.asarray(X, np.float64))
        return self.energy_full(self.layout.to_full(X))

    def energy_full(self, X: np.ndarray, parts: bool = False):
        """Energies of full parameter vectors ``(P, D)``; ``parts=True`` also returns the terms."""
        X = np.atleast_2d(np.asarray(X, np.float64))
        P = X.shape[0]
        self.nfev += P
        ns, nc, r0 = self.ns, self.nc, self.layout.rho0
        K = self.K
        rho = X[:, r0:]
        f32 = np.float32
        # shape and colour at the sample points, means included: two GEMMs `[x, 1] @ basis_aug`,
        # planar (P, 3K) float32
        A = np.empty((P, ns + 1 + nc + 1), f32)
        A[:, :ns] = X[:, :ns]
        A[:, ns + 1:ns + 1 + nc] = X[:, ns:ns + nc]
        A[:, ns] = 1.0
        A[:, ns + 1 + nc] = 1.0
        Q64 = euler_matrices(rho[:, 0:3]) @ self.R0                    # (P, 3, 3)
        T64 = self.T0 + rho[:, 3:6]
        f64 = self.f0 * np.exp(rho[:, _R["log_focal"]])
        Q, T, f = Q64.astype(f32), T64.astype(f32), f64.astype(f32)
        d = light_direction(rho[:, _R["light_azimuth"]], rho[:, _R["light_elevation"]]).astype(f32)
        r32 = rho.astype(f32)
        members = [Q, T, f, d] + [np.ascontiguousarray(r32[:, _R[name]:_R[name] + n]) if n > 1
                                  else np.ascontiguousarray(r32[:, _R[name]])
                                  for name, n in (("ambient_r", 3), ("diffuse_r", 3), ("specular", 1),
                                                  ("shininess", 1), ("gain_r", 3), ("offset_r", 3), ("contrast", 1))]
        S, C, Nrm = self._synthesis_buffers(P)
        cut = self._split_columns(P)                   # 0: one range; else columns :cut, cut: (sample points)
        helped = cut and _POPULATION_THREADS > 1
        # the helper also runs the colour kernel of members half: (where numba may be entered from two threads)
        half = P // 2 if helped and self.use_kernel and concurrent_kernels() else 0
        made = later = None
        if helped:   # the helper's jobs run in order; its kernel waits for this thread's columns too
            mine_made = threading.Event()
            made = _helper().submit(self._products, A, S, C, Nrm, cut, 3 * K)
            if half:
                later = _helper().submit(self._colour_rows, S, C, Nrm, members, half, P, mine_made)
        try:
            self._products(A, S, C, Nrm, 0, cut or 3 * K)
            if cut and not helped:
                self._products(A, S, C, Nrm, cut, 3 * K)
        finally:
            if helped:
                mine_made.set()
        e_prior = X[:, :ns] ** 2 @ self.shape_prior + X[:, ns:ns + nc] ** 2 @ self.colour_prior
        if self.focal_prior is not None:
            mu, sd, wf = self.focal_prior
            e_prior = e_prior + 0.5 * wf * ((np.log(f64) - mu) / sd) ** 2
        e_lm = np.zeros(P)
        if self.landmarks2d is not None and self.landmark_weight > 0:
            e_lm = None
            if self.use_kernel:
                L = X[:, :ns] @ self._lm_basis_flat + self._lm_mean_flat       # (P, 3·68) float64
                e_lm = landmark_energy(L, Q64, T64, f64, self.camera0.cx, self.camera0.cy,
                                       self.landmarks2d, self.lm_inv_s2, self.lm_nu)
            if e_lm is None:
                e_lm = self._landmark_energy(X, Q64, T64, f64[:, None])
            e_lm = self.landmark_weight * e_lm
        if made is not None:
            made.result()                              # the helper's columns (raises what they raised)
        fused = self._colour_rows(S, C, Nrm, members, 0, half or P)
        if later is not None:
            rest = later.result()
            fused = None if fused is None or rest is None else tuple(map(np.concatenate, zip(fused, rest)))
        if fused is not None:
            e_col, vis = fused
        else:
            e_col, vis = self._colour_energy_numpy(S.reshape(P, 3, K), C.reshape(P, 3, K), Nrm.reshape(P, 3, K),
                                                   Rendering(*members))
        total = e_col + e_prior + e_lm
        total = np.where(np.isfinite(total), total, np.inf)
        if parts:
            return total, {"colour": e_col, "prior": e_prior, "landmarks": e_lm,
                           "visible_fraction": vis}
        return total

    def _products(self, A: np.ndarray, S, C, Nrm, lo: int, hi: int) -> None:
        """Columns ``lo:hi`` (of the planar ``3K``) of the shape, colour and normal GEMMs, every member."""
        ns = self.ns
        np.matmul(A[:, :ns + 1], self._s_aug32[:, lo:hi], out=S[:, lo:hi])
        np.matmul(A[:, ns + 1:], self._c_aug32[:, lo:hi], out=C[:, lo:hi])
        np.matmul(A[:, :ns + 1], self._n_aug32[:, lo:hi], out=Nrm[:, lo:hi])

    def _split_columns(self, P: int) -> int:
        """Where the products' columns split in two ranges (0: one range), on one thread or two.

        BLAS picks its kernel by a product's shape, so one range and two ranges can differ in the
        last bits; the split is therefore decided by the population's size and the points alone,
        never by the threads, and a fit gives the same bits on one thread as on two. (Columns,
        not rows: each thread then packs half of the bases instead of all of them.)
        """
        if P < 2 * _MIN_SPLIT_ROWS or self.K < _MIN_SPLIT_POINTS:
            return 0
        return int(3 * self.K * _MAIN_SHARE) // 16 * 16      # 64-byte aligned

    def _colour_rows(self, S, C, Nrm, members: list, lo: int, hi: int, ready=None):
        """The fused colour kernel on members ``lo:hi`` (None: no kernel; the numpy path is used),
        once ``ready`` (an event) is set."""
        if ready is not None:
            ready.wait()
        if not self.use_kernel:
            return None
        rows = [a[lo:hi] for a in members]
        return colour_energy(S[lo:hi], C[lo:hi], *rows, Nrm[lo:hi], self.point_weights, self.lit, self._img_flat,
                             self.width, self.height,
                             self.camera0.cx, self.camera0.cy, self.penalty, self._lum32,
                             threads=1 if _POPULATION_THREADS > 1 else None)

    def _synthesis_buffers(self, P: int):
        """``(P, 3K)`` float32 outputs of the three GEMMs, reused across calls of up to
        ``_BUFFER_ROWS`` members (fresh pages cost more than the GEMMs' own writes)."""
        if P > _BUFFER_ROWS:
            return tuple(np.empty((P, 3 * self.K), np.float32) for _ in range(3))
        buf = self._gemm_out
        if buf is None or buf.shape[1] < P or buf.shape[2] != 3 * self.K:
            buf = self._gemm_out = np.empty((3, max(P, 0 if buf is None else buf.shape[1]), 3 * self.K), np.float32)
        return buf[0, :P], buf[1, :P], buf[2, :P]

    def _colour_energy_numpy(self, S, C, M, rend: Rendering):
        """The fused kernel's numpy fallback: :func:`engine.objective._formation.forward` on the
        population's planar float32 ``(P, 3, K)`` shapes, albedos and normals."""
        fm = forward(S, C, M, rend, self.lit, self._img_planes, self.width, self.height,
                     self.camera0.cx, self.camera0.cy, specular=False)
        return _formation_energy(fm, self.point_weights, self.penalty)

    def _landmark_energy(self, X, Q, T, f):
        L = self.lm_mean[None] + np.tensordot(X[:, :self.ns], self.lm_basis, 1)   # (P, 3, 68)
        Xc = np.einsum("pij,pjl->pil", Q, L) + np.asarray(T, np.float64)[:, :, None]
        z = np.maximum(Xc[:, 2], 1e-3)
        ff = np.asarray(f, np.float64)
        u = ff * Xc[:, 0] / z + self.camera0.cx
        v = ff * Xc[:, 1] / z + self.camera0.cy
        du = u - self.landmarks2d[:, 0]
        dv = v - self.landmarks2d[:, 1]
        return self._landmark_cost(du * du + dv * dv).sum(1)

    def _landmark_cost(self, d2: np.ndarray) -> np.ndarray:
        """``ρ(d² / σ²)`` per landmark: Gaussian ``q / 2`` or Student-t ``(ν+2)/2 log(1 + q/ν)``."""
        q = d2 * self.lm_inv_s2
        if self.lm_nu > 0:
            return 0.5 * (self.lm_nu + 2.0) * np.log1p(q / self.lm_nu)
        return 0.5 * q

    def _landmark_cost_slope(self, d2: np.ndarray) -> np.ndarray:
        """``d ρ / d(d²)`` per landmark (the IRLS weight)."""
        if self.lm_nu > 0:
            return 0.5 * (self.lm_nu + 2.0) * self.lm_inv_s2 / (self.lm_nu + d2 * self.lm_inv_s2)
        return 0.5 * self.lm_inv_s2 + 0.0 * d2

    def residual_noise(self, x_full: np.ndarray, max_pairs: int = 200_000, rng=0) -> dict:
        """The photo residual's noise at ``x_full``: per-channel variance, correlation length, and
        the number of independent observations it amounts to.

        The colour residuals of neighbouring points are not independent (a misfit of shading or
        albedo spans a region), so the K samples carry the evidence of only about
        ``N_eff = A / (2π ℓ²)`` independent ones, where ``A`` is the face's area in the photo (px)
        and ``ℓ`` the length (px) over which the residuals' correlation falls to ``e^{-1/2}``
        (a Gaussian correlation has integral ``2π ℓ²``).
        """
        u, v, res, valid = self.energy_and_gradient(x_full, _residuals=True)
        r = res[:, valid].T
        pts = np.stack([u[valid], v[valid]], 1)
        if len(r) < 50:
            return {"sigma2": float("nan"), "length_px": float("nan"), "n_eff": float("nan")}
        r = r - r.mean(0)
        var = float(np.mean(r * r))                                    # per channel
        g = np.random.default_rng(rng)
        n = len(r)
        i, j = g.integers(0, n, max_pairs), g.integers(0, n, max_pairs)
        d = np.linalg.norm(pts[i] - pts[j], axis=1)
        prod = np.sum(r[i] * r[j], 1) / (3 * var)
        # correlation by distance (1-px bins up to the face's size); ℓ where it first drops below e^-1/2
        span = float(np.sqrt(self.covered_px))
        edges = np.arange(0.0, span, max(1.0, span / 200))
        idx = np.digitize(d, edges) - 1
        ok = (idx >= 0) & (idx < len(edges) - 1)
        corr = np.bincount(idx[ok], prod[ok], len(edges) - 1) / np.maximum(np.bincount(idx[ok], None, len(edges) - 1), 1)
        # the correlation area ∫ρ dA = Σ ρ(d) 2πd Δd out to where ρ first falls to zero (a pixel's own
        # variance counts one pixel): N_eff = A / ∫ρ
        step = edges[1] - edges[0]
        mid = edges[:-1] + 0.5 * step
        stop = np.flatnonzero(corr[1:] <= 0)
        last = 1 + stop[0] if len(stop) else len(corr)
        area_corr = 1.0 + float(np.sum(corr[1:last] * 2 * np.pi * mid[1:last] * step))
        length = float(np.sqrt(area_corr / (2 * np.pi)))
        n_eff = max(self.covered_px / area_corr, 1.0)
        return {"sigma2": var, "length_px": length, "n_eff": float(n_eff), "area_px": float(self.covered_px)}

    def set_point_weights(self, weights: np.ndarray | None) -> None:
        """Weigh each sample point's squared colour residual (``(K,)``, None: all 1): the robust photo
        likelihood's EM weights for the current points (the block M-estimator, ``engine.fitting._robust``)."""
        w = np.ones(self.K) if weights is None else np.asarray(weights, np.float64)
        if w.shape != (self.K,) or not np.all(np.isfinite(w)) or np.any(w < 0):
            raise ValueError(f"point weights must be {self.K} finite values >= 0")
        self.point_weights = w.astype(np.float32)

    def rescale_priors(self, factor: float) -> None:
        """Multiply every term but the colour term by ``factor`` (the MAP unit ``λ`` changed)."""
        self.shape_prior = self.shape_prior * factor
        self.colour_prior = self.colour_prior * factor
        self.landmark_weight *= factor
        if self.focal_prior is not None:
            mu, sd, w = self.focal_prior
            self.focal_prior = (mu, sd, w * factor)

    def landmarks_projected(self, x_full: np.ndarray) -> np.ndarray:
        """Pixel positions ``(68, 2)`` of the model's landmark vertices for ``x_full``."""
        cam = self.camera_for(x_full)
        lm3 = self.model.landmark_positions(np.asarray(x_full)[:self.ns])
        return cam.project(lm3)

    # ------------------------------------------------------- gradient path
    def energy_and_gradient(self, x_full: np.ndarray, points: np.ndarray | None = None, *,
                            _residuals: bool = False):
        """``E`` and ``dE/dx`` (full vector) for one ``x_full``, on the sample ``points`` (indices
        into the current sample; default all). float64 throughout (:func:`engine.objective._formation.form`).

        ``_residuals=True`` returns ``(u, v, √w r, valid)`` instead: the points' pixels, their colour
        residuals as the energy weighs them and which are visible.
        """
        x = np.asarray(x_full, np.float64)
        ns, nc, r0 = self.ns, self.nc, self.layout.rho0
        fm = form(self, x, points)
        wk = self.point_weights if points is None else self.point_weights[np.asarray(points)]
        wk = wk.astype(np.float64)
        if _residuals:       # the residuals as the energy weighs them: √w r
            return fm.u, fm.v, fm.res * np.sqrt(wk), fm.valid
        K = len(wk)
        e_col = float(_formation_energy(fm, wk, self.penalty)[0])
        # d mean / d point energy, masked and weighted, with the 2 of the square
        grad = fm.gradient(fm.valid * wk * (2.0 / K))
        grad[:ns] += 2 * self.shape_prior * x[:ns]
        grad[ns:ns + nc] += 2 * self.colour_prior * x[ns:ns + nc]
        e = e_col + float(x[:ns] ** 2 @ self.shape_prior) + float(x[ns:ns + nc] ** 2 @ self.colour_prior)
        if self.focal_prior is not None:
            mu, sd, wf = self.focal_prior
            zf = (np.log(fm.rend.f) - mu) / sd
            e += 0.5 * wf * zf * zf
            grad[r0 + _R["log_focal"]] += wf * zf / sd
        if self.landmarks2d is not None and self.landmark_weight > 0:
            e += self._landmark_energy_and_gradient(x, grad)
        return e, grad

    def colour_curvature(self, x_full: np.ndarray) -> np.ndarray:
        """The colour term's curvature ``∂²E_I/∂β²`` ``(n_colour, n_colour)`` at ``x_full``, prior left out.

        The model's pixel is linear in the albedo, so with everything else fixed ``E_I`` is exactly
        quadratic in ``β``: ``(2/K) Σ_k w_k A_kᵀ A_k`` over the points in view, ``A_k = ∂I_k/∂β`` (the
        point's shading and colour transform applied to its colour basis rows).
        """
        if self.nc == 0:
            return np.zeros((0, 0))
        fm = form(self, x_full)
        A = fm.colour_rows() * np.sqrt(self.point_weights.astype(np.float64) * fm.valid)[None, None]
        A = A.reshape(self.nc, -1)
        return (2.0 / self.K) * (A @ A.T)

    def _landmark_energy_and_gradient(self, x: np.ndarray, grad: np.ndarray) -> float:
        """The landmark term of :meth:`energy_and_gradient`; adds its gradient to ``grad`` in place."""
        p = project_landmarks(self, x)
        du = p.u - self.landmarks2d[:, 0]
        dv = p.v - self.landmarks2d[:, 1]
        c = self.landmark_weight
        d2 = du * du + dv * dv
        slope = c * self._landmark_cost_slope(d2)
        p.backward(2 * slope * du, 2 * slope * dv, self.lm_basis, grad, self.ns, self.layout.rho0)
        return c * float(np.sum(self._landmark_cost(d2)))

def _spread_bits(v: np.ndarray) -> np.ndarray:
    """The bits of ``v`` (< 2**16) moved to the even positions: one half of a Morton code."""
    v = v.astype(np.uint64) & np.uint64(0xFFFF)
    for shift, mask in ((8, 0x00FF00FF), (4, 0x0F0F0F0F), (2, 0x33333333), (1, 0x55555555)):
        v = (v | (v << np.uint64(shift))) & np.uint64(mask)
    return v


def stratified_pixels(covered: np.ndarray, width: int, k: int, rng: np.random.Generator) -> np.ndarray:
    """``k`` of the ``covered`` flat pixel indices, one from each of ``k`` equal runs along a Z-order curve.

    Every pixel is drawn with probability ``k / n``, as by a uniform draw, but the points cover the face
    evenly: the energy they estimate varies less from draw to draw (stratified sampling).
    """
    rows, cols = np.divmod(np.asarray(covered, np.int64), int(width))
    order = np.argsort(_spread_bits(cols) | (_spread_bits(rows) << np.uint64(1)), kind="stable")
    n = len(covered)
    at = np.floor((np.arange(k) + rng.random(k)) * (n / k)).astype(np.int64)
    return covered[order[np.minimum(at, n - 1)]]

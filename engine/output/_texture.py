"""The photo's own texture: the photo(s) baked into the model's UV texture, shading undone.

For every texel of the UV texture that lies on the face, :func:`bake_photo_texture`

1. finds its surface point and normal on the fitted mesh (barycentric in its UV triangle),
2. for each photo, projects the point with that photo's fitted camera, tests it against a z-buffer
   of the fitted mesh (hidden or outside the photo: no weight) and reads the photo there,
3. undoes the fitted light (colour transform, then Phong: specular subtracted, divided by
   ambient + diffuse) so that what is stored is albedo, the quantity the renderer multiplies,
4. weighs each photo by a confidence — visibility × a ramp that falls to 0 at grazing angles × a
   guard against deep shadow, feathered so that it changes by at most ``1 / feather`` per texel —
   and by how squarely the texel faced the camera (``cos`` of normal and view ray), and
5. blends the photos' albedo by those weights, then blends the result with the model colour by the
   best confidence, so hidden and grazing texels keep the model colour without a seam.

Models without UVs get :func:`disc_uv`, a mean-value (Floater) embedding of the mean face into the
unit disc, which cannot fold over.
"""

from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

__all__ = ["PhotoView", "PhotoTexture", "bake_photo_texture", "disc_uv", "texel_surface", "TEXTURES", "bilinear",
           "prepare_bake"]

#: The values of the ``texture`` option: the photo's own texture, or the colour model's.
TEXTURES = ("photo", "model")


@dataclass(frozen=True)
class PhotoView:
    """One photo and how the fit explains it.

    Attributes
    ----------
    image : (H, W, 3) uint8 or float array
        The photo, RGB (uint8, or float in [0, 1]).
    camera : engine.render.Camera
        The fitted camera (model coordinates → pixels). A photo of another size is resized to it.
    light : engine.render.Light
        The fitted light and colour transform.
    vertices : (N, 3) array, optional
        The mesh as this photo shows it, when it differs from the shared one (a multi-photo fit
        with a per-photo expression: ``FitResult.photos[i].result.vertices``).
    """

    image: np.ndarray
    camera: object
    light: object
    vertices: np.ndarray | None = None


@dataclass
class PhotoTexture:
    """What :func:`bake_photo_texture` returns.

    Attributes
    ----------
    image : (S, S, 3) uint8
        The texture (sRGB like the photo), chart borders grown for filtering.
    weight : (S, S) float32
        How much of each texel came from the photos (0 = model colour, 1 = photos only).
    chart : (S, S) bool
        Texels inside a UV triangle.
    """

    image: np.ndarray
    weight: np.ndarray
    chart: np.ndarray

    @property
    def photo_fraction(self) -> float:
        """Mean :attr:`weight` over the chart texels."""
        return float(self.weight[self.chart].mean()) if self.chart.any() else 0.0


def disc_uv(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """UVs for a mesh without them: a mean-value embedding of its longest boundary loop's disc.

    The longest boundary loop goes onto a circle (by arc length) and every other vertex is the
    mean-value-weighted average of its neighbours (Floater 2003): positive weights, so the map
    has no fold-overs (other holes, e.g. the mouth, become convex). The disc fills
    ``[0.02, 0.98]²``, oriented so the face reads upright (v up, like the models' UVs).

    Parameters
    ----------
    vertices : (N, 3) array
        Usually the model's mean shape.
    triangles : (F, 3) int array

    Returns
    -------
    (N, 2) float64
    """
    import scipy.sparse as sp
    from scipy.sparse.linalg import splu

    v = np.asarray(vertices, np.float64)
    tri = np.asarray(triangles, np.int64)
    n = len(v)
    loop = _longest_boundary_loop(tri, n)
    # mean-value weights: corner i of a triangle (i, j, k) adds tan(θ_i / 2) / |v_j − v_i| to w_ij
    rows, cols, vals = [], [], []
    for c in range(3):
        i, j, k = tri[:, c], tri[:, (c + 1) % 3], tri[:, (c + 2) % 3]
        e1, e2 = v[j] - v[i], v[k] - v[i]
        l1, l2 = np.linalg.norm(e1, axis=1), np.linalg.norm(e2, axis=1)
        cos = np.clip(np.sum(e1 * e2, 1) / np.maximum(l1 * l2, 1e-30), -1.0, 1.0)
        half_tan = np.tan(0.5 * np.arccos(cos))
        rows += [i, i]
        cols += [j, k]
        vals += [half_tan / np.maximum(l1, 1e-30), half_tan / np.maximum(l2, 1e-30)]
    W = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))
    # boundary on the circle by arc length, starting at the loop's topmost vertex
    seg = np.linalg.norm(v[np.roll(loop, -1)] - v[loop], axis=1)
    start = int(np.argmax(v[loop, 1]))
    loop = np.roll(loop, -start)
    seg = np.roll(seg, -start)
    angle = 0.5 * np.pi + 2.0 * np.pi * np.concatenate([[0.0], np.cumsum(seg)[:-1]]) / seg.sum()
    uv = np.zeros((n, 2))
    circle = np.column_stack([np.cos(angle), np.sin(angle)])
    # orientation: the face's left (+x) must map to +u, so that the picture is not mirrored
    left = v[loop, 0] > np.median(v[loop, 0])
    if circle[left, 0].mean() < circle[~left, 0].mean():
        circle[:, 0] *= -1.0
    uv[loop] = circle
    fixed = np.zeros(n, bool)
    fixed[loop] = True
    free = np.flatnonzero(~fixed)
    L = sp.diags(np.asarray(W.sum(1)).ravel()) - W       # row i: Σ_j w_ij (u_i − u_j) = 0
    A = L[free][:, free].tocsc()
    rhs = -L[free][:, np.flatnonzero(fixed)] @ uv[fixed]
    uv[free] = splu(A).solve(np.ascontiguousarray(rhs))
    # vertices in no triangle stay at the centre
    return 0.5 + 0.48 * uv


def _longest_boundary_loop(tri: np.ndarray, n: int) -> np.ndarray:
    """The vertex ids of the longest boundary loop, in order."""
    directed = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    key = np.minimum(directed[:, 0], directed[:, 1]) * n + np.maximum(directed[:, 0], directed[:, 1])
    uniq, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    boundary = directed[counts[inverse] == 1]      # each boundary edge once, with its triangle's direction
    if len(boundary) == 0:
        raise ValueError("the mesh has no boundary; disc_uv needs an open surface (a face mask)")
    nxt = np.full(n, -1, np.int64)
    nxt[boundary[:, 0]] = boundary[:, 1]
    seen = np.zeros(n, bool)
    best: list[int] = []
    for s in boundary[:, 0]:        # one walk per loop (a few loops), not per texel or vertex
        if seen[s]:
            continue
        loop, cur = [], int(s)
        while cur >= 0 and not seen[cur]:
            seen[cur] = True
            loop.append(cur)
            cur = int(nxt[cur])
        if len(loop) > len(best):
            best = loop
    return np.asarray(best, np.int64)


#: Results that depend on the model alone (its disc UVs, its texel rasterisation), by the
#: contents of the arrays they came from; a process fitting many photos computes them once.
_MEMO: OrderedDict = OrderedDict()
_MEMO_ENTRIES = 8
_MEMO_LOCK = threading.Lock()


def _memoised(kind: str, arrays, compute):
    """``compute()`` (a tuple of arrays, or one array), kept read-only under the contents of ``arrays``."""
    digest = hashlib.blake2b(kind.encode(), digest_size=20)
    for a in arrays:
        a = np.ascontiguousarray(a)
        digest.update(f"{a.dtype.str}{a.shape}".encode())
        digest.update(a.data)
    key = digest.digest()
    with _MEMO_LOCK:
        if key in _MEMO:
            _MEMO.move_to_end(key)
            return _MEMO[key]
    value = compute()
    for a in value if isinstance(value, tuple) else (value,):
        a.flags.writeable = False
    with _MEMO_LOCK:
        _MEMO[key] = value
        while len(_MEMO) > _MEMO_ENTRIES:
            _MEMO.popitem(last=False)
    return value


def model_uv(model) -> np.ndarray:
    """``model.uv``, or for a model without UVs :func:`disc_uv` of its mean shape (read-only, computed
    once per model)."""
    uv = getattr(model, "uv", None)
    if uv is not None:
        return uv
    return _memoised("disc_uv", (model.shape_mean, model.triangles),
                     lambda: disc_uv(model.shape_mean, model.triangles))


def prepare_bake(model, size: int = 512) -> None:
    """Compute now what a photo bake of this model needs from the model alone (its UVs, the texels'
    triangles), so that :func:`bake_photo_texture` finds it memoised."""
    _texel_surface(model_uv(model), model.triangles, size)


def _texel_surface(uv: np.ndarray, triangles: np.ndarray, size: int):
    """:func:`texel_surface`, read-only, computed once per UV layout and size."""
    uv, triangles = np.asarray(uv, np.float64), np.asarray(triangles, np.int64)   # one key for int32 and int64
    return _memoised(f"texels{int(size)}", (uv, triangles), lambda: texel_surface(uv, triangles, size))


def texel_surface(uv: np.ndarray, triangles: np.ndarray, size: int):
    """Which triangle and barycentric coordinates every texel centre has (UV rasterisation).

    Returns ``(chart, tri_ids, bary)``: ``chart`` ``(S, S)`` bool, ``tri_ids`` ``(M,)`` and ``bary``
    ``(M, 3)`` for the ``M`` chart texels in row-major order. Texture row 0 is v = 1 (glTF).
    """
    from engine.render import rasterise

    uv = np.asarray(uv, np.float64)
    pix = np.column_stack([uv[:, 0] * size - 0.5, (1.0 - uv[:, 1]) * size - 0.5])
    ras = rasterise(pix, np.ones(len(uv)), np.asarray(triangles), size, size, cull_back=False)
    chart = ras.mask
    return chart, ras.triangle_ids[chart], ras.barycentric[chart]


def _smoothstep(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
    t = np.clip((x - lo) / (hi - lo), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def bilinear(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``img`` ``(H, W, C)`` at pixel coordinates ``(u, v)`` (0-based centres), clamped to the image."""
    h, w = img.shape[:2]
    u = np.clip(u, 0.0, w - 1.0)
    v = np.clip(v, 0.0, h - 1.0)
    x0 = np.minimum(np.floor(u).astype(np.int64), w - 2 if w > 1 else 0)
    y0 = np.minimum(np.floor(v).astype(np.int64), h - 2 if h > 1 else 0)
    fx, fy = (u - x0)[:, None], (v - y0)[:, None]
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    return ((1 - fx) * (1 - fy) * img[y0, x0] + fx * (1 - fy) * img[y0, x1]
            + (1 - fx) * fy * img[y1, x0] + fx * fy * img[y1, x1])


def _unshade(observed: np.ndarray, normals: np.ndarray, view: np.ndarray, light) -> tuple[np.ndarray, np.ndarray]:
    """Albedo that the fitted light turns into ``observed`` (inverse of :func:`engine.render.shade`),
    and the diffuse+ambient factor it was divided by (small = deep shadow = unreliable)."""
    from engine.render import LUMINANCE

    c = light.contrast
    # colour transform I = M G + offset with M = c·Id + (1 − c)·1 lumᵀ, inverted as a 3×3 matrix
    M = c * np.eye(3) + (1.0 - c) * np.outer(np.ones(3), LUMINANCE)
    G = (observed - light.offset) @ np.linalg.inv(M).T
    radiance = G / np.where(np.abs(light.gain) > 1e-6, light.gain, 1e-6)
    ndotl = normals @ light.direction
    shading = light.ambient + light.diffuse * np.maximum(ndotl, 0.0)[:, None]          # (M, 3)
    if light.specular != 0.0:
        refl = 2.0 * ndotl[:, None] * normals - light.direction
        rv = np.maximum(np.sum(refl * view, 1), 0.0)
        radiance = radiance - light.specular * light.diffuse * (rv ** light.shininess)[:, None]
    albedo = radiance / np.maximum(shading, 1e-3)
    return albedo, shading.min(1)


def bake_photo_texture(vertices: np.ndarray, colours: np.ndarray, triangles: np.ndarray, uv: np.ndarray,
                       views, *, size: int = 512, grazing: tuple[float, float] = (0.2, 0.45),
                       feather: float | None = None, shadow: float = 0.15, dilate: int = 8) -> PhotoTexture:
    """Bake one or more photos into a UV texture of albedo, the model colour where they do not see.

    Parameters
    ----------
    vertices : (N, 3) array
        The fitted mesh (model coordinates, mm), as the cameras of ``views`` see it.
    colours : (N, 3) array
        The model's (fitted) vertex albedo in [0, 1]: the fallback.
    triangles : (F, 3) int array
        Counter-clockwise seen from outside.
    uv : (N, 2) array
        Texture coordinates (v up), e.g. ``model.uv`` or :func:`disc_uv`.
    views : sequence of PhotoView or (image, camera, light)
        The photos with their fitted camera and light; blended by their weights.
    size : int
        Texture width and height (texels).
    grazing : (float, float)
        ``cos`` of the view angle below which a photo gives nothing, and above which it is fully
        trusted (smooth in between): 0.2 / 0.45 ≈ 78° / 63°.
    feather : float, optional
        Width (texels) over which a photo's weight may fall from 1 to 0 (towards an occlusion
        or image border, or where the UVs squeeze the grazing ramp); default ``size / 48``.
    shadow : float
        Shading factor (ambient + diffuse, smallest channel) below which a texel's weight falls
        linearly to 0: dividing by a dark shading amplifies noise.
    dilate : int
        Texels by which the charts are grown (bilinear filtering and mipmaps at chart borders).

    Returns
    -------
    PhotoTexture
    """
    from engine.render import Light, rasterise, vertex_normals

    v = np.asarray(vertices, np.float64)
    tri = np.asarray(triangles, np.int64)
    col = np.clip(np.asarray(colours, np.float64), 0.0, 1.0)
    views = [view if isinstance(view, PhotoView) else PhotoView(*view) for view in views]
    feather = size / 48.0 if feather is None else float(feather)
    chart, tri_ids, bary = _texel_surface(uv, tri, size)
    corners = tri[tri_ids]                                             # (M, 3)
    shared_point = np.einsum("mk,mkc->mc", bary, v[corners])           # surface point, mm
    shared_normal = np.einsum("mk,mkc->mc", bary, vertex_normals(v, tri)[corners])
    shared_normal /= np.maximum(np.linalg.norm(shared_normal, axis=1, keepdims=True), 1e-12)
    model_colour = np.einsum("mk,mkc->mc", bary, col[corners])
    acc = np.zeros_like(model_colour)                                  # Σ ω · albedo
    acc_w = np.zeros(len(shared_point))                                # Σ ω
    confidence = np.zeros(len(shared_point))                           # best view's confidence
    for view in views:
        cam = view.camera
        light = view.light if view.light is not None else Light()
        photo = _as_float_photo(view.image, cam)
        mesh = v if view.vertices is None else np.asarray(view.vertices, np.float64)
        point, normal = shared_point, shared_normal
        if view.vertices is not None:
            # this photo's own expression: its texel points and normals on its own mesh
            point = np.einsum("mk,mkc->mc", bary, mesh[corners])
            normal = np.einsum("mk,mkc->mc", bary, vertex_normals(mesh, tri)[corners])
            normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
        xc = point @ cam.R.T + cam.t
        nc = normal @ cam.R.T
        z = xc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = cam.focal * xc[:, 0] / z + cam.cx
            w = cam.focal * xc[:, 1] / z + cam.cy
        to_eye = -xc / np.maximum(np.linalg.norm(xc, axis=1, keepdims=True), 1e-12)
        cos = np.sum(nc * to_eye, 1)
        inside = (z > 1e-6) & (u >= 0) & (u <= cam.width - 1) & (w >= 0) & (w <= cam.height - 1)
        # z-buffer of the fitted mesh seen by this camera: is the texel the nearest surface there?
        vc = mesh @ cam.R.T + cam.t
        with np.errstate(divide="ignore", invalid="ignore"):
            puv = cam.focal * vc[:, :2] / vc[:, 2:3] + np.array([cam.cx, cam.cy])
        depth = rasterise(puv, vc[:, 2], tri, cam.width, cam.height, cull_back=True).depth
        px = np.clip(np.round(np.nan_to_num(u)), 0, cam.width - 1).astype(np.int64)
        py = np.clip(np.round(np.nan_to_num(w)), 0, cam.height - 1).astype(np.int64)
        # tolerance: 1 mm plus the depth change across one pixel on a slanted surface (capped)
        pixel_mm = np.abs(z) / cam.focal
        slope = np.sqrt(np.maximum(1.0 - cos ** 2, 0.0)) / np.maximum(cos, 0.05)
        tol = 1.0 + np.minimum(1.5 * pixel_mm * slope, 10.0)
        visible = inside & (cos > 0) & (z <= depth[py, px] + tol)
        sample = bilinear(photo, np.nan_to_num(u), np.nan_to_num(w))
        albedo, shading = _unshade(sample, nc, to_eye, light)
        q = visible * _smoothstep(cos, *grazing) * np.clip(shading / shadow, 0.0, 1.0)
        q = _feather(q, chart, feather)
        omega = q * np.maximum(cos, 0.0)                               # squarer views count more
        acc += omega[:, None] * np.clip(albedo, 0.0, 1.0)
        acc_w += omega
        confidence = np.maximum(confidence, q)
    photo_albedo = acc / np.maximum(acc_w, 1e-12)[:, None]
    texel = confidence[:, None] * photo_albedo + (1.0 - confidence[:, None]) * model_colour
    texture = np.zeros((size, size, 3), np.float32)
    texture[chart] = texel
    weight = np.zeros((size, size), np.float32)
    weight[chart] = confidence
    return PhotoTexture(_grow_charts(texture, chart, dilate), weight, chart.copy())


def _feather(q: np.ndarray, chart: np.ndarray, feather: float) -> np.ndarray:
    """The largest weights ≤ ``q`` that change by at most ``1 / feather`` from texel to texel.

    Occlusion edges, image borders and UV regions where the grazing ramp is squeezed into a few
    texels would otherwise cut from photo to model colour in one texel (a seam); this lower
    Lipschitz envelope (``min_y q(y) + d(x, y) / feather``) spreads every such drop over
    ``feather`` texels on the inner side and never raises a weight.
    """
    import cv2

    if feather <= 0:
        return q
    grid = np.ones(chart.shape, np.float32)            # outside the charts: no constraint
    grid[chart] = q
    step = np.float32(1.0 / feather)
    kernel = np.ones((3, 3), np.uint8)
    for _ in range(int(np.ceil(feather))):             # farther texels cannot bind: q ≤ 1
        grid = np.minimum(grid, cv2.erode(grid, kernel) + step)
    return grid[chart].astype(np.float64)


def _as_float_photo(image: np.ndarray, camera) -> np.ndarray:
    """The photo as float [0, 1] RGB at the camera's size (the fit may have seen it resized)."""
    import cv2

    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] < 3:
        raise ValueError(f"a photo must be (H, W, 3), got {img.shape}")
    img = img[..., :3].astype(np.float32) / 255.0 if img.dtype == np.uint8 else img[..., :3].astype(np.float32)
    if img.shape[:2] != (camera.height, camera.width):
        img = cv2.resize(img, (camera.width, camera.height), interpolation=cv2.INTER_AREA)
    return img


def _grow_charts(texture: np.ndarray, filled_mask: np.ndarray, dilate: int) -> np.ndarray:
    """Grow the charts by ``dilate`` rings of neighbour averages, fill the rest with the mean; uint8."""
    import cv2

    filled = filled_mask.astype(np.float32)
    kernel = np.ones((3, 3), np.float32)
    for _ in range(dilate):
        # Each empty texel next to filled ones takes their average (one ring per pass).
        total = cv2.filter2D(texture * filled[..., None], -1, kernel, borderType=cv2.BORDER_CONSTANT)
        weight = cv2.filter2D(filled, -1, kernel, borderType=cv2.BORDER_CONSTANT)
        grow = (filled == 0) & (weight > 0)
        if not grow.any():
            break
        texture[grow] = total[grow] / weight[grow][:, None]
        filled[grow] = 1.0
    if not filled.all():
        # The remaining background gets the mean colour (it is never sampled inside a chart).
        mean = texture[filled > 0].mean(axis=0) if (filled > 0).any() else np.full(3, 0.5)
        texture[filled == 0] = mean
    return np.round(np.clip(texture, 0.0, 1.0) * 255).astype(np.uint8)

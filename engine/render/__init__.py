"""Image formation: perspective camera, Phong shading, z-buffer rasteriser.

``render`` makes output pictures (overlays, synthetic test photos) and the visibility buffers the
objective samples from; ``project`` maps object points to pixels; ``mouth_cavity`` closes a face
mesh's mouth opening with the triangles the objective renders as an unlit cavity. The fast batched objective that
the optimisers call lives in :mod:`engine.objective` and uses the same camera and light model.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._camera import LUMINANCE, Camera, Light, colour_transform, project, shade
from ._mouth import boundary_loops, mouth_cavity
from ._raster import Raster, rasterise


@dataclass
class RenderResult:
    """Output of :func:`render`.

    Attributes
    ----------
    image : (H, W, 3) float32
        RGB in [0, 1] (clipped), background where nothing was drawn.
    mask : (H, W) bool
        Pixels covered by the mesh.
    depth : (H, W) float32
        Camera-space depth (mm), ``inf`` where empty.
    triangle_ids : (H, W) int64
        Visible triangle per pixel, ``-1`` where empty.
    barycentric : (H, W, 3) float32
        Perspective-correct barycentric coordinates of each pixel in its triangle.
    """

    image: np.ndarray
    mask: np.ndarray
    depth: np.ndarray
    triangle_ids: np.ndarray
    barycentric: np.ndarray | None = None

    def to_uint8(self) -> np.ndarray:
        """The image as (H, W, 3) uint8."""
        return np.round(np.clip(self.image, 0, 1) * 255).astype(np.uint8)


def face_normals(vertices: np.ndarray, triangles: np.ndarray, normalise: bool = True) -> np.ndarray:
    """Triangle normals ``(F, 3)`` (outward for counter-clockwise triangles); area-weighted if not normalised."""
    v = np.asarray(vertices, dtype=np.float64)
    n = np.cross(v[triangles[:, 1]] - v[triangles[:, 0]], v[triangles[:, 2]] - v[triangles[:, 0]])
    if normalise:
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    return n


def vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals ``(N, 3)``."""
    fn = face_normals(vertices, triangles, normalise=False)
    vn = np.zeros((len(vertices), 3))
    for k in range(3):
        np.add.at(vn, triangles[:, k], fn)
    norm = np.linalg.norm(vn, axis=1, keepdims=True)
    return vn / np.maximum(norm, 1e-12)


def _background(background, height: int, width: int) -> np.ndarray:
    if background is None:
        return np.zeros((height, width, 3), np.float32)
    bg = np.asarray(background)
    if bg.ndim == 1 or bg.shape == (3,):
        return np.broadcast_to(bg.astype(np.float32), (height, width, 3)).copy()
    if bg.shape[:2] != (height, width):
        raise ValueError(f"background must be {height}x{width} like the camera, got {bg.shape[:2]}")
    if bg.dtype == np.uint8:
        return bg[..., :3].astype(np.float32) / 255.0
    return bg[..., :3].astype(np.float32).copy()


def render(vertices: np.ndarray, colours: np.ndarray | None, triangles: np.ndarray, camera: Camera,
           light: Light | None = None, background=None, *, cull_back: bool = True) -> RenderResult:
    """Render a coloured mesh with a z-buffer.

    Parameters
    ----------
    vertices : (N, 3) array
        Object coordinates (mm); ``camera`` maps them to the image.
    colours : (N, 3) array or None
        Per-vertex albedo, RGB in [0, 1] (None: uniform light grey).
    triangles : (F, 3) int array
        Counter-clockwise seen from outside.
    camera : Camera
    light : Light or None
        Phong light and colour transform; None draws the albedo unlit.
    background : None, (3,) colour, or (H, W, 3) image (uint8 or float in [0, 1])
        What empty pixels show (None: black).
    cull_back : bool
        Skip triangles facing away from the camera.

    Returns
    -------
    RenderResult
        The per-pixel normal and albedo are interpolated (perspective-correct) from the vertices,
        and shading is evaluated per pixel.
    """
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must be (N, 3), got {v.shape}")
    tri = np.asarray(triangles, dtype=np.int64)
    if colours is None:
        colours = np.full((len(v), 3), 0.8)
    col = np.asarray(colours, dtype=np.float64)
    if col.shape != v.shape:
        raise ValueError(f"colours must be {v.shape} like the vertices, got {col.shape}")
    h, w = camera.height, camera.width
    xc = camera.to_camera(v)
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = camera.focal * xc[:, :2] / xc[:, 2:3] + np.array([camera.cx, camera.cy])
    ras = rasterise(uv, xc[:, 2], tri, w, h, cull_back=cull_back)
    image = _background(background, h, w)
    m = ras.mask
    if np.any(m):
        t = ras.triangle_ids[m]
        b = ras.barycentric[m]
        corners = tri[t]  # (M, 3)
        albedo = np.einsum("mk,mkc->mc", b, col[corners])
        if light is None:
            pix = albedo
        else:
            vn = vertex_normals(xc, tri)  # camera-space normals of the camera-space mesh
            n = np.einsum("mk,mkc->mc", b, vn[corners])
            n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
            p = np.einsum("mk,mkc->mc", b, xc[corners])
            view = -p / np.maximum(np.linalg.norm(p, axis=1, keepdims=True), 1e-12)
            pix = shade(albedo, n, view, light)
        image[m] = np.clip(pix, 0.0, 1.0)
    return RenderResult(image=image, mask=m, depth=ras.depth.astype(np.float32),
                        triangle_ids=ras.triangle_ids, barycentric=ras.barycentric.astype(np.float32))


__all__ = ["Camera", "Light", "RenderResult", "Raster", "render", "project", "rasterise", "shade",
           "colour_transform", "vertex_normals", "face_normals", "LUMINANCE", "mouth_cavity", "boundary_loops"]

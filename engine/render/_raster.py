"""A vectorised z-buffer triangle rasteriser (numpy, no per-triangle Python loop on the hot path).

Every triangle's bounding box is expanded into candidate pixel centres at once (``np.repeat``),
candidates outside the triangle are dropped by edge functions, and the z-buffer is resolved by a
lexicographic sort on (pixel, depth). Triangles are processed in chunks to bound memory.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_CHUNK_CANDIDATES = 4_000_000  # candidate pixels per chunk (~200 MB of temporaries at most)


@dataclass
class Raster:
    """Result of :func:`rasterise`.

    Attributes
    ----------
    depth : (H, W) float64
        Camera-space z of the nearest surface, ``inf`` where empty.
    triangle_ids : (H, W) int64
        Index of the visible triangle, ``-1`` where empty.
    barycentric : (H, W, 3) float64
        Perspective-correct barycentric coordinates of the pixel centre in its triangle.
    """

    depth: np.ndarray
    triangle_ids: np.ndarray
    barycentric: np.ndarray

    @property
    def mask(self) -> np.ndarray:
        return self.triangle_ids >= 0


def rasterise(uv: np.ndarray, z: np.ndarray, triangles: np.ndarray, width: int, height: int,
              *, cull_back: bool = True) -> Raster:
    """Rasterise projected triangles with a z-buffer.

    Parameters
    ----------
    uv : (N, 2) array
        Pixel coordinates of the vertices (0-based, integer = pixel centre).
    z : (N,) array
        Camera-space depth of the vertices (> 0 in front of the camera).
    triangles : (F, 3) int array
        Vertex ids.
    width, height : int
        Image size.
    cull_back : bool
        Drop triangles whose projected winding says they face away from the camera. With OpenCV
        axes (y down) a triangle that is counter-clockwise seen from outside projects clockwise
        on the image when it faces the camera, i.e. its signed image area is negative.
    """
    uv = np.asarray(uv, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    tri = np.asarray(triangles, dtype=np.int64)
    depth = np.full(height * width, np.inf)
    ids = np.full(height * width, -1, dtype=np.int64)
    bary = np.zeros((height * width, 3))

    p0, p1, p2 = uv[tri[:, 0]], uv[tri[:, 1]], uv[tri[:, 2]]
    area = (p1[:, 0] - p0[:, 0]) * (p2[:, 1] - p0[:, 1]) - (p1[:, 1] - p0[:, 1]) * (p2[:, 0] - p0[:, 0])
    zt = z[tri]
    ok = np.all(zt > 1e-6, axis=1) & np.all(np.isfinite(uv[tri]).reshape(len(tri), -1), axis=1)
    ok &= (area < -1e-12) if cull_back else (np.abs(area) > 1e-12)
    xs = uv[tri][..., 0]
    ys = uv[tri][..., 1]
    with np.errstate(invalid="ignore"):
        x0 = np.maximum(np.ceil(xs.min(1)), 0)
        x1 = np.minimum(np.floor(xs.max(1)), width - 1)
        y0 = np.maximum(np.ceil(ys.min(1)), 0)
        y1 = np.minimum(np.floor(ys.max(1)), height - 1)
    ok &= (x1 >= x0) & (y1 >= y0)
    sel = np.nonzero(ok)[0]
    if len(sel) == 0:
        return Raster(depth.reshape(height, width), ids.reshape(height, width),
                      bary.reshape(height, width, 3))
    bw = (x1[sel] - x0[sel] + 1).astype(np.int64)
    bh = (y1[sel] - y0[sel] + 1).astype(np.int64)
    counts = bw * bh
    # chunk triangles so that the candidate arrays stay bounded
    csum = np.cumsum(counts)
    starts = np.searchsorted(csum, np.arange(0, csum[-1], _CHUNK_CANDIDATES), side="right")
    bounds = list(starts) + [len(sel)]
    for a, b in zip(bounds[:-1], bounds[1:]):
        if b <= a:
            continue
        s = sel[a:b]
        cnt = counts[a:b]
        total = int(cnt.sum())
        local_tri = np.repeat(np.arange(b - a), cnt)
        offset = np.arange(total) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        w = bw[a:b][local_tri]
        px = x0[s][local_tri] + offset % w
        py = y0[s][local_tri] + offset // w
        t = s[local_tri]
        a0, a1, a2 = p0[t], p1[t], p2[t]
        inv_area = 1.0 / area[t]
        # barycentric coordinates from edge functions
        l0 = ((a1[:, 0] - px) * (a2[:, 1] - py) - (a1[:, 1] - py) * (a2[:, 0] - px)) * inv_area
        l1 = ((a2[:, 0] - px) * (a0[:, 1] - py) - (a2[:, 1] - py) * (a0[:, 0] - px)) * inv_area
        l2 = 1.0 - l0 - l1
        inside = (l0 >= -1e-9) & (l1 >= -1e-9) & (l2 >= -1e-9)
        if not np.any(inside):
            continue
        l0, l1, l2, t, px, py = l0[inside], l1[inside], l2[inside], t[inside], px[inside], py[inside]
        zz = zt[t]
        w0, w1, w2 = l0 / zz[:, 0], l1 / zz[:, 1], l2 / zz[:, 2]
        inv_z = w0 + w1 + w2
        d = 1.0 / inv_z
        pix = (py * width + px).astype(np.int64)
        # include the current buffer so that chunks compose: keep the nearest per pixel
        order = np.lexsort((d, pix))
        pix_o = pix[order]
        first = np.ones(len(order), dtype=bool)
        first[1:] = pix_o[1:] != pix_o[:-1]
        win = order[first]
        pw = pix[win]
        closer = d[win] < depth[pw]
        win, pw = win[closer], pw[closer]
        depth[pw] = d[win]
        ids[pw] = t[win]
        bary[pw] = np.stack([w0[win], w1[win], w2[win]], 1) * d[win, None]
    return Raster(depth.reshape(height, width), ids.reshape(height, width),
                  bary.reshape(height, width, 3))

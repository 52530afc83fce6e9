"""The mouth's opening, closed by a surface of its own: the cavity a renderer shows between the lips.

A face mesh ends at the inner lips: its mouth is a hole, so an image of the model has nothing
between the lips and a fit cannot see an open model mouth over a closed one in the photo (the
model's mean face has its mouth open: most scans do). :func:`mouth_cavity` finds that hole and
spans it with triangles between its upper and lower edges, which the photo term renders as an
unlit cavity (``docs/fitting.md``, "Image formation"). A mesh that spans the opening itself (the resampled
model's "membrane" between the inner lips, ``docs/resample.md``) has its own triangles there taken
as the cavity instead.
"""

from __future__ import annotations

import numpy as np

# 0-based iBUG ids: the inner lip (61-68 1-based) and its corners (61, 65)
_INNER_LIP = np.arange(60, 68)
_INNER_CORNERS = (60, 64)


def boundary_loops(triangles: np.ndarray, n_vertices: int | None = None) -> list[np.ndarray]:
    """Ordered vertex loops of a mesh's boundary, each following its triangles' winding (an edge of
    one triangle only is a boundary edge; ``n_vertices`` is accepted for the registration's callers)."""
    triangles = np.asarray(triangles, np.int64)
    edges = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    key = np.sort(edges, 1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    boundary = edges[counts[inverse.ravel()] == 1]  # directed as in their triangle
    nxt = dict(zip(boundary[:, 0].tolist(), boundary[:, 1].tolist()))
    loops, seen = [], set()
    for start in nxt:
        if start in seen:
            continue
        loop, v = [], start
        while v not in seen and v in nxt:
            seen.add(v)
            loop.append(v)
            v = nxt[v]
        loops.append(np.array(loop, np.int64))
    return loops


def _stitch(upper: np.ndarray, lower: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Triangles zipping two chains that run the same way (both left to right, from one shared
    end vertex to the other), advancing along whichever chain is behind in relative arc length."""
    def arclength(chain):
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points[chain], axis=0), axis=1))])
        return s / max(s[-1], 1e-12)

    su, sl = arclength(upper), arclength(lower)
    i = j = 0
    tris = []
    while i < len(upper) - 1 or j < len(lower) - 1:
        if j == len(lower) - 1 or (i < len(upper) - 1 and su[i + 1] <= sl[j + 1]):
            tris.append((upper[i], upper[i + 1], lower[j]))
            i += 1
        else:
            tris.append((upper[i], lower[j + 1], lower[j]))
            j += 1
    tris = np.asarray(tris, np.int64).reshape(-1, 3)
    # the chains share their end vertices: the first and last steps there make no triangle
    keep = (tris[:, 0] != tris[:, 1]) & (tris[:, 1] != tris[:, 2]) & (tris[:, 2] != tris[:, 0])
    return tris[keep]


def mouth_cavity(model) -> np.ndarray:
    """Triangles ``(M, 3)`` (int32, the model's vertex ids) spanning the mesh's mouth opening, or
    ``(0, 3)`` when the mesh has none.

    The opening is the boundary loop around the inner lip's landmarks (its centre within half the
    inner mouth's width of theirs, on the mean shape); it is split at its leftmost and rightmost
    vertices into an upper and a lower edge, which are zipped together. A resampled model (built by
    ``method="resample"``) has no such loop: its four mouth patches span the opening, interpolated
    between the lips, so its own triangles whose centres lie inside the inner lip's landmark polygon
    (seen from the front, on the mean shape) are the cavity. Any other mesh without an opening has
    none (a continuous surface there is skin). The triangles face out of the face as its own
    triangles do, so they are seen (and back-face culled) with the face. Made once per model.
    """
    cached = model.__dict__.get("_mouth_cavity")
    if cached is not None:
        return cached
    out = np.zeros((0, 3), np.int32)
    mean = np.asarray(model.shape_mean, np.float64)
    lm = np.asarray(model.landmarks, np.int64)
    if len(lm) == 68:
        centre = mean[lm[_INNER_LIP]].mean(0)
        width = float(np.linalg.norm(mean[lm[_INNER_CORNERS[0]]] - mean[lm[_INNER_CORNERS[1]]]))
        loops = [lp for lp in boundary_loops(model.triangles) if len(lp) >= 3]
        if loops and width > 0:
            dist = [float(np.linalg.norm(mean[loop].mean(0) - centre)) for loop in loops]
            loop = loops[int(np.argmin(dist))]
            if min(dist) < 0.5 * width:
                out = _close(loop, mean, np.asarray(model.triangles, np.int64))
        # a resampled model spans the opening by construction (its four mouth patches, interpolated)
        if len(out) == 0 and width > 0 and (getattr(model, "provenance", None) or {}).get("method") == "resample":
            out = _spanned(mean, np.asarray(model.triangles, np.int64), mean[lm[_INNER_LIP], :2])
    model.__dict__["_mouth_cavity"] = out
    return out


def _spanned(mean: np.ndarray, triangles: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """The triangles whose centres (x, y) lie inside ``polygon`` (even-odd rule, vectorised)."""
    c = mean[triangles, :2].mean(1)
    inside = np.zeros(len(c), bool)
    a, b = polygon, np.roll(polygon, -1, axis=0)
    for (ax, ay), (bx, by) in zip(a, b):
        crosses = (ay > c[:, 1]) != (by > c[:, 1])
        with np.errstate(divide="ignore", invalid="ignore"):
            x_at = ax + (c[:, 1] - ay) * (bx - ax) / (by - ay)
        inside ^= crosses & (c[:, 0] < x_at)
    return np.ascontiguousarray(triangles[inside], np.int32)


def _close(loop: np.ndarray, mean: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    x = mean[loop, 0]
    a, b = int(np.argmin(x)), int(np.argmax(x))
    rolled = np.roll(loop, -a)                       # starts at the leftmost vertex
    b = (b - a) % len(loop)
    one = rolled[:b + 1]                             # leftmost → rightmost one way round
    other = np.concatenate([rolled[b:], rolled[:1]])[::-1]   # ... and the other way, also left → right
    if mean[one, 1].mean() < mean[other, 1].mean():  # model y is up: the upper edge has the larger y
        one, other = other, one
    tris = _stitch(one, other, mean)
    # face the way the face does (the sum of its triangles' area vectors points out of the face)
    def normal_sum(t):
        p = mean[t]
        return np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]).sum(0)
    if np.dot(normal_sum(tris), normal_sum(triangles)) < 0:
        tris = tris[:, ::-1]
    return np.ascontiguousarray(tris, np.int32)

"""The common mesh topology of one resampling level: grids of all patches sharing their boundary samples.

Global vertex order: the layout nodes first, then the interior samples of every layout edge (in the
edge's direction), then the interior grid points of every patch (row-major). Patch ``p`` is the grid
``patch_index[p]`` of shape ``(n_u + 1, n_v + 1)``; ``[i, 0]`` runs along side 0 (corner 0 -> 1),
``[n_u, j]`` along side 1, ``[:, n_v]`` along side 2 reversed and ``[0, :]`` along side 3 reversed, so
``(i, j) -> (i + 1, j) -> (i + 1, j + 1) -> (i, j + 1)`` is counter-clockwise like the patch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ._layout import Layout


@dataclass
class LineSet:
    """Polylines with fixed ends, flattened like the knot segments (see :mod:`._boundary`)."""

    seg_ids: np.ndarray
    seg_of: np.ndarray
    seg_inner: np.ndarray


def _line_set(lines: list) -> LineSet:
    if not lines:
        return LineSet(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, bool))
    inner = [np.r_[False, np.ones(len(ln) - 2, bool), False] for ln in lines]
    return LineSet(np.concatenate(lines), np.repeat(np.arange(len(lines)), [len(ln) for ln in lines]),
                   np.concatenate(inner))


@dataclass
class LevelTopology:
    """Index arrays of one level (all plain numpy, so the resampler pickles cheaply)."""

    level: int
    n_vertices: int
    edge_counts: np.ndarray          # (E,) samples per edge (segments)
    edge_ids: list                   # per edge: (n_e + 1,) global ids from start to end node
    knot_index: list                 # per edge: sample indices of its knots (0, waypoints..., n_e)
    patch_index: list                # per patch: (n_u + 1, n_v + 1) global ids
    interior_ids: np.ndarray         # ids of all patch-interior vertices
    interior_projected: np.ndarray   # (len(interior_ids),) bool: belongs to a surface patch
    # flattened knot segments of all edges, for vectorised curve operations
    seg_ids: np.ndarray              # global ids, segment after segment (knots repeated)
    seg_of: np.ndarray               # segment number per entry
    seg_inner: np.ndarray            # entry is not a segment end (a free curve sample)
    seg_on_surface: np.ndarray       # entry's edge lies on the surface
    neighbours: sp.csr_matrix        # row-normalised grid adjacency (spring forces)
    triangles: np.ndarray            # (F, 3)
    landmark_ids: np.ndarray         # (68,)
    grid_columns: LineSet            # interior grid lines i = const of every patch
    grid_rows: LineSet               # interior grid lines j = const
    patch_sides: LineSet             # per patch: [:, 0], [:, n_v], [0, :], [n_u, :] in grid order
    column_blend: tuple              # (entry in patch_sides at i=0, at i=n_u, weight i/n_u) per column entry
    row_blend: tuple                 # (entry at j=0, at j=n_v, weight j/n_v) per row entry


def build_level(layout: Layout, base_counts: np.ndarray, base_knots: list, level: int) -> LevelTopology:
    """Index the grid of ``level`` (counts and knot indices of level 0 times ``2 ** level``)."""
    factor = 2 ** level
    counts = np.asarray(base_counts)[layout.edge_class] * factor
    knot_index = [np.asarray(k) * factor for k in base_knots]
    next_id = layout.n_nodes
    edge_ids = []
    for e, (a, b) in enumerate(layout.edges):
        n = int(counts[e])
        ids = np.empty(n + 1, np.int64)
        ids[0], ids[-1] = a, b
        ids[1:-1] = np.arange(next_id, next_id + n - 1)
        next_id += n - 1
        edge_ids.append(ids)

    def side(p, k):
        ids = edge_ids[layout.patch_edges[p, k]]
        return ids if layout.patch_edge_forward[p, k] else ids[::-1]

    patch_index, interior, interior_projected = [], [], []
    for p in range(len(layout.quads)):
        s0, s1, s2, s3 = (side(p, k) for k in range(4))
        nu, nv = len(s0) - 1, len(s1) - 1
        if len(s2) - 1 != nu or len(s3) - 1 != nv:
            raise AssertionError("opposite patch sides differ in sample count")  # the chord classes forbid it
        grid = np.empty((nu + 1, nv + 1), np.int64)
        grid[:, 0] = s0
        grid[nu, :] = s1
        grid[:, nv] = s2[::-1]
        grid[0, :] = s3[::-1]
        n_inner = (nu - 1) * (nv - 1)
        inner = np.arange(next_id, next_id + n_inner)
        next_id += n_inner
        grid[1:nu, 1:nv] = inner.reshape(nu - 1, nv - 1)
        patch_index.append(grid)
        interior.append(inner)
        interior_projected.append(np.full(n_inner, not layout.patch_interpolated[p]))
    n_vertices = next_id

    seg_ids, seg_of, seg_inner, seg_surface = [], [], [], []
    segment = 0
    for e in range(len(layout.edges)):
        k = knot_index[e]
        for s in range(len(k) - 1):
            ids = edge_ids[e][k[s]:k[s + 1] + 1]
            seg_ids.append(ids)
            seg_of.append(np.full(len(ids), segment))
            inner = np.ones(len(ids), bool)
            inner[[0, -1]] = False
            seg_inner.append(inner)
            seg_surface.append(np.full(len(ids), bool(layout.edge_on_surface[e])))
            segment += 1

    rows, cols, tris = [], [], []
    mirrored = (layout.patch_mirrored if layout.patch_mirrored is not None
                else np.zeros(len(patch_index), bool))
    for grid, flip in zip(patch_index, mirrored):
        for a, b in ((grid[:-1, :], grid[1:, :]), (grid[:, :-1], grid[:, 1:])):
            rows += [a.ravel(), b.ravel()]
            cols += [b.ravel(), a.ravel()]
        v00, v10 = grid[:-1, :-1].ravel(), grid[1:, :-1].ravel()
        v11, v01 = grid[1:, 1:].ravel(), grid[:-1, 1:].ravel()
        if flip:  # the mirror image of the right half's split (its grid's j axis is reversed)
            tris += [np.stack([v00, v10, v01], 1), np.stack([v10, v11, v01], 1)]
        else:
            tris += [np.stack([v00, v10, v11], 1), np.stack([v00, v11, v01], 1)]
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    adjacency = sp.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n_vertices, n_vertices)).tocsr()
    adjacency.data[:] = 1.0  # an edge shared by two patches counts once
    degree = np.asarray(adjacency.sum(1)).ravel()
    neighbours = sp.diags(1.0 / np.maximum(degree, 1)) @ adjacency

    landmark_ids = np.full(68, -1, np.int64)
    for i, name in enumerate(layout.node_names):
        if isinstance(name, int):
            landmark_ids[name] = i
    for e in range(len(layout.edges)):
        for w, idx in zip(layout.edge_waypoints[e], knot_index[e][1:-1]):
            landmark_ids[w] = edge_ids[e][idx]
    return LevelTopology(
        level=level, n_vertices=n_vertices, edge_counts=counts, edge_ids=edge_ids, knot_index=knot_index,
        patch_index=patch_index, interior_ids=np.concatenate(interior),
        interior_projected=np.concatenate(interior_projected),
        seg_ids=np.concatenate(seg_ids), seg_of=np.concatenate(seg_of), seg_inner=np.concatenate(seg_inner),
        seg_on_surface=np.concatenate(seg_surface), neighbours=neighbours.tocsr(),
        triangles=np.concatenate(tris), landmark_ids=landmark_ids,
        **_grid_lines(patch_index))


def _grid_lines(patch_index: list) -> dict:
    """Interior grid lines of all patches and, per entry, where its target spacing comes from: the
    arc-length distribution of the two patch sides parallel to it, blended by its position."""
    sides, columns, rows = [], [], []
    col_a, col_b, col_w, row_a, row_b, row_w = [], [], [], [], [], []
    offset = 0
    for g in patch_index:
        nu, nv = g.shape[0] - 1, g.shape[1] - 1
        bottom, top, left, right = offset, offset + nu + 1, offset + 2 * (nu + 1), offset + 2 * (nu + 1) + nv + 1
        sides += [g[:, 0], g[:, nv], g[0, :], g[nu, :]]
        offset += 2 * (nu + 1) + 2 * (nv + 1)
        if nv > 1:
            for i in range(1, nu):
                columns.append(g[i, :])
                col_a.append(left + np.arange(nv + 1))
                col_b.append(right + np.arange(nv + 1))
                col_w.append(np.full(nv + 1, i / nu))
        if nu > 1:
            for j in range(1, nv):
                rows.append(g[:, j])
                row_a.append(bottom + np.arange(nu + 1))
                row_b.append(top + np.arange(nu + 1))
                row_w.append(np.full(nu + 1, j / nv))

    def cat(parts, dtype):
        return np.concatenate(parts).astype(dtype) if parts else np.zeros(0, dtype)

    return {"patch_sides": _line_set(sides), "grid_columns": _line_set(columns), "grid_rows": _line_set(rows),
            "column_blend": (cat(col_a, np.int64), cat(col_b, np.int64), cat(col_w, float)),
            "row_blend": (cat(row_a, np.int64), cat(row_b, np.int64), cat(row_w, float))}


def coons_fill(x: np.ndarray, topo: LevelTopology) -> None:
    """Fill every patch interior of ``x`` (in place) by bilinearly blended Coons interpolation."""
    for grid in topo.patch_index:
        nu, nv = grid.shape[0] - 1, grid.shape[1] - 1
        if nu < 2 or nv < 2:
            continue
        g = x[grid]                                   # (nu + 1, nv + 1, d)
        s = np.linspace(0, 1, nu + 1)[:, None, None]
        t = np.linspace(0, 1, nv + 1)[None, :, None]
        bottom, top = g[:, :1], g[:, -1:]
        left, right = g[:1, :], g[-1:, :]
        corners = ((1 - s) * (1 - t) * g[0, 0] + s * (1 - t) * g[-1, 0]
                   + (1 - s) * t * g[0, -1] + s * t * g[-1, -1])
        coons = (1 - t) * bottom + t * top + (1 - s) * left + s * right - corners
        x[grid[1:-1, 1:-1]] = coons[1:-1, 1:-1]


def upsample(x: np.ndarray, coarse: LevelTopology, fine: LevelTopology) -> np.ndarray:
    """Positions on the ``fine`` level from the ``coarse`` one (midpoints of the coarse grid)."""
    out = np.empty((fine.n_vertices,) + x.shape[1:])
    for grid_c, grid_f in zip(coarse.patch_index, fine.patch_index):
        g = x[grid_c]
        nu, nv = g.shape[0] - 1, g.shape[1] - 1
        up = np.empty((2 * nu + 1, 2 * nv + 1) + x.shape[1:])
        up[::2, ::2] = g
        up[1::2, ::2] = 0.5 * (g[:-1] + g[1:])
        up[::2, 1::2] = 0.5 * (g[:, :-1] + g[:, 1:])
        up[1::2, 1::2] = 0.25 * (g[:-1, :-1] + g[1:, :-1] + g[:-1, 1:] + g[1:, 1:])
        out[grid_f] = up
    return out


def chart_coordinates(layout: Layout, topo: LevelTopology, waypoint_chart: np.ndarray,
                      node_chart: np.ndarray | None = None) -> np.ndarray:
    """Per-vertex 2D chart positions: edges piecewise linear through their knots' chart positions
    (``node_chart``, default the layout's frontal chart, and ``waypoint_chart`` of the landmarks),
    patch interiors by Coons interpolation."""
    node_chart = layout.node_chart if node_chart is None else node_chart
    uv = np.zeros((topo.n_vertices, 2))
    uv[:layout.n_nodes] = node_chart
    for e in range(len(layout.edges)):
        knots = topo.knot_index[e]
        pts = np.vstack([node_chart[layout.edges[e, 0]]]
                        + [waypoint_chart[w] for w in layout.edge_waypoints[e]]
                        + [node_chart[layout.edges[e, 1]]])
        idx = np.arange(topo.edge_counts[e] + 1)
        uv[topo.edge_ids[e]] = np.stack([np.interp(idx, knots, pts[:, 0]), np.interp(idx, knots, pts[:, 1])], 1)
    coons_fill(uv, topo)
    return uv


def cylindrical_chart(points: np.ndarray, axis_z: float = -60.0, radius: float = 55.0) -> np.ndarray:
    """Unroll reference-face points (mm) around a vertical cylinder: ``(radius * angle, y)``. Keeps the
    cheeks and the jaw, which turn away from the front, from being squeezed in the texture."""
    angle = np.arctan2(points[:, 0], points[:, 2] - axis_z)
    return np.column_stack([radius * angle, points[:, 1]])

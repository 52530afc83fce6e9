"""Patch boundary curves on the surface (paper section 3.2, Fig. 2b).

Every layout edge runs through its knots (its two corners and the landmarks lying on it). Between two
knots the curve is initialised as the straight segment, sampled uniformly, and then alternately
projected onto the surface, shortened (each free sample moves half-way towards the midpoint of its
neighbours, a discrete curve-shortening flow that pulls the curve towards the surface geodesic) and
re-spaced to uniform arc length ("等形线" uniform initialisation). Knots never move. On a finer level
the curve starts from the coarser one with midpoints inserted, so only a few iterations are needed.
"""

from __future__ import annotations

import numpy as np

from ._grid import LevelTopology


def straight_segments(x: np.ndarray, topo: LevelTopology) -> None:
    """Set every free curve sample on the straight line between its segment's knots (in place)."""
    ids, seg = topo.seg_ids, topo.seg_of
    starts = np.r_[0, np.flatnonzero(np.diff(seg)) + 1]
    ends = np.r_[starts[1:] - 1, len(seg) - 1]
    local = np.arange(len(seg)) - starts[seg]
    length = (ends - starts)[seg]
    t = (local / np.maximum(length, 1))[:, None]
    x[ids] = (1 - t) * x[ids[starts[seg]]] + t * x[ids[ends[seg]]]


def _segment_arclength(x: np.ndarray, ids: np.ndarray, seg: np.ndarray):
    """Points, segment starts/ends, arc length from each segment's start, and each segment's length."""
    p = x[ids]
    starts = np.r_[0, np.flatnonzero(np.diff(seg)) + 1]
    ends = np.r_[starts[1:] - 1, len(seg) - 1]
    step = np.r_[0.0, np.linalg.norm(np.diff(p, axis=0), axis=1)]
    step[starts] = 0.0
    cumulative = np.cumsum(step)
    s = cumulative - cumulative[starts][seg]
    total = s[ends][seg]
    return p, starts, ends, s, total


def arclength_fractions(x: np.ndarray, lines) -> np.ndarray:
    """Normalised arc length (0 at a line's start, 1 at its end) of every entry of ``lines``."""
    ids, seg = lines.seg_ids, lines.seg_of
    if len(ids) == 0:
        return np.zeros(0)
    p, starts, ends, s, total = _segment_arclength(x, ids, seg)
    local = np.arange(len(seg)) - starts[seg]
    uniform = local / np.maximum((ends - starts)[seg], 1)
    return np.where(total > 0, s / np.where(total > 0, total, 1), uniform)


def uniform_arclength(x: np.ndarray, topo, target: np.ndarray | None = None) -> None:
    """Re-space the free samples of every knot segment to uniform arc length (in place).

    ``topo`` is a :class:`LevelTopology` or a :class:`._grid.LineSet` (anything with ``seg_ids``,
    ``seg_of``, ``seg_inner``). ``target``, if given, is the wanted normalised arc length of every
    entry (increasing along each line, 0 and 1 at its ends) instead of a uniform spacing."""
    ids, seg = topo.seg_ids, topo.seg_of
    if len(ids) == 0:
        return
    p, starts, ends, s, total = _segment_arclength(x, ids, seg)
    t = np.where(total > 0, s / np.where(total > 0, total, 1), 0.0)
    # global monotone key: segment number + position in [0, 1) along it
    key = seg + np.minimum(t, 1 - 1e-9)
    key[ends] = seg[ends] + 1 - 1e-9
    if target is None:
        local = np.arange(len(seg)) - starts[seg]
        target = local / np.maximum((ends - starts)[seg], 1)
    target = seg + np.clip(target, 0, 1 - 1e-9)
    j = np.clip(np.searchsorted(key, target, side="right") - 1, 0, len(seg) - 2)
    j = np.minimum(j, ends[seg] - 1)
    j = np.maximum(j, starts[seg])
    span = key[j + 1] - key[j]
    w = np.clip(np.where(span > 0, (target - key[j]) / np.where(span > 0, span, 1), 0.0), 0, 1)[:, None]
    new = (1 - w) * p[j] + w * p[j + 1]
    free = topo.seg_inner
    x[ids[free]] = new[free]


def shorten(x: np.ndarray, topo: LevelTopology, weight: float = 0.5) -> None:
    """One step of curve shortening on the free samples (in place)."""
    ids, free = topo.seg_ids, np.flatnonzero(topo.seg_inner)
    mid = 0.5 * (x[ids[free - 1]] + x[ids[free + 1]])
    x[ids[free]] = (1 - weight) * x[ids[free]] + weight * mid


def trace_boundaries(x: np.ndarray, topo: LevelTopology, project, iterations: int = 3) -> None:
    """Bring the curve samples of ``x`` onto the surface, shortened and uniformly spaced (in place).

    ``project(points) -> points`` is the surface projection; curves off the surface (the chords inside
    the mouth) stay straight between their knots.
    """
    on = topo.seg_inner & topo.seg_on_surface
    ids = topo.seg_ids[on]
    for _ in range(iterations):
        x[ids] = project(x[ids])
        shorten(x, topo)
        x[ids] = project(x[ids])
        uniform_arclength(x, topo)
    x[ids] = project(x[ids])


def mesh_graph(vertices: np.ndarray, faces: np.ndarray):
    """The scan's edge graph weighted by edge length (sparse, symmetric)."""
    import scipy.sparse as sp

    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    edges = np.unique(np.sort(edges, axis=1), axis=0)
    length = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)
    n = len(vertices)
    graph = sp.coo_matrix((np.r_[length, length], (np.r_[edges[:, 0], edges[:, 1]], np.r_[edges[:, 1], edges[:, 0]])),
                          shape=(n, n))
    return graph.tocsr()


def shortest_path_segments(x: np.ndarray, topo: LevelTopology, vertices: np.ndarray, graph, tree) -> None:
    """Initialise every surface knot segment (in place) along the shortest path on the scan's edge graph
    between its knots' nearest vertices, re-sampled to uniform arc length; off-surface segments straight.

    A better start than the straight chord where the surface bends sharply between two knots (the nose
    side and wing, the nostril rim): there the projected chord can jump into the nostril or across the
    alar groove and the curve-shortening flow cannot get it out again.
    """
    from scipy.sparse.csgraph import dijkstra

    straight_segments(x, topo)
    ids, seg = topo.seg_ids, topo.seg_of
    starts = np.r_[0, np.flatnonzero(np.diff(seg)) + 1]
    ends = np.r_[starts[1:] - 1, len(seg) - 1]
    surface = topo.seg_on_surface[starts]
    starts, ends = starts[surface], ends[surface]
    if len(starts) == 0:
        return
    p, q = x[ids[starts]], x[ids[ends]]
    source = tree.query(p)[1]
    target = tree.query(q)[1]
    sources, which = np.unique(source, return_inverse=True)
    limit = 3.0 * float(np.max(np.linalg.norm(p - q, axis=1))) + 5.0
    _, predecessors = dijkstra(graph, indices=sources, limit=limit, return_predecessors=True)
    for k, (s0, s1) in enumerate(zip(starts, ends)):
        path = [target[k]]
        row = predecessors[which[k]]
        while path[-1] != source[k] and path[-1] >= 0 and len(path) < 10000:
            path.append(row[path[-1]])
        if path[-1] < 0:
            continue  # not reachable within the limit: keep the straight chord
        polyline = np.vstack([p[k], vertices[path[::-1]], q[k]])
        step = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(polyline, axis=0), axis=1))]
        if step[-1] <= 0:
            continue
        t = np.linspace(0.0, step[-1], s1 - s0 + 1)[1:-1]
        x[ids[s0 + 1:s1]] = np.column_stack([np.interp(t, step, polyline[:, d]) for d in range(3)])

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


def arclength_fractions(x: np.ndarray, lines) -> np.ndarray:
    """Normalised arc length (0 at a line's start, 1 at its end) of every entry of ``lines``."""
    ids, seg = lines.seg_ids, lines.seg_of
    if len(ids) == 0:
        return np.zeros(0)
    p = x[ids]
    starts = np.r_[0, np.flatnonzero(np.diff(seg)) + 1]
    ends = np.r_[starts[1:] - 1, len(seg) - 1]
    step = np.r_[0.0, np.linalg.norm(np.diff(p, axis=0), axis=1)]
    step[starts] = 0.0
    cumulative = np.cumsum(step)
    s = cumulative - cumulative[starts][seg]
    total = s[ends][seg]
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
    p = x[ids]
    starts = np.r_[0, np.flatnonzero(np.diff(seg)) + 1]
    ends = np.r_[starts[1:] - 1, len(seg) - 1]
    step = np.r_[0.0, np.linalg.norm(np.diff(p, axis=0), axis=1)]
    step[starts] = 0.0
    cumulative = np.cumsum(step)
    s = cumulative - cumulative[starts][seg]
    total = s[ends][seg]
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

"""The fixed, feature-based patch layout of the face (paper section 3.1, Fig. 1).

The layout is a quad mesh on a 2D chart of the face. Its corners ("nodes") are iBUG landmarks or
points derived from them: every derived node has a fixed position on a reference face and is carried to
each face by the thin-plate spline through the 68 landmark pairs (interpolation between landmarks, or
extrapolation beyond them, e.g. the forehead points above the brows), so it is defined the same way on
every face and moves with the face's pose, proportions and expression.
Patch sides ("edges") run along the feature lines: the eye contours, the brows, the nose ridge, the
nasolabial folds, the outer and inner lip contours and the jaw line. Landmarks that are not corners
lie on an edge as "waypoints" (e.g. the brow landmarks 18-20 on the edge 17-21, the jaw landmarks
1, 3, 5, 7 on the jaw edges); they become grid vertices at fixed sample indices of that edge.

The layout is designed on the right half of the face (the subject's right, -x) and mirrored; the
midline nodes are shared. Every patch has four sides, so after resampling every patch is a regular
(n_u + 1) x (n_v + 1) grid. The outer, irregular patches of the paper (temple, forehead top, jaw) get
their four corners by design here: each is a four-sided region whose corners are the points of
largest turning of its outline (the "smallest interior angle" rule of Krishnamurthy & Levoy, applied
once, when designing the layout, since the layout is the same for every face).

The mouth: most scans have the mouth open, a hole bounded by the inner lip contour (60..67). The
region inside that contour is four patches around the mouth centre ``M`` (the mean of 62 and 66). Their
boundary on the inner lip contour is traced on the surface like any other edge, but the chords to ``M``
and the patches' interior are *interpolated* (transfinite, from their boundary), never projected: there
is no surface to project onto, and projecting onto the hole's rim would pile the points up on the lips.
With a closed mouth the four patches collapse to a thin sliver along the lip line.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# iBUG-68 left/right mirror: MIRROR[i] is the landmark mirroring i.
MIRROR = np.array([
    16, 15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0, 26, 25, 24, 23, 22, 21, 20, 19, 18, 17,
    27, 28, 29, 30, 35, 34, 33, 32, 31, 45, 44, 43, 42, 47, 46, 39, 38, 37, 36, 41, 40, 54, 53, 52, 51,
    50, 49, 48, 59, 58, 57, 56, 55, 64, 63, 62, 61, 60, 67, 66, 65,
])


# The reference frame's conventions (design choices, no data): the origin is the centroid of the nose
# landmarks 27..35, x points to the subject's left (the normal of the mirror plane, from jaw landmark 0
# towards 16), y up: perpendicular to x, along the line from the chin (8) to the middle of the brows
# (midpoint of 19 and 24), z = x cross y, out of the face. The derived nodes below and the texture
# cylinder (:func:`._grid.cylindrical_chart`) are placed in this frame.
_ORIGIN_LANDMARKS = np.arange(27, 36)
_UP_FROM, _UP_TO = 8, (19, 24)


def _rigid_fit(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """``source`` (n, 3) rotated and translated onto ``target`` in the least-squares sense (Kabsch, no
    reflection)."""
    rotation, mu_s, mu_t = _rigid_transform(source, target)
    return (source - mu_s) @ rotation + mu_t


def reference_landmarks(landmark_sets, *, tolerance: float = 1e-6, max_iterations: int = 100) -> np.ndarray:
    """The reference face the layout is designed on, from the landmarks of the scans at hand.

    Generalised rigid Procrustes mean of the 68 landmarks of ``S`` faces (no scaling: the layout's
    derived nodes are in mm), made left-right symmetric with :data:`MIRROR` (the mean averaged with its
    mirrored copy) and put in the frame the layout is designed in: origin at the centroid of the nose
    landmarks 27..35, x to the subject's left, y up (the chin-to-mid-brow line, 8 to 19/24, is vertical),
    z out of the face; mm. On the 180 prototype scans this is the table the layout was designed on
    (within its 0.1 mm rounding); a handful of scans gives a mean within a few tenths of a mm of it.

    Parameters
    ----------
    landmark_sets : (S, 68, 3) array_like
        iBUG-68 3D landmarks of ``S >= 1`` faces, each in its own coordinates and pose.
    tolerance : float
        Stop when the mean moves less than this (mm, largest coordinate change).
    max_iterations : int
        Procrustes iterations at most (it converges in 3-5).

    Returns
    -------
    (68, 3) float array
    """
    sets = np.asarray(landmark_sets, dtype=np.float64)
    if sets.ndim != 3 or sets.shape[1:] != (68, 3) or len(sets) == 0:
        raise ValueError(f"reference_landmarks needs an (S, 68, 3) array of landmarks with S >= 1, "
                         f"got shape {sets.shape}")
    if not np.all(np.isfinite(sets)):
        bad = sorted(set(np.flatnonzero(~np.isfinite(sets).all(axis=(1, 2))).tolist()))
        raise ValueError(f"reference_landmarks: landmark sets {bad[:10]} contain NaN or infinite values")
    centred = sets - sets.mean(1, keepdims=True)
    mean = centred[0]
    for _ in range(max_iterations):
        new = np.mean([_rigid_fit(shape, mean) for shape in centred], axis=0)
        new = _rigid_fit(new, mean)  # keep the mean from drifting in orientation
        moved = np.abs(new - mean).max()
        mean = new
        if moved < tolerance:
            break
    # the mirror plane: its normal is the principal direction of the left-right landmark differences
    difference = mean - mean[MIRROR]
    _, _, vt = np.linalg.svd(difference, full_matrices=False)
    x_axis = vt[0] * np.sign(vt[0] @ (mean[16] - mean[0]))
    middle = 0.5 * (mean + mean[MIRROR])
    up = middle[list(_UP_TO)].mean(0) - middle[_UP_FROM]
    y_axis = up - (up @ x_axis) * x_axis
    norm = np.linalg.norm(y_axis)
    if norm < 1e-6:
        raise ValueError("reference_landmarks: degenerate landmarks (the chin-to-brow line is along x)")
    y_axis /= norm
    frame = np.stack([x_axis, y_axis, np.cross(x_axis, y_axis)])
    shape = mean @ frame.T
    shape = 0.5 * (shape + shape[MIRROR] * [-1.0, 1.0, 1.0])  # exactly symmetric about x = 0
    return shape - shape[_ORIGIN_LANDMARKS].mean(0)


def check_reference(reference) -> np.ndarray:
    """``reference`` as a (68, 3) float array, or a ValueError saying what is wrong with it."""
    ref = np.asarray(reference, dtype=np.float64)
    if ref.shape != (68, 3) or not np.all(np.isfinite(ref)):
        raise ValueError(f"the reference face must be 68 finite 3D landmarks (see reference_landmarks), "
                         f"got shape {ref.shape}")
    return ref

# Derived nodes of the right half: position (x, y) on the reference face's chart (a design choice, mm in
# the frame of reference_landmarks); their height z is the median height of the prepare scans' surfaces
# there (:func:`derived_node_heights`, measured at run time). On every face a node is placed by the
# thin-plate spline that maps the reference landmarks onto that face's landmarks (a fixed linear
# combination of the 68 landmarks, exact affine reproduction), then projected onto the surface.
_DERIVED_RIGHT = {
    "Di": (-13.0, 18.0),     # beside the nose bridge, below the inner eye corner
    "Do": (-47.0, 14.0),     # below and outside the outer eye corner
    "C1": (-40.0, -12.0),    # middle of the cheek
    "Y": (-35.0, -52.0),     # below and outside the mouth corner
    "K58": (-13.0, -59.0),   # chin, below the lower lip
    "Xb": (-67.0, 42.0),     # side boundary at brow height
    "Q": (-52.0, 23.5),      # temple, outside the outer eye corner
    "Tside": (-57.0, 68.0),  # upper temple corner of the layout
    "T17": (-40.0, 78.0),    # forehead top
    "T21": (-17.0, 82.0),    # forehead top
}
_DERIVED_MID = {
    "G": (0.0, 46.5),        # glabella, between the brows
    "K57": (0.0, -60.0),     # mentolabial sulcus
    "Tmid": (0.0, 83.0),     # forehead top, midline
}
# Nodes given by explicit landmark weights, never projected onto the surface (inside the mouth hole).
_INTERPOLATED_MID = {"M": {62: 0.5, 66: 0.5}}

# The patches of the right half (corner order is normalised to counter-clockwise on the chart).
_QUADS_RIGHT = [
    (36, 39, 40, 41),              # eye (upper lid 36-37-38-39 is one edge)
    (17, 21, 39, 36),              # upper eyelid, brow above
    ("G", 21, 39, 28),             # nose bridge beside the inner eye corner (midline G-27-28)
    (28, 39, 40, "Di"),            # below the inner eye corner
    ("Di", "Do", 41, 40),          # lower eyelid
    ("Do", "Q", 36, 41),           # outer eye corner, below
    (36, 17, "Xb", "Q"),           # outer eye corner, above (temple)
    ("Q", "Xb", 0, "Do"),          # temple
    (28, "Di", 31, 30),            # side of the nose (midline 28-29-30)
    (30, 31, 32, 33),              # nose base, nostril
    (32, 31, 48, 50),              # upper lip beside the philtrum (nasolabial fold 31-48)
    (33, 32, 50, 51),              # philtrum
    (48, 50, 61, 60),              # upper lip red (lip ring)
    (50, 51, 62, 61),
    (57, 58, 67, 66),              # lower lip red
    (58, 48, 60, 67),
    (60, 61, 62, "M"),             # inside the mouth: interpolated
    (66, 67, 60, "M"),
    ("Do", "Di", 31, "C1"),        # upper cheek
    ("C1", 31, 48, "Y"),           # cheek beside the nasolabial fold
    (0, "Do", "C1", 2),            # outer cheek (jaw 0-1-2)
    (2, "C1", "Y", 4),             # lower cheek (jaw 2-3-4)
    (4, "Y", "K58", 6),            # jaw (4-5-6)
    ("Y", 48, 58, "K58"),          # below the mouth corner
    ("K58", 58, 57, "K57"),        # below the lower lip
    (6, "K58", "K57", 8),          # chin (6-7-8)
    ("Tside", "T17", 17, "Xb"),    # upper temple
    (17, "T17", "T21", 21),        # forehead above the brow
    (21, "T21", "Tmid", "G"),      # forehead centre
]

# Landmarks lying on an edge between two corners, in order from the first corner to the second.
_WAYPOINTS_RIGHT = {
    (17, 21): (18, 19, 20), (36, 39): (37, 38), ("G", 28): (27,), (28, 30): (29,),
    (48, 50): (49,), (58, 48): (59,), (0, 2): (1,), (2, 4): (3,), (4, 6): (5,), (6, 8): (7,),
}


def _mirror_node(node):
    if isinstance(node, (int, np.integer)):
        return int(MIRROR[node])
    if node in _DERIVED_RIGHT:
        return node + "_L"
    return node  # midline


def _rigid_transform(source: np.ndarray, target: np.ndarray):
    """``rotation, source_centre, target_centre`` with ``(x - source_centre) @ rotation + target_centre``
    the least-squares rigid map of ``source`` onto ``target`` (Kabsch, no reflection)."""
    mu_s, mu_t = source.mean(0), target.mean(0)
    u, _, vt = np.linalg.svd((source - mu_s).T @ (target - mu_t))
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    return u @ np.diag([1.0, 1.0, d]) @ vt, mu_s, mu_t


def surface_heights(vertices, faces, landmarks, reference, points_xy) -> np.ndarray:
    """Height z of a scan's surface at chart points ``(x, y)`` of the reference frame.

    The scan is moved rigidly onto the reference by its landmarks; the height is that of the front-most
    triangle over each point, or NaN where no triangle is (outside the scan).
    """
    rotation, mu_s, mu_t = _rigid_transform(np.asarray(landmarks, np.float64), reference)
    corners = ((np.asarray(vertices, np.float64) - mu_s) @ rotation + mu_t)[np.asarray(faces)]  # (F, 3, 3)
    a = corners[:, 0, :2]
    e1, e2 = corners[:, 1, :2] - a, corners[:, 2, :2] - a
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    usable = np.abs(det) > 1e-12
    det = np.where(usable, det, 1.0)
    d = np.asarray(points_xy, np.float64)[:, None, :] - a[None]  # (Q, F, 2)
    u = (d[..., 0] * e2[:, 1] - d[..., 1] * e2[:, 0]) / det
    w = (e1[:, 0] * d[..., 1] - e1[:, 1] * d[..., 0]) / det
    inside = usable & (u >= 0) & (w >= 0) & (u + w <= 1)
    z = corners[:, 0, 2] + u * (corners[:, 1, 2] - corners[:, 0, 2]) + w * (corners[:, 2, 2] - corners[:, 0, 2])
    z = np.where(inside, z, -np.inf).max(1)
    return np.where(np.isfinite(z), z, np.nan)


def derived_node_heights(scans, reference) -> dict:
    """The heights of the derived nodes on the reference face: for each node the median over ``scans``
    (and over the node and its mirror image, so the layout stays symmetric) of the surface height there.

    Parameters
    ----------
    scans : sequence of Scan
        Faces with ``vertices``, ``faces`` and 68 ``landmarks``.
    reference : (68, 3) array_like
        The reference face (:func:`reference_landmarks`).

    Returns
    -------
    dict
        Node name -> z (mm), for the nodes of the right half and the midline.
    """
    reference = check_reference(reference)
    names = list(_DERIVED_RIGHT) + list(_DERIVED_MID)
    xy = np.array([(_DERIVED_RIGHT | _DERIVED_MID)[n] for n in names], np.float64)
    both = np.vstack([xy, xy * [-1.0, 1.0]])
    heights = np.stack([surface_heights(s.vertices, s.faces, s.landmarks, reference, both) for s in scans])
    heights = np.concatenate([heights[:, :len(names)], heights[:, len(names):]])
    missing = np.all(np.isnan(heights), axis=0)
    if missing.any():
        raise ValueError(f"the scans' surfaces do not reach the layout nodes {[names[i] for i in np.flatnonzero(missing)]}"
                         f" (scans: {[s.name for s in scans][:5]}); give prepare scans that cover the face "
                         f"from the forehead to the chin")
    return dict(zip(names, np.nanmedian(heights, axis=0).tolist()))


def thin_plate_weights(points: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Rows of weights (sum 1) that evaluate at ``points`` the 3D thin-plate spline (kernel ``r``)
    interpolating values given at ``centres``: ``f(points) = weights @ values``."""
    n = len(centres)
    kernel = np.linalg.norm(centres[:, None] - centres[None], axis=2)
    affine = np.hstack([centres, np.ones((n, 1))])
    system = np.zeros((n + 4, n + 4))
    system[:n, :n], system[:n, n:], system[n:, :n] = kernel, affine, affine.T
    query = np.hstack([np.linalg.norm(points[:, None] - centres[None], axis=2), points, np.ones((len(points), 1))])
    return np.linalg.solve(system.T, query.T).T[:, :n]


@dataclass
class Layout:
    """The patch layout as arrays (built by :func:`face_layout` from a reference face).

    Attributes
    ----------
    reference : (68, 3) float
        The reference face's landmarks the layout was built on (:func:`reference_landmarks`).
    node_names : list
        Landmark index (int) or derived-node name (str) per node.
    node_weights : (n_nodes, 68) float
        Each node as an affine combination of the 68 landmarks (rows sum to 1).
    node_projected : (n_nodes,) bool
        False for nodes placed by interpolation only (the mouth centre).
    node_chart : (n_nodes, 2) float
        Position on the 2D chart (the reference face seen from the front, mm).
    quads : (P, 4) int
        Node ids of each patch, counter-clockwise on the chart.
    patch_interpolated : (P,) bool
        Patches inside the inner lip contour: not projected onto the surface.
    edges : (E, 2) int
        Node ids; the edge's own direction is ``edges[e, 0] -> edges[e, 1]``.
    edge_waypoints : list of tuple of int
        Landmarks on each edge, in the edge's direction.
    edge_on_surface : (E,) bool
        False for the chords to the mouth centre (straight, interpolated).
    patch_edges : (P, 4) int and patch_edge_forward : (P, 4) bool
        Side k of patch p goes from corner k to corner k+1 along edge ``patch_edges[p, k]``, in the
        edge's own direction when ``patch_edge_forward[p, k]``.
    edge_class : (E,) int
        Edges that must have the same number of samples (opposite sides of a patch, transitively).
    """

    reference: np.ndarray
    node_names: list
    node_weights: np.ndarray
    node_projected: np.ndarray
    node_chart: np.ndarray
    quads: np.ndarray
    patch_interpolated: np.ndarray
    edges: np.ndarray
    edge_waypoints: list
    edge_on_surface: np.ndarray
    patch_edges: np.ndarray
    patch_edge_forward: np.ndarray
    edge_class: np.ndarray
    n_classes: int = field(default=0)
    edge_min_coarse_samples: np.ndarray | None = None  # (E,) at least this many samples on the coarse level
    patch_mirrored: np.ndarray | None = None  # (P,) left-half patch: its grid cells split on the other
    #                                           diagonal, so that the triangulation is mirror-symmetric

    @property
    def n_nodes(self) -> int:
        return len(self.node_names)

    def node_positions(self, landmarks: np.ndarray) -> np.ndarray:
        """The nodes on one face, before projection: ``(n_nodes, 3)`` from its ``(68, 3)`` landmarks."""
        return self.node_weights @ landmarks

    def edge_knots(self, e: int) -> list:
        """The knots of edge ``e`` in its direction: start node, waypoint landmarks, end node."""
        a, b = self.edges[e]
        return [("node", int(a))] + [("lmk", int(w)) for w in self.edge_waypoints[e]] + [("node", int(b))]


def face_layout(reference, heights: dict | None = None) -> Layout:
    """Build and validate the face layout (right half designed, mirrored) on a reference face.

    Parameters
    ----------
    reference : (68, 3) array_like
        The reference face's landmarks, in the frame of :func:`reference_landmarks` (which computes
        it from the landmarks of the scans being registered). The derived nodes' thin-plate weights,
        the chart and the patches' orientation come from it.
    heights : dict, optional
        Height z of each derived node (right half and midline) on the reference face, from
        :func:`derived_node_heights` (``PatchResampler.prepare`` measures them on its scans). None:
        the height of the nearest reference landmark, enough for the chart (which does not depend on
        the heights) but not for registering.
    """
    reference = check_reference(reference)
    quads_named, mirrored, waypoints = _mirrored_patches()
    names = []
    for q in quads_named:
        for n in q:
            if n not in names:
                names.append(n)
    index = {n: i for i, n in enumerate(names)}
    weights, projected = _node_weights(names, reference, heights)
    chart = (weights @ reference)[:, :2]

    quads = np.array([[index[n] for n in q] for q in quads_named])
    # counter-clockwise on the chart (x right, y up) = counter-clockwise seen from +z
    p = chart[quads]
    signed = 0.5 * np.sum(p[:, :, 0] * np.roll(p[:, :, 1], -1, 1) - np.roll(p[:, :, 0], -1, 1) * p[:, :, 1], 1)
    quads[signed < 0] = quads[signed < 0][:, ::-1]
    interpolated = np.array([index["M"] in q for q in quads])

    edges, edge_way, patch_edges, forward = _patch_sides(quads, names, waypoints)
    _check_topology(names, quads, edges, edge_way)
    _check_convex(names, quads, edge_way, patch_edges, forward, reference, chart)
    edge_class = _chord_classes(patch_edges, len(edges))
    on_surface = np.array([index["M"] not in e for e in edges])
    # the lip red, from the outer to the inner lip contour, is only 2-9 mm high but carries the lips'
    # shape: at least 2 coarse samples (8 at the default resolution) across it
    outer_lip, inner_lip = set(range(48, 60)), set(range(60, 68))
    min_samples = np.ones(len(edges), np.int64)
    for e, (a, b) in enumerate(edges):
        ends = {names[a], names[b]}
        if ends & outer_lip and ends & inner_lip:
            min_samples[e] = 2
    return Layout(reference, names, weights, projected, chart, quads, interpolated, edges, edge_way, on_surface,
                  patch_edges, forward, edge_class, int(edge_class.max()) + 1, min_samples,
                  np.array(mirrored))


def _mirrored_patches():
    """The designed right-half patches and their mirror images (named nodes), which of them are
    mirrored, and the waypoints of every edge of both halves."""
    quads_named = list(_QUADS_RIGHT) + [tuple(_mirror_node(n) for n in q) for q in _QUADS_RIGHT]
    mirrored = [False] * len(_QUADS_RIGHT) + [True] * len(_QUADS_RIGHT)
    # drop mirror duplicates of patches lying on the midline (none at present, but keep it safe)
    seen, unique, unique_mirrored = set(), [], []
    for q, m in zip(quads_named, mirrored):
        key = frozenset(q)
        if key not in seen:
            seen.add(key)
            unique.append(q)
            unique_mirrored.append(m)
    waypoints = dict(_WAYPOINTS_RIGHT)
    for (a, b), w in _WAYPOINTS_RIGHT.items():
        waypoints[(_mirror_node(a), _mirror_node(b))] = tuple(int(MIRROR[x]) for x in w)
    return unique, unique_mirrored, waypoints


def _node_weights(names: list, reference: np.ndarray, heights: dict | None):
    """Each node as an affine combination of the 68 landmarks, and whether it is projected."""
    weights = np.zeros((len(names), 68))
    projected = np.ones(len(names), bool)
    if heights is None:
        heights = {n: float(reference[np.argmin(np.linalg.norm(reference[:, :2] - xy, axis=1)), 2])
                   for n, xy in (_DERIVED_RIGHT | _DERIVED_MID).items()}
    missing = sorted((set(_DERIVED_RIGHT) | set(_DERIVED_MID)) - set(heights))
    if missing or not all(np.isfinite(heights[n]) for n in (_DERIVED_RIGHT | _DERIVED_MID)):
        raise ValueError(f"face_layout: heights must give a finite z for every derived node; missing {missing}")
    derived = {name: (x, y, float(heights[name])) for name, (x, y) in _DERIVED_MID.items()}
    for name, (x, y) in _DERIVED_RIGHT.items():
        derived[name] = (x, y, float(heights[name]))
        derived[name + "_L"] = (-x, y, float(heights[name]))
    for i, n in enumerate(names):
        if isinstance(n, int):
            weights[i, n] = 1.0
        elif n in _INTERPOLATED_MID:
            for k, w in _INTERPOLATED_MID[n].items():
                weights[i, k] = w
            projected[i] = False
        else:
            weights[i] = thin_plate_weights(np.array([derived[n]], float), reference)[0]
    return weights, projected


def _patch_sides(quads: np.ndarray, names: list, waypoints: dict):
    """The edges (each once, in the direction of the first patch using it), their waypoints, and per
    patch side its edge and whether it runs along the edge's direction."""
    edge_index, edges, edge_way, patch_edges, forward = {}, [], [], [], []
    for q in quads:
        row_e, row_f = [], []
        for k in range(4):
            a, b = int(q[k]), int(q[(k + 1) % 4])
            if (a, b) in edge_index:
                raise ValueError(f"layout: edge {names[a]}-{names[b]} is used twice in the same direction")
            if (b, a) in edge_index:
                row_e.append(edge_index[(b, a)])
                row_f.append(False)
                continue
            e = len(edges)
            edge_index[(a, b)] = e
            edges.append((a, b))
            na, nb = names[a], names[b]
            if (na, nb) in waypoints:
                edge_way.append(tuple(waypoints[(na, nb)]))
            elif (nb, na) in waypoints:
                edge_way.append(tuple(waypoints[(nb, na)][::-1]))
            else:
                edge_way.append(())
            row_e.append(e)
            row_f.append(True)
        patch_edges.append(row_e)
        forward.append(row_f)
    return np.array(edges), edge_way, np.array(patch_edges), np.array(forward)


def _check_topology(names: list, quads: np.ndarray, edges: np.ndarray, edge_way: list) -> None:
    """Every landmark exactly once (a corner or a waypoint), and the patches form a disc."""
    used = set(w for ws in edge_way for w in ws) | set(n for n in names if isinstance(n, int))
    missing = sorted(set(range(68)) - used)
    if missing:
        raise ValueError(f"layout: landmarks {missing} are neither corners nor waypoints")
    n_faces, n_edges, n_nodes = len(quads), len(edges), len(names)
    if n_nodes - n_edges + n_faces != 1:
        raise ValueError(f"layout is not a disc: V - E + F = {n_nodes - n_edges + n_faces}")
    used_waypoints = [w for ws in edge_way for w in ws]
    if len(used_waypoints) != len(set(used_waypoints)):
        raise ValueError("layout: a waypoint landmark lies on two edges")


def _check_convex(names, quads, edge_way, patch_edges, forward, reference, chart) -> None:
    """Every patch (nearly) convex on the chart, measured with the first segment of each side: a
    reflex corner makes the grid fold over; a corner on a straight line (e.g. 32 between the
    nostril corners) is harmless."""
    def leaving(a, b, e, fwd):
        way = edge_way[e] if fwd else edge_way[e][::-1]
        target = reference[way[0], :2] if way else chart[b]
        return target - chart[a]

    for p, q in enumerate(quads):
        for k in range(4):
            a, nxt, prv = q[k], q[(k + 1) % 4], q[(k - 1) % 4]
            out_dir = leaving(a, nxt, patch_edges[p, k], forward[p, k])
            back = patch_edges[p, (k - 1) % 4]
            in_dir = leaving(a, prv, back, not forward[p, (k - 1) % 4])
            angle = np.degrees(np.arctan2(out_dir[0] * in_dir[1] - out_dir[1] * in_dir[0],
                                          out_dir @ in_dir)) % 360
            if angle > 195:
                raise ValueError(f"layout: patch {[names[i] for i in q]} has a reflex corner at {names[a]}")


def _chord_classes(patch_edges: np.ndarray, n_edges: int) -> np.ndarray:
    """Chord classes: opposite sides of every patch share their sample count (union-find)."""
    parent = list(range(n_edges))

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for row in patch_edges:
        for k in (0, 1):
            ra, rb = find(row[k]), find(row[k + 2])
            if ra != rb:
                parent[ra] = rb
    roots = np.array([find(i) for i in range(n_edges)])
    _, edge_class = np.unique(roots, return_inverse=True)
    return edge_class

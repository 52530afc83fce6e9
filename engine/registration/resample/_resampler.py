"""The patch-resampling registration (:class:`PatchResampler`): the reference face and layout,
the sample counts per chord class, and per scan the traced boundaries, grids, relaxation and
subdivision (the steps are described in :mod:`engine.registration.resample` and ``docs/resample.md``).

Usage::

    resampler = PatchResampler()
    resampler.prepare(scans[:8])          # reference face, layout and common topology from a few scans
    face = resampler.register(scan)       # RegisteredFace in the scan's own coordinates
    resampler.triangles, resampler.landmarks, resampler.uv
"""

from __future__ import annotations

import time

import numpy as np

from ._boundary import mesh_graph, shortest_path_segments, straight_segments, trace_boundaries
from ._grid import LevelTopology, build_level, chart_coordinates, coons_fill, cylindrical_chart, upsample
from ._layout import Layout, check_reference, derived_node_heights, face_layout, reference_landmarks
from ._relax import even_out_grid_lines, relax
from ._surface import SurfaceProjector

from .._base import RegisteredFace


__all__ = ["PatchResampler"]


def _median_edge_length(vertices: np.ndarray, faces: np.ndarray) -> float:
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return float(np.median(np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1)))


class PatchResampler:
    """Patch-resampling registration (``name = "resample"``), picklable for a process pool.

    Parameters
    ----------
    spacing : float or None
        Target grid spacing on the finest level (mm). ``None``: chosen in :meth:`prepare` so that the
        vertex density matches the scans' (a triangle mesh with median edge ``l`` has about
        ``1.15 / l**2`` vertices per mm^2, a quad grid of spacing ``s`` has ``1 / s**2``: ``s = 0.93 l``),
        divided by ``density``.
    density : float
        Multiplies the linear sampling density when ``spacing`` is None (1 = the scans' density).
    levels : int
        Subdivision levels after the coarse grid (each doubles the samples per patch side).
    relax_iterations : sequence of int
        Spring-relaxation sweeps on each level (coarse to fine); the last value repeats.
    boundary_iterations : sequence of int
        Boundary-curve iterations (project, shorten, re-space) on each level.
    neighbours : int
        Nearest scan vertices whose triangles are searched for the closest point (2 is exact for
        more than 99.7 % of queries on these scans; the relaxation sweeps, whose points are already on
        the surface, search 1).
    prepare_scans : int
        How many scans :meth:`prepare` wants (``build_model`` spreads them over the set).
    geodesic_start : bool
        Start the boundary curves on the coarse level from the shortest paths on the scan's edge graph
        between their knots (else from the straight chords, the default: on 10 scans the shortest-path
        start gave the same number of folded triangles, 811 against 816, for 30 % more time).
    even_lines : bool
        After the spring relaxation of each level, re-space every grid line to uniform arc length
        (see :func:`._relax.even_out_grid_lines`).
    max_stretch : float
        No patch side is sampled more than this many times coarser than ``spacing`` (see
        :meth:`prepare`: the sample count of a chord class of edges follows its typical edge).
    reference : (68, 3) array_like, optional
        The reference face the layout is built on (:func:`._layout.reference_landmarks`). ``None``:
        :meth:`prepare` computes it from the landmarks of the scans it is given, unless
        :meth:`use_reference_landmarks` has been called (``build_model`` does, with all scans').

    Attributes
    ----------
    layout : Layout
        The patch layout, built by :meth:`prepare` (a RuntimeError before).
    reference_ : (68, 3) ndarray or None
        The reference face the layout was built on.
    """

    name = "resample"

    def __init__(self, *, spacing: float | None = None, density: float = 1.0, levels: int = 2,
                 relax_iterations=(30, 10, 3), boundary_iterations=(4, 2, 1), neighbours: int = 2,
                 prepare_scans: int = 8, max_stretch: float = 2.0, even_lines: bool = True,
                 geodesic_start: bool = False, reference=None):
        if spacing is not None and not spacing > 0:
            raise ValueError(f"spacing must be a positive number of mm, not {spacing!r}")
        if not density > 0:
            raise ValueError(f"density must be positive, not {density!r}")
        if int(levels) != levels or levels < 0 or levels > 5:
            raise ValueError(f"levels must be an integer in 0..5, not {levels!r}")
        self.spacing = spacing
        self.density = float(density)
        self.levels = int(levels)
        self.relax_iterations = tuple(int(i) for i in relax_iterations)
        self.boundary_iterations = tuple(int(i) for i in boundary_iterations)
        self.neighbours = int(neighbours)
        self.prepare_scans = int(prepare_scans)
        if not max_stretch >= 1:
            raise ValueError(f"max_stretch must be >= 1, not {max_stretch!r}")
        self.max_stretch = float(max_stretch)
        self.even_lines = bool(even_lines)
        self.geodesic_start = bool(geodesic_start)
        # the layout is built in prepare() on the reference face of the scans' own landmarks (no
        # committed, data-derived reference table)
        self.reference = None if reference is None else check_reference(reference)
        self.reference_: np.ndarray | None = None
        self._layout: Layout | None = None
        self.triangles: np.ndarray | None = None
        self.landmarks: np.ndarray | None = None
        self.uv: np.ndarray | None = None
        self.spacing_: float | None = None
        self._levels: list[LevelTopology] = []

    # ------------------------------------------------------------------ topology
    @property
    def layout(self) -> Layout:
        """The patch layout (built by :meth:`prepare` on the reference face)."""
        if self._layout is None:
            raise RuntimeError("PatchResampler: call prepare(scans) first; the patch layout is built "
                               "there from the reference face of the scans' landmarks")
        return self._layout

    def use_reference_landmarks(self, landmark_sets) -> None:
        """Build the layout in :meth:`prepare` on the reference face of these landmarks (e.g. all the
        scans of a build, read cheaply from their ``.lmk.txt``) instead of the prepare scans' own.

        Parameters
        ----------
        landmark_sets : (S, 68, 3) array_like
            The 68 3D landmarks of ``S`` faces, each in its own coordinates.
        """
        self.reference = reference_landmarks(landmark_sets)

    def use_reference_landmark_files(self, paths) -> None:
        """:meth:`use_reference_landmarks` with the landmarks read from ``.lmk.txt`` files; files that
        cannot be read or do not hold 68 points are left out (their scans fail on their own later).

        Parameters
        ----------
        paths : sequence of path
            ``scan_XXX.lmk.txt`` files (68 lines ``x y z``).
        """
        from engine.io import read_landmarks3d

        sets = []
        for path in paths:
            try:
                landmarks = np.asarray(read_landmarks3d(path), np.float64)
            except (OSError, ValueError):
                continue
            if landmarks.shape == (68, 3) and np.all(np.isfinite(landmarks)):
                sets.append(landmarks)
        if not sets:
            raise ValueError("PatchResampler: none of the landmark files could be read as 68 3D points")
        self.use_reference_landmarks(np.stack(sets))

    def prepare(self, scans) -> None:
        """Fix the reference face, the layout and the common topology.

        The reference face is :attr:`reference` if set, else the symmetric Procrustes mean of the
        ``scans``' landmarks (:func:`._layout.reference_landmarks`); the layout is built on it. Then
        the layout's edge lengths are measured on ``scans`` (the paper's "statistics of all rectangle
        side lengths"), every chord class of edges gets a sample count that reaches the target
        spacing, and all levels are indexed."""
        scans = list(scans)
        if not scans:
            raise ValueError("PatchResampler.prepare needs at least one scan")
        if self.reference is not None:
            reference = self.reference
        else:
            bad = [s.name for s in scans if np.shape(s.landmarks) != (68, 3)]
            if bad:
                raise ValueError(f"PatchResampler.prepare: scans {bad[:5]} have no (68, 3) landmarks")
            reference = reference_landmarks(np.stack([np.asarray(s.landmarks, np.float64) for s in scans]))
        heights = derived_node_heights(scans, reference)
        try:
            layout = face_layout(reference, heights)
        except ValueError as error:
            if self.reference is not None:
                raise
            # the mean of very few faces can bend a patch corner reflex (a mouth corner: about 5 % of
            # random sets of 5-10 scans; none of 60 sets of 20 or 40)
            raise ValueError(f"{error}: the reference face of these {len(scans)} scans' landmarks is not "
                             f"typical enough; give the landmarks of more scans with "
                             f"use_reference_landmarks() (build_model uses all scans')") from error
        self._layout = layout
        self.reference_ = layout.reference
        n_edges = len(layout.edges)
        # a measuring topology: 24 samples per edge, knots evenly spread (24 divides by 1..4 segments)
        probe_knots = [np.round(np.linspace(0, 24, len(w) + 2)).astype(int) for w in layout.edge_waypoints]
        probe = build_level(layout, np.full(layout.n_classes, 24), probe_knots, 0)
        segment_lengths = [np.zeros(len(w) + 1) for w in layout.edge_waypoints]
        edge_lengths = []
        for scan in scans:
            projector = SurfaceProjector(scan.vertices, scan.faces, None, k=self.neighbours)
            x = self._traced_boundaries(scan, projector, probe, iterations=3)
            for e in range(n_edges):
                p = x[probe.edge_ids[e]]
                step = np.linalg.norm(np.diff(p, axis=0), axis=1)
                k = probe_knots[e]
                segment_lengths[e] += np.add.reduceat(step, k[:-1]) / len(scans)
            edge_lengths.append([segment_lengths[e].sum() for e in range(n_edges)])
        lengths = np.array([s.sum() for s in segment_lengths])
        if self.spacing is not None:
            spacing = float(self.spacing)
        else:
            spacing = 0.93 * np.median([_median_edge_length(s.vertices, s.faces) for s in scans]) / self.density
        self.spacing_ = spacing
        coarse = spacing * 2 ** self.levels
        base = np.ones(layout.n_classes, np.int64)
        for c in range(layout.n_classes):
            members = np.flatnonzero(layout.edge_class == c)
            # Opposite patch sides share a count, and a chord class can join a 6 mm lip edge to a
            # 47 mm jaw edge. The count meets the target spacing for the class's typical (geometric
            # mean) edge, but no edge may be sampled more than ``max_stretch`` times coarser than the
            # target; every knot of an edge needs its own sample.
            typical = np.exp(np.mean(np.log(np.maximum(lengths[members], 1e-3))))
            need = max(int(np.round(typical / coarse)),
                       int(np.ceil(lengths[members].max() / (coarse * self.max_stretch))),
                       max(len(layout.edge_waypoints[e]) + 1 for e in members),
                       int(layout.edge_min_coarse_samples[members].max()), 1)
            base[c] = need
        base_knots = []
        for e in range(n_edges):
            n = int(base[layout.edge_class[e]])
            fractions = np.cumsum(segment_lengths[e]) / max(segment_lengths[e].sum(), 1e-9)
            idx = [0]
            n_knots = len(fractions)
            for k, f in enumerate(fractions[:-1], start=1):
                idx.append(int(np.clip(np.round(f * n), idx[-1] + 1, n - (n_knots - k))))
            idx.append(n)
            base_knots.append(np.array(idx))
        self._base_counts = base
        self._base_knots = base_knots
        self._edge_lengths = lengths
        self._levels = [build_level(layout, base, base_knots, level) for level in range(self.levels + 1)]
        final = self._levels[-1]
        self._surface_mask = [self._on_surface_mask(t) for t in self._levels]
        self.triangles = final.triangles
        self.landmarks = final.landmark_ids
        # texture chart: the layout unrolled around a vertical cylinder through the reference face
        chart = chart_coordinates(layout, final, cylindrical_chart(layout.reference),
                                  cylindrical_chart(layout.node_weights @ layout.reference))
        lo, hi = chart.min(0), chart.max(0)
        self.chart = chart
        self.uv = (chart - lo) / (hi - lo).max() + (1 - (hi - lo) / (hi - lo).max()) / 2

    def _on_surface_mask(self, topo: LevelTopology) -> np.ndarray:
        mask = np.ones(topo.n_vertices, bool)
        mask[:self.layout.n_nodes] = self.layout.node_projected
        for e in np.flatnonzero(~self.layout.edge_on_surface):
            mask[topo.edge_ids[e][1:-1]] = False
        mask[topo.interior_ids[~topo.interior_projected]] = False
        return mask

    @property
    def n_vertices(self) -> int:
        self._require_prepared()
        return self._levels[-1].n_vertices

    def parameters(self) -> dict:
        """Build parameters for the model's provenance (JSON-serialisable)."""
        return {"method": self.name, "spacing_mm": self.spacing_, "levels": self.levels, "max_stretch": self.max_stretch, "even_lines": self.even_lines, "geodesic_start": self.geodesic_start,
                "relax_iterations": list(self.relax_iterations),
                "boundary_iterations": list(self.boundary_iterations),
                "patches": None if self._layout is None else int(len(self._layout.quads)),
                "layout_nodes": None if self._layout is None else int(self._layout.n_nodes),
                "vertices": None if not self._levels else int(self._levels[-1].n_vertices),
                "triangles": None if self.triangles is None else int(len(self.triangles))}

    def _require_prepared(self):
        if not self._levels:
            raise RuntimeError("PatchResampler: call prepare(scans) before register(scan)")

    # ------------------------------------------------------------------ one scan
    def _traced_boundaries(self, scan, projector, topo, *, iterations: int) -> np.ndarray:
        """Layout nodes placed on ``scan`` and the patch boundary curves between them traced on its
        surface (started straight or along mesh shortest paths, then projected and respaced)."""
        x = self._initial_nodes(scan, projector, topo)
        if self.geodesic_start:
            shortest_path_segments(x, topo, projector.vertices, mesh_graph(scan.vertices, scan.faces),
                                   projector.tree)
        else:
            straight_segments(x, topo)
        trace_boundaries(x, topo, projector.project, iterations=iterations)
        return x

    def _initial_nodes(self, scan, projector: SurfaceProjector, topo: LevelTopology) -> np.ndarray:
        """Vertex array of ``topo`` with the nodes and landmark knots set (other rows zero)."""
        layout = self.layout
        landmarks = np.asarray(scan.landmarks, np.float64)
        if landmarks.shape != (68, 3) or not np.all(np.isfinite(landmarks)):
            raise ValueError(f"{scan.name}: need 68 finite 3D landmarks, got shape {landmarks.shape}")
        on_surface_landmarks = projector.project(landmarks)
        nodes = layout.node_weights @ landmarks
        proj = layout.node_projected
        nodes[proj] = projector.project(nodes[proj])
        # interpolated nodes (mouth centre) are combinations of the surface landmarks
        nodes[~proj] = layout.node_weights[~proj] @ on_surface_landmarks
        x = np.zeros((topo.n_vertices, 3))
        x[:layout.n_nodes] = nodes
        x[topo.landmark_ids] = on_surface_landmarks
        return x

    def _iterations(self, values, level):
        return values[min(level, len(values) - 1)]

    def register(self, scan) -> RegisteredFace:
        """Resample one scan into the common topology (vertices in the scan's own coordinates)."""
        self._require_prepared()
        start, cpu_start = time.perf_counter(), time.process_time()
        if len(scan.faces) == 0 or len(scan.vertices) < 3:
            raise ValueError(f"{scan.name}: the scan has no triangles")
        projector = SurfaceProjector(scan.vertices, scan.faces, scan.colours, k=self.neighbours)
        project = projector.project
        topo = self._levels[0]
        x = self._traced_boundaries(scan, projector, topo,
                                    iterations=self._iterations(self.boundary_iterations, 0))
        coons_fill(x, topo)
        mask = self._surface_mask[0]
        x[mask] = project(x[mask])
        relax(x, topo, projector.project_near_with_normals, iterations=self._iterations(self.relax_iterations, 0))
        if self.even_lines:
            even_out_grid_lines(x, topo, projector.project_near)
        for level in range(1, self.levels + 1):
            fine = self._levels[level]
            x = upsample(x, topo, fine)
            topo = fine
            trace_boundaries(x, topo, project, iterations=self._iterations(self.boundary_iterations, level))
            relax(x, topo, projector.project_near_with_normals, iterations=self._iterations(self.relax_iterations, level))
            if self.even_lines:
                even_out_grid_lines(x, topo, projector.project_near)
        mask = self._surface_mask[-1]
        foot, face_ids, bary = projector.closest(x)
        x[mask] = foot[mask]
        # colours: at the closest surface point (for the interpolated mouth interior: of its rim)
        colours = projector.colour_at(face_ids, bary)
        error = np.linalg.norm(x[self.landmarks] - scan.landmarks, axis=1)
        seconds = time.perf_counter() - start
        return RegisteredFace(name=scan.name, vertices=x, colours=np.clip(colours, 0, 1),
                              landmark_error_mm=float(error.mean()),
                              extra={"seconds": seconds, "cpu_seconds": time.process_time() - cpu_start,
                                     "landmark_error_max_mm": float(error.max()),
                                     "interpolated_to_surface_mean_mm": float(np.linalg.norm(
                                         foot[~mask] - x[~mask], axis=1).mean()) if (~mask).any() else 0.0})

"""Patch-resampling correspondence (engine.model.build._resample)."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from scipy.spatial import Delaunay

from engine.io import Scan
from engine.model.build._resample import PatchResampler, face_layout
from engine.model.build._resample._layout import REFERENCE_LANDMARKS
from engine.model.build._resample._surface import SurfaceProjector


def height(x, y):
    """A face-like height field (mm): a rounded head, a nose ridge, a brow ridge."""
    return (35.0 * (1 - (x / 80.0) ** 2) - 12.0 * (y / 100.0) ** 2
            + 20.0 * np.exp(-x ** 2 / (2 * 7.0 ** 2) - (y - 8.0) ** 2 / (2 * 16.0 ** 2))
            + 5.0 * np.exp(-(np.abs(x) - 30.0) ** 2 / (2 * 12.0 ** 2) - (y - 45.0) ** 2 / (2 * 5.0 ** 2)))


def rotation(rx, ry, rz):
    cx, cy, cz, sx, sy, sz = np.cos(rx), np.cos(ry), np.cos(rz), np.sin(rx), np.sin(ry), np.sin(rz)
    rot_x = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    rot_y = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rot_z = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rot_z @ rot_y @ rot_x


def _inside_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Even-odd ray casting, vectorised over points."""
    inside = np.zeros(len(points), bool)
    x, y = points[:, 0], points[:, 1]
    for (x0, y0), (x1, y1) in zip(polygon, np.roll(polygon, -1, 0)):
        crosses = (y0 > y) != (y1 > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            x_at = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
        inside ^= crosses & (x < x_at)
    return inside


def synthetic_scan(seed: int, *, n_points=6000, rigid=None, open_mouth=False, name="synthetic") -> Scan:
    """The height field over the face region, triangulated from random samples (a different mesh per
    seed), with the reference landmarks put on the surface, optionally a hole inside the inner lips and
    a rigid motion."""
    rng = np.random.default_rng(seed)
    xy = np.column_stack([rng.uniform(-80, 80, n_points), rng.uniform(-90, 95, n_points)])
    xy = np.vstack([xy, REFERENCE_LANDMARKS[:, :2]])  # landmarks are mesh vertices: exact on the surface
    faces = Delaunay(xy).simplices
    vertices = np.column_stack([xy, height(xy[:, 0], xy[:, 1])])
    # counter-clockwise seen from +z
    e1, e2 = vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]]
    flip = np.cross(e1, e2)[:, 2] < 0
    faces[flip] = faces[flip][:, ::-1]
    if open_mouth:  # drop the triangles inside the (slightly shrunk) inner lip contour
        lips = REFERENCE_LANDMARKS[60:68, :2]
        lips = lips.mean(0) + 0.85 * (lips - lips.mean(0))
        faces = faces[~_inside_polygon(xy[faces].mean(1), lips)]
    landmarks = np.column_stack([REFERENCE_LANDMARKS[:, :2], height(*REFERENCE_LANDMARKS[:, :2].T)])
    colours = np.column_stack([0.5 + 0.4 * np.tanh(vertices[:, 0] / 40), 0.5 + 0.4 * np.tanh(vertices[:, 1] / 40),
                               np.full(len(vertices), 0.5)])
    if rigid is not None:
        rot, shift = rigid
        vertices = vertices @ rot.T + shift
        landmarks = landmarks @ rot.T + shift
    return Scan(name=name, vertices=vertices, faces=faces.astype(np.int64), colours=colours, landmarks=landmarks)


def _rigid():
    return rotation(0.2, -0.5, 0.3), np.array([12.0, -40.0, 250.0])


@pytest.fixture(scope="module")
def resampler():
    """A coarse resampler (4 mm grid, one subdivision) prepared on two synthetic meshes."""
    r = PatchResampler(spacing=4.0, levels=1, prepare_scans=2)
    r.prepare([synthetic_scan(1), synthetic_scan(2, rigid=_rigid())])
    return r


def test_layout_is_a_valid_disc_with_every_landmark():
    layout = face_layout()
    assert layout.n_nodes - len(layout.edges) + len(layout.quads) == 1
    on_edges = [w for ws in layout.edge_waypoints for w in ws]
    corners = [n for n in layout.node_names if isinstance(n, int)]
    assert sorted(on_edges + corners) == list(range(68))
    np.testing.assert_allclose(layout.node_weights.sum(1), 1.0, atol=1e-9)
    # the derived nodes are reproduced on the reference face (thin-plate spline of the identity)
    assert np.all(np.isfinite(layout.node_positions(REFERENCE_LANDMARKS)))


def test_topology_is_mirror_symmetric(resampler):
    from scipy.spatial import cKDTree

    from engine.model.build._resample._grid import chart_coordinates

    chart = chart_coordinates(resampler.layout, resampler._levels[-1], REFERENCE_LANDMARKS[:, :2])
    distance, mirror = cKDTree(chart).query(chart * [-1, 1])
    assert distance.max() < 1e-6
    triangles = {tuple(sorted(t)) for t in resampler.triangles.tolist()}
    assert {tuple(sorted(t)) for t in mirror[resampler.triangles].tolist()} == triangles
    from engine.model.build._resample._layout import MIRROR

    np.testing.assert_array_equal(mirror[resampler.landmarks], resampler.landmarks[MIRROR])


def test_closest_point_matches_brute_force():
    scan = synthetic_scan(3, n_points=800)
    rng = np.random.default_rng(0)
    queries = scan.vertices[rng.integers(0, len(scan.vertices), 300)] + rng.normal(0, 2.0, (300, 3))
    foot, face_ids, bary = SurfaceProjector(scan.vertices, scan.faces, k=3).closest(queries)
    import trimesh

    mesh = trimesh.Trimesh(scan.vertices, scan.faces, process=False)
    exact, distance, _ = trimesh.proximity.closest_point(mesh, queries)
    ours = np.linalg.norm(foot - queries, axis=1)
    assert np.mean(np.abs(ours - distance) < 1e-6) > 0.97
    assert np.max(ours - distance) < 0.3
    np.testing.assert_allclose(np.einsum("nj,njd->nd", bary, scan.vertices[scan.faces[face_ids]]), foot, atol=1e-9)


def test_common_topology_and_texture_chart(resampler):
    a = resampler.register(synthetic_scan(4))
    b = resampler.register(synthetic_scan(5, rigid=_rigid()))
    n = resampler.n_vertices
    assert a.vertices.shape == b.vertices.shape == (n, 3)
    assert a.colours.shape == (n, 3) and np.all((a.colours >= 0) & (a.colours <= 1))
    tri = resampler.triangles
    assert tri.min() == 0 and tri.max() == n - 1 and len(np.unique(tri)) == n  # every vertex used
    assert resampler.landmarks.shape == (68,) and len(np.unique(resampler.landmarks)) == 68
    uv = resampler.uv
    assert uv.shape == (n, 2) and uv.min() >= 0 and uv.max() <= 1
    # triangles counter-clockwise on the chart = seen from +z (outside)
    e1, e2 = uv[tri[:, 1]] - uv[tri[:, 0]], uv[tri[:, 2]] - uv[tri[:, 0]]
    assert np.mean(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] > 0) > 0.998
    # and on the registered surface too (normals towards +z on the unrotated height field)
    v = a.vertices
    normal_z = np.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]])[:, 2]
    assert np.mean(normal_z > 0) > 0.99


def test_recovers_known_correspondence_across_triangulations_and_pose(resampler):
    rot, shift = _rigid()
    a = resampler.register(synthetic_scan(6))
    b = resampler.register(synthetic_scan(7, rigid=(rot, shift)))
    b_back = (b.vertices - shift) @ rot  # undo the rigid motion
    distance = np.linalg.norm(a.vertices - b_back, axis=1)
    assert np.median(distance) < 0.2
    assert np.percentile(distance, 99) < 1.0
    # the vertices are on the surface: z matches the height field up to the triangulation's chord
    # error (about 2 mm between samples, up to 0.3 mm on the nose)
    on = resampler._surface_mask[-1]
    z_error = np.abs(a.vertices[on, 2] - height(a.vertices[on, 0], a.vertices[on, 1]))
    assert np.median(z_error) < 0.05 and np.percentile(z_error, 99) < 0.6


def test_landmark_vertices_land_on_the_landmarks(resampler):
    rot, shift = _rigid()
    scan = synthetic_scan(8, rigid=(rot, shift))
    face = resampler.register(scan)
    error = np.linalg.norm(face.vertices[resampler.landmarks] - scan.landmarks, axis=1)
    assert error.max() < 1e-4  # landmarks are mesh vertices here: exact (to float32 barycentrics)
    assert face.landmark_error_mm == pytest.approx(error.mean())


def test_open_mouth_is_interpolated_not_pulled_to_the_rim(resampler):
    scan = synthetic_scan(9, open_mouth=True)
    closed = resampler.register(synthetic_scan(9))
    face = resampler.register(scan)
    inside = ~resampler._surface_mask[-1]
    assert inside.sum() > 10
    assert np.all(np.isfinite(face.vertices))
    # inside the hole the points are interpolated across it: close to where the closed surface is,
    # not collapsed onto the hole's rim
    gap = np.linalg.norm(face.vertices[inside] - closed.vertices[inside], axis=1)
    assert np.median(gap) < 1.5
    # outside the mouth nothing changes much
    assert np.median(np.linalg.norm(face.vertices[~inside] - closed.vertices[~inside], axis=1)) < 0.3


def test_pickles_and_registers_identically(resampler):
    clone = pickle.loads(pickle.dumps(resampler))
    scan = synthetic_scan(10)
    np.testing.assert_array_equal(clone.register(scan).vertices, resampler.register(scan).vertices)


def test_bad_input_is_refused():
    with pytest.raises(RuntimeError, match="prepare"):
        PatchResampler().register(synthetic_scan(1, n_points=300))
    with pytest.raises(ValueError, match="spacing"):
        PatchResampler(spacing=-1)
    with pytest.raises(ValueError, match="at least one scan"):
        PatchResampler().prepare([])


@pytest.mark.slow
def test_real_scan_registers(shared):
    from engine.io import list_scans, load_scan

    paths = list_scans(shared / "data" / "scans")
    r = PatchResampler(prepare_scans=2)
    r.prepare([load_scan(paths[0]), load_scan(paths[90])])
    scan = load_scan(paths[1])
    face = r.register(scan)
    assert 8000 < r.n_vertices < 20000
    assert face.landmark_error_mm < 1.0
    error = np.linalg.norm(face.vertices[r.landmarks] - scan.landmarks, axis=1)
    assert np.median(error) < 0.8 and error.max() < 3.0
    # every surface vertex is on the scan
    on = r._surface_mask[-1]
    distance = np.linalg.norm(SurfaceProjector(scan.vertices, scan.faces, k=3).project(face.vertices[on])
                              - face.vertices[on], axis=1)
    assert np.percentile(distance, 99) < 0.05

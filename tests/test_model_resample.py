"""Patch-resampling correspondence (engine.registration.resample)."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from scipy.spatial import Delaunay

from engine.io import Scan, list_scans, read_landmarks3d
from engine.registration.resample import PatchResampler, face_layout, reference_landmarks
from engine.registration.resample._layout import MIRROR
from engine.registration.resample._surface import SurfaceProjector


@pytest.fixture(scope="module")
def landmark_sets(shared):
    """The 68 3D landmarks of all prototype scans (180 small text files, read at test time: nothing
    derived from the data is committed)."""
    return np.stack([read_landmarks3d(p.with_suffix(".lmk.txt")) for p in list_scans(shared / "data" / "scans")])


@pytest.fixture(scope="module")
def reference(landmark_sets):
    """The reference face the layout is designed on: symmetric Procrustes mean of all scans' landmarks."""
    return reference_landmarks(landmark_sets)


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


def synthetic_scan(reference, seed: int, *, n_points=6000, rigid=None, open_mouth=False,
                   name="synthetic") -> Scan:
    """The height field over the face region, triangulated from random samples (a different mesh per
    seed), with the reference face's landmarks (x, y) put on the surface, optionally a hole inside the
    inner lips and a rigid motion."""
    rng = np.random.default_rng(seed)
    xy = np.column_stack([rng.uniform(-80, 80, n_points), rng.uniform(-90, 95, n_points)])
    xy = np.vstack([xy, reference[:, :2]])  # landmarks are mesh vertices: exact on the surface
    faces = Delaunay(xy).simplices
    vertices = np.column_stack([xy, height(xy[:, 0], xy[:, 1])])
    # counter-clockwise seen from +z
    e1, e2 = vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]]
    flip = np.cross(e1, e2)[:, 2] < 0
    faces[flip] = faces[flip][:, ::-1]
    if open_mouth:  # drop the triangles inside the (slightly shrunk) inner lip contour
        lips = reference[60:68, :2]
        lips = lips.mean(0) + 0.85 * (lips - lips.mean(0))
        faces = faces[~_inside_polygon(xy[faces].mean(1), lips)]
    landmarks = np.column_stack([reference[:, :2], height(*reference[:, :2].T)])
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
def resampler(reference):
    """A coarse resampler (4 mm grid, one subdivision) on the reference face, prepared on two synthetic
    meshes."""
    r = PatchResampler(spacing=4.0, levels=1, prepare_scans=2, reference=reference)
    r.prepare([synthetic_scan(reference, 1), synthetic_scan(reference, 2, rigid=_rigid())])
    return r


def test_reference_face_conventions(reference, landmark_sets):
    # mirror-symmetric about x = 0, origin at the nose landmarks' centroid, x to the subject's left,
    # y up (chin below the brows, same height z), z out of the face (the nose tip in front)
    np.testing.assert_allclose(reference[MIRROR] * [-1, 1, 1], reference, atol=1e-9)
    np.testing.assert_allclose(reference[27:36].mean(0), 0, atol=1e-9)
    assert reference[16, 0] > 60 and reference[0, 0] < -60
    assert reference[19, 1] - reference[8, 1] > 100
    assert reference[8, 2] == pytest.approx(reference[[19, 24], 2].mean(), abs=1e-9)
    assert reference[30, 2] == reference[:, 2].max()
    # independent of the scans' poses and order (a rigid Procrustes mean in a fixed frame)
    rng = np.random.default_rng(3)
    subset = landmark_sets[rng.choice(len(landmark_sets), 12, replace=False)]
    moved = np.stack([x @ rotation(*rng.uniform(-0.5, 0.5, 3)).T + rng.uniform(-50, 50, 3) for x in subset])
    np.testing.assert_allclose(reference_landmarks(moved[::-1]), reference_landmarks(subset), atol=1e-4)
    # a handful of faces gives a reference close to the whole set's (the layout is built on either)
    assert np.linalg.norm(reference_landmarks(subset) - reference, axis=1).mean() < 2.5
    face_layout(reference_landmarks(landmark_sets[:20]))
    with pytest.raises(ValueError, match="68, 3"):
        reference_landmarks(np.zeros((3, 67, 3)))
    with pytest.raises(ValueError, match="68 finite"):
        face_layout(np.zeros((5, 3)))


def test_layout_is_a_valid_disc_with_every_landmark(reference):
    layout = face_layout(reference)
    assert layout.n_nodes - len(layout.edges) + len(layout.quads) == 1
    on_edges = [w for ws in layout.edge_waypoints for w in ws]
    corners = [n for n in layout.node_names if isinstance(n, int)]
    assert sorted(on_edges + corners) == list(range(68))
    np.testing.assert_allclose(layout.node_weights.sum(1), 1.0, atol=1e-9)
    # the derived nodes are reproduced on the reference face (thin-plate spline of the identity)
    assert np.all(np.isfinite(layout.node_positions(reference)))


def test_topology_is_mirror_symmetric(resampler, reference):
    from scipy.spatial import cKDTree

    from engine.registration.resample._grid import chart_coordinates

    chart = chart_coordinates(resampler.layout, resampler._levels[-1], reference[:, :2])
    distance, mirror = cKDTree(chart).query(chart * [-1, 1])
    assert distance.max() < 1e-6
    triangles = {tuple(sorted(t)) for t in resampler.triangles.tolist()}
    assert {tuple(sorted(t)) for t in mirror[resampler.triangles].tolist()} == triangles
    np.testing.assert_array_equal(mirror[resampler.landmarks], resampler.landmarks[MIRROR])


def test_closest_point_matches_brute_force(reference):
    scan = synthetic_scan(reference, 3, n_points=800)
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


def test_common_topology_and_texture_chart(resampler, reference):
    a = resampler.register(synthetic_scan(reference, 4))
    b = resampler.register(synthetic_scan(reference, 5, rigid=_rigid()))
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


def test_recovers_known_correspondence_across_triangulations_and_pose(resampler, reference):
    rot, shift = _rigid()
    a = resampler.register(synthetic_scan(reference, 6))
    b = resampler.register(synthetic_scan(reference, 7, rigid=(rot, shift)))
    b_back = (b.vertices - shift) @ rot  # undo the rigid motion
    distance = np.linalg.norm(a.vertices - b_back, axis=1)
    assert np.median(distance) < 0.2
    assert np.percentile(distance, 99) < 1.0
    # the vertices are on the surface: z matches the height field up to the triangulation's chord
    # error (about 2 mm between samples, up to 0.3 mm on the nose)
    on = resampler._surface_mask[-1]
    z_error = np.abs(a.vertices[on, 2] - height(a.vertices[on, 0], a.vertices[on, 1]))
    assert np.median(z_error) < 0.05 and np.percentile(z_error, 99) < 0.6


def test_landmark_vertices_land_on_the_landmarks(resampler, reference):
    rot, shift = _rigid()
    scan = synthetic_scan(reference, 8, rigid=(rot, shift))
    face = resampler.register(scan)
    error = np.linalg.norm(face.vertices[resampler.landmarks] - scan.landmarks, axis=1)
    assert error.max() < 1e-4  # landmarks are mesh vertices here: exact (to float32 barycentrics)
    assert face.landmark_error_mm == pytest.approx(error.mean())


def test_open_mouth_is_interpolated_not_pulled_to_the_rim(resampler, reference):
    scan = synthetic_scan(reference, 9, open_mouth=True)
    closed = resampler.register(synthetic_scan(reference, 9))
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


def test_pickles_and_registers_identically(resampler, reference):
    clone = pickle.loads(pickle.dumps(resampler))
    scan = synthetic_scan(reference, 10)
    np.testing.assert_array_equal(clone.register(scan).vertices, resampler.register(scan).vertices)


def test_bad_input_is_refused(reference):
    with pytest.raises(RuntimeError, match="prepare"):
        PatchResampler().register(synthetic_scan(reference, 1, n_points=300))
    with pytest.raises(ValueError, match="spacing"):
        PatchResampler(spacing=-1)
    with pytest.raises(ValueError, match="at least one scan"):
        PatchResampler().prepare([])
    with pytest.raises(ValueError, match="68 finite"):
        PatchResampler(reference=np.zeros((68, 2)))


def test_layout_is_built_by_prepare_from_the_scans_landmarks(reference):
    fresh = PatchResampler(spacing=6.0, levels=0)
    # before prepare: no layout, a clear error; still picklable and describable
    with pytest.raises(RuntimeError, match="prepare"):
        fresh.layout
    with pytest.raises(RuntimeError, match="prepare"):
        fresh.n_vertices
    assert fresh.parameters()["patches"] is None
    fresh = pickle.loads(pickle.dumps(fresh))
    # prepare without a given reference: the reference face of the prepare scans' own landmarks
    scans = [synthetic_scan(reference, 11, n_points=3000),
             synthetic_scan(reference, 12, n_points=3000, rigid=_rigid())]
    fresh.prepare(scans)
    np.testing.assert_allclose(fresh.reference_, reference_landmarks([s.landmarks for s in scans]))
    assert fresh.n_vertices > 500 and fresh.parameters()["patches"] == len(fresh.layout.quads)
    clone = pickle.loads(pickle.dumps(fresh))
    np.testing.assert_array_equal(clone.triangles, fresh.triangles)
    # use_reference_landmarks: the layout follows the given faces, not the prepare scans
    given = PatchResampler(spacing=6.0, levels=0)
    given.use_reference_landmarks(np.stack([reference, reference]))
    given.prepare(scans)
    np.testing.assert_allclose(given.reference_, reference, atol=1e-6)


@pytest.mark.slow
def test_real_scan_registers(shared):
    from engine.io import load_scan

    paths = list_scans(shared / "data" / "scans")
    r = PatchResampler(prepare_scans=2)
    r.use_reference_landmark_files([p.with_suffix(".lmk.txt") for p in paths])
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


def test_derived_node_heights_are_measured_on_the_scans(reference):
    from engine.registration.resample._layout import _DERIVED_MID, _DERIVED_RIGHT, derived_node_heights

    flat = synthetic_scan(reference, 13, n_points=4000)
    moved = synthetic_scan(reference, 14, n_points=4000, rigid=_rigid())
    # in the frame of the (unmoved) synthetic landmarks the surface is the height field: the moved scan
    # is put back by its landmarks, and the node and its mirror image have the same height
    heights = derived_node_heights([flat, moved], flat.landmarks)
    points = _DERIVED_RIGHT | _DERIVED_MID
    assert set(heights) == set(points)
    expected = np.array([height(*points[n]) for n in heights])
    np.testing.assert_allclose(list(heights.values()), expected, atol=0.3)
    small = Scan(name="patch", vertices=flat.vertices[:50], faces=np.array([[0, 1, 2]]),
                 colours=flat.colours[:50], landmarks=flat.landmarks)
    with pytest.raises(ValueError, match="do not reach"):
        derived_node_heights([small], flat.landmarks)

"""The benchmark's scan-to-mesh error (engine.metrics)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from engine.metrics import SurfaceQuery, closest_points_on_triangles, scan_to_mesh_error, umeyama


@pytest.fixture(scope="module")
def face(tiny_model):
    """The synthetic model's mean face and a second face in another topology (subdivided)."""
    vertices = tiny_model.shape_mean.astype(np.float64)
    return vertices, tiny_model.triangles.astype(np.int64), tiny_model.landmarks


def _vertex_normals(vertices, triangles):
    return trimesh.Trimesh(vertices, triangles, process=False).vertex_normals


def test_umeyama_recovers_similarity():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(50, 3))
    rot = Rotation.from_euler("xyz", [20, -35, 50], degrees=True).as_matrix()
    dst = 1.7 * src @ rot.T + [3.0, -2.0, 5.0]
    s, r, t = umeyama(src, dst)
    assert s == pytest.approx(1.7)
    np.testing.assert_allclose(r, rot, atol=1e-10)
    np.testing.assert_allclose(t, [3.0, -2.0, 5.0], atol=1e-10)
    s, r, _ = umeyama(src, src @ rot.T, scaling=False)
    assert s == 1.0


def test_surface_query_matches_trimesh(face):
    vertices, triangles, _ = face
    rng = np.random.default_rng(1)
    points = vertices[rng.choice(len(vertices), 500)] + rng.normal(0, 2.0, (500, 3))
    closest, dist, tri, bary = SurfaceQuery(vertices, triangles).query(points)
    mesh = trimesh.Trimesh(vertices, triangles, process=False)
    _, ref, _ = trimesh.proximity.closest_point(mesh, points)
    np.testing.assert_allclose(dist, ref, atol=1e-6)
    # barycentric coordinates reproduce the closest point on the reported triangle
    rebuilt = np.einsum("mk,mki->mi", bary, vertices[triangles[tri]])
    np.testing.assert_allclose(rebuilt, closest, atol=1e-9)


def test_point_triangle_regions():
    a, b, c = np.array([0.0, 0, 0]), np.array([1.0, 0, 0]), np.array([0.0, 1, 0])
    pts = np.array([[0.2, 0.2, 1.0], [-1, -1, 0], [2, 0, 0], [1, 1, 0], [0.5, -1, 0]])
    cp, _ = closest_points_on_triangles(pts, a, b, c)
    np.testing.assert_allclose(cp, [[0.2, 0.2, 0], [0, 0, 0], [1, 0, 0], [0.5, 0.5, 0], [0.5, 0, 0]])


def test_identical_meshes_have_zero_error(face):
    vertices, triangles, landmarks = face
    res = scan_to_mesh_error(vertices, triangles, landmarks, vertices, vertices[landmarks])
    assert res.mean < 1e-6 and res.p90 < 1e-6
    assert res.scale == pytest.approx(1.0)


def test_known_similarity_is_undone(face):
    vertices, triangles, landmarks = face
    rot = Rotation.from_euler("xyz", [15, 40, -10], degrees=True).as_matrix()
    moved = 0.8 * vertices @ rot.T + [10.0, -5.0, 30.0]
    # reconstruction in its own frame, ground truth moved: the metric must find the transform
    res = scan_to_mesh_error(vertices, triangles, landmarks, moved, moved[landmarks])
    assert res.mean < 1e-6
    assert res.scale == pytest.approx(0.8, rel=1e-6)
    np.testing.assert_allclose(res.rotation, rot, atol=1e-6)
    np.testing.assert_allclose(res.transform(vertices), moved, atol=1e-5)


def test_icp_fixes_bad_landmarks(face):
    vertices, triangles, landmarks = face
    rng = np.random.default_rng(2)
    noisy = vertices[landmarks] + rng.normal(0, 2.0, (68, 3))
    no_icp = scan_to_mesh_error(vertices, triangles, landmarks, vertices, noisy, icp_iterations=0)
    icp = scan_to_mesh_error(vertices, triangles, landmarks, vertices, noisy, icp_iterations=30)
    assert no_icp.mean > 0.2
    assert icp.mean < 0.15 * no_icp.mean


def test_normal_offset_gives_that_error(face):
    vertices, triangles, landmarks = face
    normals = _vertex_normals(vertices, triangles)
    offset = 0.5
    # (a) the whole surface offset, the alignment pinned by the unmoved landmarks (no ICP): every
    # interior gt vertex is `offset` from the surface
    gt = vertices + offset * normals
    res = scan_to_mesh_error(vertices, triangles, landmarks, gt, vertices[landmarks], icp_iterations=0)
    assert res.median == pytest.approx(offset, rel=0.02)
    # (b) a bump on 3 % of the surface with ICP: the trimmed ICP ignores it and the bump
    # vertices measure `offset` while the rest measure ~0
    centre = vertices[np.argmax(vertices[:, 2])] * [1, 1, 0] + [30.0, 0.0, 0.0]
    radius = np.sort(np.linalg.norm((vertices - centre)[:, :2], axis=1))[int(0.03 * len(vertices))]
    bump = np.linalg.norm((vertices - centre)[:, :2], axis=1) < radius
    gt = vertices + offset * normals * bump[:, None]
    res = scan_to_mesh_error(vertices, triangles, landmarks, gt, gt[landmarks])
    inner = bump & (np.linalg.norm((vertices - centre)[:, :2], axis=1) < 0.6 * radius)
    np.testing.assert_allclose(res.distances[inner], offset, rtol=0.05)
    assert np.median(res.distances[~bump]) < 0.01
    assert res.scale == pytest.approx(1.0, abs=1e-3)


def test_bad_input_is_refused(face):
    vertices, triangles, landmarks = face
    with pytest.raises(ValueError, match="landmarks"):
        scan_to_mesh_error(vertices, triangles, landmarks[:10], vertices, vertices[landmarks])
    with pytest.raises(ValueError, match="NaN"):
        bad = vertices.copy()
        bad[0] = np.nan
        scan_to_mesh_error(vertices, triangles, landmarks, bad, vertices[landmarks])

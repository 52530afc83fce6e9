"""Camera, Phong shading and the z-buffer rasteriser."""

from __future__ import annotations

import numpy as np
import pytest

from engine.render import Camera, Light, project, rasterise, render, shade, vertex_normals


def frontal_camera(size=128, distance=600.0, focal=400.0):
    # object y up / z towards the viewer → camera y down / z forward
    return Camera(np.diag([1.0, -1.0, -1.0]), [0, 0, distance], focal, size / 2, size / 2, size, size)


def test_project_matches_intrinsics():
    cam = Camera(np.eye(3), [1.0, 2.0, 100.0], 500.0, 64.0, 48.0, 128, 96)
    pts = np.array([[0.0, 0.0, 0.0], [10.0, -5.0, 20.0]])
    uv = project(pts, cam)
    xc = pts + cam.t
    expected = cam.K @ xc.T
    np.testing.assert_allclose(uv, (expected[:2] / expected[2]).T)
    # batched form
    batch = np.stack([pts, pts + 1])
    assert project(batch, cam).shape == (2, 2, 2)
    assert np.isnan(project(np.array([[0.0, 0.0, -200.0]]), cam)).all()


def test_zbuffer_keeps_nearest_and_culls_back_faces():
    cam = frontal_camera()
    # two CCW (seen from +z) squares; the nearer one (z = 50) covers the centre of the far one
    def square(z, half):
        v = np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]])
        return v, np.array([[0, 1, 2], [0, 2, 3]])
    v1, t1 = square(0.0, 60.0)
    v2, t2 = square(50.0, 20.0)
    verts = np.concatenate([v1, v2])
    tris = np.concatenate([t1, t2 + 4])
    cols = np.concatenate([np.tile([1.0, 0, 0], (4, 1)), np.tile([0, 0, 1.0], (4, 1))])
    r = render(verts, cols, tris, cam)
    c = cam.width // 2
    assert r.mask[c, c] and r.triangle_ids[c, c] >= 2          # the near square wins
    np.testing.assert_allclose(r.image[c, c], [0, 0, 1], atol=1e-6)
    assert r.depth[c, c] == pytest.approx(550.0, rel=1e-6)
    assert r.triangle_ids[c, c - 30] in (0, 1)              # far square around it
    # flipped winding = facing away: culled, nothing drawn
    r_back = render(verts, cols, tris[:, ::-1], cam)
    assert not r_back.mask.any()
    r_both = render(verts, cols, tris[:, ::-1], cam, cull_back=False)
    assert r_both.mask.sum() == r.mask.sum()


def test_lambert_shading_and_colour_transform():
    n = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    albedo = np.full((2, 3), 0.5)
    light = Light(direction=[0, 0, -1], ambient=0.2, diffuse=0.6)
    out = shade(albedo, n, n * 0 + [0, 0, -1], light)
    np.testing.assert_allclose(out[0], 0.5 * 0.8)
    np.testing.assert_allclose(out[1], 0.5 * 0.2)           # perpendicular: ambient only
    grey = shade(np.array([[1.0, 0.0, 0.0]]), n[:1], n[:1], Light(ambient=1, diffuse=0, contrast=0.0))
    np.testing.assert_allclose(grey[0], 0.3)                 # luminance of pure red


def test_vertex_normals_of_tiny_model_face_the_viewer(tiny_model):
    vn = vertex_normals(tiny_model.shape_mean, tiny_model.triangles)
    assert np.median(vn[:, 2]) > 0.7


def test_render_reproduces_benchmark_photo(shared):
    """The benchmark's true image-formation model: rendering its GT mesh reproduces the photo."""
    from engine.io import load_image, load_scan

    d = shared / "data" / "benchmark" / "dev"
    scan = load_scan(d / "face_00_gt.ply")
    for view in ("frontal", "turned"):
        cam_file = d / f"face_00_{view}.camera.json"
        photo = load_image(d / f"face_00_{view}.jpg")
        cam = Camera.from_benchmark_json(cam_file, photo.shape[1], photo.shape[0])
        r = render(scan.vertices, scan.colours, scan.faces, cam, Light.from_benchmark_json(cam_file),
                   background=photo)
        diff = r.image[r.mask] - photo[r.mask] / 255.0
        assert r.mask.sum() > 20000
        assert np.sqrt(np.mean(diff ** 2)) < 0.045      # sensor noise + JPEG only
        assert np.abs(diff.mean(0)).max() < 0.01


def test_rasterise_empty_and_offscreen():
    uv = np.array([[-50.0, -50], [-40, -50], [-40, -40]])
    r = rasterise(uv, np.ones(3), np.array([[0, 2, 1]]), 16, 16, cull_back=False)
    assert not r.mask.any() and np.isinf(r.depth).all()

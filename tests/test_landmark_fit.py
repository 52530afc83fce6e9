"""The landmark term and the MAP start from landmarks (``engine.pose``): the Student-t term and the focal
prior, the jaw contour, the MAP pose and focal, the compiled pose step, the focal search."""

from __future__ import annotations

import numpy as np
import pytest

from engine.landmarks import LandmarkNoise
from engine.objective import Objective, ParameterLayout
from engine.pose import ContourRows, fit_landmarks, focal_prior
from engine.render import Camera

from conftest import photo_of


def _yaw_camera(yaw_deg: float, dist: float = 700.0, focal: float = 1400.0, size: int = 256) -> Camera:
    a = np.deg2rad(yaw_deg)
    ry = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    return Camera(np.diag([1.0, -1, -1]) @ ry, [0, 0, dist], focal, size / 2, size / 2, size, size)


@pytest.fixture(scope="module")
def scene(tiny_model):
    """A photo of a known face, the true parameters, and its exact 2D landmarks."""
    m = tiny_model
    result, cam, light, a, b, _ = photo_of(m, 7, 0.5, _yaw_camera(15.0, dist=900.0, focal=1200.0))
    img = result.to_uint8()
    lay = ParameterLayout(m.n_shape, m.n_colour)
    lay.x_init = x = lay.vector(a, b, light)
    return m, img, lay, cam, x, cam.project(m.landmark_positions(a)), a


def test_student_t_landmark_term_and_focal_prior_gradient(scene, landmark_paths_agree):
    """The robust landmark likelihood and the focal prior: analytic gradient = finite differences;
    the kernel's landmark term is the same Student-t as the numpy path."""
    m, img, lay, cam, x, lm, _ = scene
    noisy = lm + np.random.default_rng(2).normal(0, 3.0, lm.shape)
    noisy[5] += [40.0, -25.0]                                     # an outlier
    sigma = LandmarkNoise.detected().sigma_px(noisy)
    obj = Objective(m, img, lay, cam, noisy, n_points=300, rng=0, landmark_weight=1e-3,
                    landmark_sigma=sigma, landmark_nu=2.0, focal_prior=(np.log(1000.0), 0.5, 1e-3))
    xp = x + np.random.default_rng(3).normal(0, 0.002, x.shape) * (lay.upper - lay.lower)
    landmark_paths_agree(obj, xp, x, lay)


def test_student_t_bounds_an_outlier(scene):
    """One landmark 50 σ off costs a Gaussian 2500× what it costs the Student-t's logarithm."""
    m, img, lay, cam, x, lm, _ = scene
    sigma = np.full(68, 2.0)
    off = lm.copy()
    off[30] += [100.0, 0.0]
    t = Objective(m, img, lay, cam, off, n_points=50, rng=0, landmark_sigma=sigma, landmark_nu=2.0)
    g = Objective(m, img, lay, cam, off, n_points=50, rng=0, landmark_sigma=sigma, landmark_nu=None)
    et = t.energy_full(x[None], parts=True)[1]["landmarks"][0]
    eg = g.energy_full(x[None], parts=True)[1]["landmarks"][0]
    assert eg == pytest.approx(0.5 * 50 ** 2, rel=1e-3)
    assert et == pytest.approx(2.0 * np.log1p(50 ** 2 / 2.0), rel=1e-3)


def test_normals_follow_the_shape(scene):
    """The linearised sample normals match the true normals of a nearby shape (shading depends on α)."""
    from engine.render import vertex_normals

    m, img, lay, cam, x, lm, a = scene
    obj = Objective(m, img, lay, cam, None, n_points=500, rng=1)
    da = np.random.default_rng(4).normal(0, 0.05, m.n_shape)
    nb = obj.n_ref + np.tensordot(da, obj.n_basis, 1)
    nb /= np.linalg.norm(nb, axis=0)
    vn = vertex_normals(m.shape(a + da).astype(np.float64), m.triangles)
    true = np.einsum("kj,kjc->ck", obj.bary, vn[obj.corners])
    true /= np.linalg.norm(true, axis=0)
    frozen = np.degrees(np.arccos(np.clip(np.sum(obj.n_ref * true, 0), -1, 1)))
    linear = np.degrees(np.arccos(np.clip(np.sum(nb * true, 0), -1, 1)))
    assert np.median(frozen) > 0.3                      # the shape change does turn the normals
    assert np.median(linear) < 0.5 * np.median(frozen)


def test_contour_rows_pick_the_silhouette(tiny_model):
    """At a known yaw the far side's jaw points move to the silhouette: the outermost projection."""
    m = tiny_model
    rows = ContourRows.from_model(m)
    shape = m.shape_mean.astype(np.float64)
    frontal = rows.select(shape, _yaw_camera(0.0))
    turned = _yaw_camera(35.0)                          # the subject's left (x > 0) turns away
    ids = rows.select(shape, turned)
    from engine.render import vertex_normals
    normals = vertex_normals(shape, m.triangles)
    lm_x = shape[m.landmarks[:17], 0]
    far = np.argsort(-lm_x)[:3]                           # the three cheek points furthest on the x > 0 side
    for j in far:
        row = rows.rows[j]
        assert ids[j] in row
        # a silhouette point: the view ray grazes the surface there (normal ⟂ ray)
        n = turned.R @ normals[ids[j]]
        ray = turned.to_camera(shape[ids[j]][None])[0]
        assert abs(n @ ray) / np.linalg.norm(ray) < 0.35
        # and it lies in front of the frontal choice: the silhouette moved towards the camera
        assert shape[ids[j], 2] > shape[frontal[j], 2]
    # the near side barely moves: its outline is the face's edge either way
    near = np.argsort(lm_x)[:3]
    assert np.all(np.abs(shape[ids[near], 2] - shape[frontal[near], 2]) <= np.abs(shape[ids[far], 2] - shape[frontal[far], 2]))


def test_map_landmark_fit_recovers_the_camera(scene):
    """From exact landmarks the MAP fit finds the pose and a focal near the truth under the prior."""
    m, img, lay, cam, x, lm, a = scene
    sigma = LandmarkNoise(np.full(68, 0.005), 2.0).sigma_px(lm)       # an annotation trusted to 0.5 %
    est = fit_landmarks(lm, m, img.shape[:2], sigma_px=sigma, nu=2.0, prior=focal_prior(img.shape[:2]),
                        n_shape=m.n_shape)
    resid = np.linalg.norm(est.camera.project(m.landmark_positions(est.alpha)) - lm, axis=1)
    assert np.median(resid) < 1.0
    assert abs(np.log(est.camera.focal / cam.focal)) < np.log(1.6)
    # with the focal known, the rotation is recovered closely
    known = fit_landmarks(lm, m, img.shape[:2], sigma_px=sigma, nu=2.0, focal=cam.focal, n_shape=m.n_shape)
    angle = np.degrees(np.arccos(np.clip((np.trace(known.camera.R.T @ cam.R) - 1) / 2, -1, 1)))
    assert angle < 2.0


@pytest.mark.parametrize("nu", [2.0, 0.0])
def test_compiled_pose_step_is_the_numpy_loop(nu, monkeypatch):
    """The compiled robust LM pose step (engine/pose/_refine_kernel.py) takes the numpy loop's steps:
    the same pose from a perturbed start, outliers and left-out landmarks included."""
    import cv2

    pytest.importorskip("numba")
    from engine.pose import _landmark_fit, _refine_kernel

    rng = np.random.default_rng(3)
    for _ in range(20):
        pts = rng.standard_normal((68, 3)) * 40
        R = cv2.Rodrigues(rng.standard_normal(3))[0]
        truth = Camera(R, [5.0, -3.0, 600.0], 1500.0, 256, 256, 512, 512)
        lm = truth.project(pts) + rng.standard_normal((68, 2)) * 3
        lm[rng.integers(0, 68, 5)] += 40                                  # gross outliers
        start = Camera(cv2.Rodrigues(0.15 * rng.standard_normal(3))[0] @ R, truth.t + rng.standard_normal(3) * 10,
                       1500.0, 256, 256, 512, 512)
        inv_s2 = np.full(68, 1 / 9.0)
        inv_s2[:3] = 0.0                                                  # left out
        compiled = _landmark_fit._refine_pose(start, pts, lm, inv_s2, nu)
        with monkeypatch.context() as mp:
            mp.setattr(_refine_kernel, "HAVE_NUMBA", False)
            assert _refine_kernel.refine_pose(start.R, start.t, 1500.0, 256, 256, pts, lm, inv_s2, nu, 8) is None
            loop = _landmark_fit._refine_pose(start, pts, lm, inv_s2, nu)
        np.testing.assert_allclose(compiled.R, loop.R, atol=1e-8)
        np.testing.assert_allclose(compiled.t, loop.t, rtol=1e-8, atol=1e-6)
        assert np.abs(compiled.R - R).max() < 0.05                        # and it converged


def test_focal_search_steps_over_focals_without_a_pose():
    """A focal whose pose solve fails (the mirrored solution behind the camera) is ruled out, not the
    whole search; only when every focal fails is its error raised."""
    from engine.pose._pnp import _focal_search

    def make(f):
        if f < 900:
            raise ValueError("pose estimate puts the face behind the camera; check the landmark order")
        return (np.log(f) - np.log(1500.0)) ** 2, f
    err, f = _focal_search(make, 512, 512)
    assert f == pytest.approx(1500.0, rel=0.02) and err < 1e-3

    def never(f):
        raise ValueError("pose estimate puts the face behind the camera; check the landmark order")
    with pytest.raises(ValueError, match="behind the camera"):
        _focal_search(never, 512, 512)

"""The terms that make a fit of a real photo sound: landmark noise model, contour, focal, normals."""

from __future__ import annotations

import io

import numpy as np
import pytest

from engine.landmarks import GROUPS, LandmarkNoise, face_size, fit_student_t
from engine.objective import Objective, ParameterLayout
from engine.pose._contour import ContourRows
from engine.pose import fit_landmarks, focal_prior
from engine.render import Camera, Light, render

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


def test_student_t_fit_recovers_scale_and_tail():
    rng = np.random.default_rng(0)
    n, nu, s = 20000, 3.0, 0.02
    g = rng.normal(0, s, (n, 2))
    w = rng.chisquare(nu, n) / nu
    errors = g / np.sqrt(w)[:, None]                   # a 2D Student-t sample
    s_hat, nu_hat = fit_student_t(errors)
    assert s_hat == pytest.approx(s, rel=0.05)
    assert nu_hat == pytest.approx(nu, rel=0.2)


def test_noise_model_scales_with_the_face():
    lm = np.zeros((68, 2))
    lm[36], lm[45] = [100, 200], [190, 200]
    small = LandmarkNoise.detected().sigma_px(lm)
    lm2 = lm * 2
    assert face_size(lm2) == pytest.approx(180.0)
    np.testing.assert_allclose(LandmarkNoise.detected().sigma_px(lm2), 2 * small)
    assert set(GROUPS) == {"jaw", "brows", "nose", "eyes", "mouth"}
    assert (LandmarkNoise.given().scale < LandmarkNoise.detected().scale).all()


def _jpeg_with_exif(tags: dict, size=(120, 80)) -> bytes:
    from PIL import Image

    img = Image.new("RGB", size, (120, 90, 60))
    exif = Image.Exif()
    ifd = exif.get_ifd(0x8769)
    ifd.update(tags)
    buf = io.BytesIO()
    img.save(buf, "JPEG", exif=exif)
    return buf.getvalue()


def test_exif_focal_from_35mm_equivalent():
    from engine.io._exif import FULL_FRAME_DIAGONAL_MM, read_exif_focal

    data = _jpeg_with_exif({0xA405: 28})
    got = read_exif_focal(data, (80, 120))
    assert got is not None and got.source == "exif:FocalLengthIn35mmFilm"
    assert got.focal_px == pytest.approx(28 * np.hypot(120, 80) / FULL_FRAME_DIAGONAL_MM)


def test_exif_focal_from_focal_plane_resolution():
    from engine.io._exif import read_exif_focal

    # 4.25 mm lens, 1000 px per cm on the sensor, sensor 4000 px wide; the file is 120 px wide
    data = _jpeg_with_exif({0x920A: 4.25, 0xA20E: 1000.0, 0xA210: 3, 0xA002: 4000, 0xA003: 3000})
    got = read_exif_focal(data, (80, 120))
    assert got is not None and got.source == "exif:FocalLength"
    assert got.focal_px == pytest.approx(4.25 * 100.0 * 120 / 4000)


def test_exif_absent_or_not_a_jpeg():
    from engine.io._exif import read_exif_focal

    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGB", (32, 32)).save(buf, "JPEG")
    assert read_exif_focal(buf.getvalue(), (32, 32)) is None
    assert read_exif_focal(b"\x89PNG\r\n\x1a\n" + b"\0" * 40, (32, 32)) is None
    assert read_exif_focal(b"\xff\xd8\xff\xe1\x00\x10Exif\x00\x00MM\x00*", (32, 32)) is None


def _front_render(m, seed: int, scale: float):
    """A frontal render of a random face at ``scale`` σ, its camera and the plain light used (no specular)."""
    rng = np.random.default_rng(seed)
    a, b = m.sample(rng)
    cam = Camera(np.diag([1.0, -1, -1]), [0, 0, 900], 1200, 128, 128, 256, 256)
    light = Light(direction=[0.0, 0.0, -1.0], ambient=[0.6, 0.6, 0.6], diffuse=[0.3, 0.3, 0.3])
    clean = render(m.shape(scale * a), np.clip(m.colour(scale * b), 0, 1), m.triangles, cam, light,
                   background=np.array([0.2, 0.3, 0.4])).image.astype(np.float32)
    return clean, cam, light, scale * a, scale * b, rng


@pytest.mark.parametrize("blur", [0.0, 3.0])
def test_photo_noise_estimate_matches_the_noise_put_in(tiny_model, blur):
    """White noise counts one observation per pixel; noise blurred by a Gaussian of σ_b px is
    correlated over 4π σ_b² px, so N_eff = area / (4π σ_b²)."""
    import cv2

    m = tiny_model
    clean, cam, light, a, b, rng = _front_render(m, 11, 0.3)
    noise = rng.normal(0, 1, clean.shape).astype(np.float32)
    if blur:
        noise = cv2.GaussianBlur(noise, (0, 0), blur)
    noise *= 0.05 / noise.std()
    lay = ParameterLayout(m.n_shape, m.n_colour)
    lay.x_init = x = lay.vector(a, b, light)     # the light's specular is 0
    obj = Objective(m, clean + noise, lay, cam, None, n_points=4000, rng=0)
    est = obj.residual_noise(x)
    assert np.sqrt(est["sigma2"]) == pytest.approx(0.05, rel=0.15)
    expected = est["area_px"] / (4 * np.pi * blur ** 2) if blur else est["area_px"]
    assert est["n_eff"] == pytest.approx(expected, rel=0.5)


def test_photo_noise_is_re_estimated_at_the_fit(tiny_model):
    """The start's residuals hold the start's misfit: re-measured at the true parameters the noise
    (and so λ) drops to the noise put in, and every other term is rescaled by the same factor."""
    from engine.fitting._noise import photo_noise, update_photo_noise

    m = tiny_model
    clean, cam, light, a, b, rng = _front_render(m, 5, 0.5)
    img = clean + rng.normal(0, 0.02, clean.shape).astype(np.float32)
    lay = ParameterLayout(m.n_shape, m.n_colour)
    truth = lay.vector(a, b, light)
    lay.x_init = start = lay.vector(0 * a, 0 * b, light)       # the mean face and mean colour
    obj = Objective(m, img, lay, cam, np.zeros((len(m.landmarks), 2)), n_points=4000, rng=0,
                    shape_prior=5e-5, colour_prior=5e-5, landmark_sigma=5.0)
    noise = photo_noise(obj, start, 1e-4, 0.0, photo_only=False)
    prior0, lm0 = obj.shape_prior.copy(), obj.landmark_weight
    assert noise.measured and noise.lam == noise.start.lam
    update_photo_noise(obj, truth, noise)
    # the photo is sampled bilinearly between pixels: white noise of variance s² reads as
    # s² ((1-f)² + f²)((1-g)² + g²) at sub-pixel offsets (f, g), between s²/4 and s² (+ 8-bit steps)
    assert 0.25 * 0.02 ** 2 < noise.current.sigma2 < 1.1 * 0.02 ** 2
    assert noise.lam < 0.8 * noise.start.lam
    factor = noise.lam / noise.start.lam
    assert np.allclose(obj.shape_prior, prior0 * factor)
    assert obj.landmark_weight == pytest.approx(lm0 * factor)
    assert len(noise.updates) == 1
    assert noise.to_dict()["lambda"] == noise.lam and len(noise.to_dict()["updates"]) == 1
    alone = photo_noise(obj, start, 1e-4, 0.0, photo_only=True)
    before = obj.shape_prior.copy()
    update_photo_noise(obj, truth, alone)                       # photo only: the prior's unit stays
    assert np.array_equal(obj.shape_prior, before) and alone.lam == 1e-4 and not alone.updates


@pytest.mark.parametrize("shared", [False, True])
def test_photo_noise_counts_correlated_channels_once(tiny_model, shared):
    """Noise independent per channel is three observations per point; the same noise in all three
    channels (a shading misfit moves them together) is one, and λ is three times larger."""
    from engine.fitting._noise import measure

    m = tiny_model
    clean, cam, light, a, b, rng = _front_render(m, 3, 0.3)
    noise = rng.normal(0, 0.03, clean.shape[:2] + ((1,) if shared else (3,))).astype(np.float32)
    lay = ParameterLayout(m.n_shape, m.n_colour)
    lay.x_init = x = lay.vector(a, b, light)
    obj = Objective(m, clean + noise, lay, cam, None, n_points=4000, rng=0)
    est = measure(obj, x, 0.0)
    assert est.channels == pytest.approx(1.0 if shared else 3.0, rel=0.1)
    # the correlation-area value, kept beside the score estimator's
    assert est.lambda_correlation == pytest.approx(2 * est.sigma2 / (est.n_eff * est.channels / 3), rel=1e-9)
    assert est.estimator == "score" and est.lam != est.lambda_correlation


def test_block_scale_is_the_likelihoods_own_noise_scale():
    """The information equality's λ = tr B / tr H: for residuals independent per point it is 2σ²/K,
    the exact Gaussian likelihood of the K points; when points come in clusters of m sharing one
    residual (and one Jacobian), they carry the evidence of one point each and λ is m times that."""
    from engine.objective import block_scale

    g = np.random.default_rng(4)
    K, n, sigma = 6000, 5, 0.04
    u, v = g.uniform(0, 300, K), g.uniform(0, 300, K)
    J = g.normal(0, 1, (3, K, n))
    r = g.normal(0, sigma, (3, K))
    white = block_scale(u, v, r, J, K, 12.0)
    assert white["blocks"] > 500
    assert white["lambda"] == pytest.approx(2 * sigma ** 2 / K, rel=0.1)
    m = 4                                       # clusters of m points at one place, one residual each
    c = np.repeat(np.arange(K // m), m)
    cu, cv = u[::m][c], v[::m][c]
    clustered = block_scale(cu, cv, r[:, ::m][:, c], J[:, ::m][:, c], K, 12.0)
    assert clustered["lambda"] == pytest.approx(m * 2 * sigma ** 2 / K, rel=0.15)
    assert block_scale(u[:5], v[:5], r[:, :5], J[:, :5], K, 12.0)["lambda"] is None     # too few blocks


def test_score_noise_follows_the_noise_variance(tiny_model):
    """On a render at its true parameters: twice the noise, four times the λ (the residual is the
    noise; the photo's own gradient in the Jacobian keeps λ a constant factor above 2σ²/K)."""
    from engine.objective import score_noise

    m = tiny_model
    clean, cam, light, a, b, rng = _front_render(m, 11, 0.3)
    lay = ParameterLayout(m.n_shape, m.n_colour)
    lay.x_init = x = lay.vector(a, b, light)
    noise = np.random.default_rng(1).normal(0, 1, clean.shape).astype(np.float32)
    lam = {}
    for sigma in (0.05, 0.1):
        obj = Objective(m, clean + sigma * noise, lay, cam, None, n_points=1500, rng=0)
        lam[sigma] = score_noise(obj, x, obj.residual_noise(x)["length_px"])["lambda"]
    assert 2.5 < lam[0.1] / lam[0.05] < 6.0, lam


def test_score_noise_needs_blocks_and_a_shape(tiny_model):
    """Too few blocks (a face a few correlation lengths wide) or no shape coefficient: no value, and
    the photo noise keeps the correlation-area estimate."""
    from engine.fitting._noise import measure
    from engine.objective import score_noise

    m = tiny_model
    clean, cam, light, a, b, rng = _front_render(m, 2, 0.3)
    img = clean + rng.normal(0, 0.03, clean.shape).astype(np.float32)
    lay = ParameterLayout(m.n_shape, m.n_colour)
    lay.x_init = x = lay.vector(a, b, light)
    obj = Objective(m, img, lay, cam, None, n_points=800, rng=0)
    assert score_noise(obj, x, 200.0)["lambda"] is None                       # one or two blocks
    assert score_noise(obj, x, 3.0, columns=np.zeros(0, np.int64))["lambda"] is None
    est = measure(obj, x, 0.0)
    assert est.estimator == "score" and est.lam != est.lambda_correlation

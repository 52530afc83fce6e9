"""Several photos of one person, one fit (issue 8): engine.fit([...]) on renders of the tiny model."""

from __future__ import annotations

import json

import numpy as np
import pytest

from engine.fitting import FitError, fit
from engine.fitting._multi import odd_photo
from engine.render import Camera, Light, render

FAST = {"population": 30, "generations": 60, "n_points": 1000}


def _rotation(rx, ry, rz):
    from engine.objective import euler_matrices
    return euler_matrices(np.array([rx, ry, rz])) @ np.diag([1.0, -1.0, -1.0])


@pytest.fixture(scope="module")
def face(tiny_model):
    m = tiny_model
    a, b = m.sample(np.random.default_rng(7))
    return 0.8 * a, 0.6 * b


def _shot(model, face, yaw, seed, size=256):
    a, b = face
    s = size / 256
    cam = Camera(_rotation(0.05, yaw, 0.03), [8.0, -4.0, 950.0], 1300.0 * s, (size - 1) / 2, (size - 1) / 2, size, size)
    light = Light(direction=[0.3, -0.2, -0.93], ambient=[0.5, 0.5, 0.45], diffuse=[0.5, 0.45, 0.45])
    bg = (np.random.default_rng(seed).random((size, size, 3)) * 0.5 + 0.2).astype(np.float32)
    img = render(model.shape(a), np.clip(model.colour(b), 0, 1), model.triangles, cam, light, background=bg).to_uint8()
    return img, cam.project(model.landmark_positions(a))


def _rms(model, vertices, alpha):
    return float(np.sqrt(np.mean(np.sum((vertices - model.shape(alpha)) ** 2, 1))))


def test_two_renders_recover_the_face_better_than_either_alone(tiny_model, face):
    m, (a, _) = tiny_model, face
    (i1, l1), (i2, l2) = _shot(m, face, 0.35, 1), _shot(m, face, -0.35, 2)
    # enough generations for the joint genome (40 shared + 2 x 24); at this budget one seed's GA
    # luck still moves a single-photo fit by more than the second photo helps (0.52-0.93 of the
    # mean face's error over seeds 0-5), so six seeds are averaged
    opts = {**FAST, "generations": 120}
    seeds = range(6)
    alone = [np.mean([_rms(m, fit(i, m, landmarks=lm, options=opts, rng=r).vertices, a) for r in seeds])
             for i, lm in ((i1, l1), (i2, l2))]
    fits = [fit([i1, i2], m, landmarks=[l1, l2], options=opts, rng=r) for r in seeds]
    err = np.mean([_rms(m, m.shape(f.alpha), a) for f in fits])
    assert err < min(alone), (err, alone)
    both = fits[0]
    assert len(both.photos) == 2 and both.warnings == []
    # every single-photo field is the first photo's; each photo has its own camera
    assert np.allclose(both.camera.R, both.photos[0].result.camera.R)
    assert not np.allclose(both.photos[0].result.camera.R, both.photos[1].result.camera.R, atol=1e-2)
    for pf, lm in zip(both.photos, (l1, l2)):
        assert np.mean(pf.result.landmark_residuals_px) < 2.0
        assert np.allclose(pf.result.landmarks2d_input, lm)


def test_sgd_runs_on_several_photos(tiny_model, face):
    m, (a, _) = tiny_model, face
    (i1, l1), (i2, l2) = _shot(m, face, 0.35, 1), _shot(m, face, -0.35, 2)
    res = fit([i1, i2], m, method="sgd", landmarks=[l1, l2], options={"iterations": 200, "n_points": 1000}, rng=0)
    assert _rms(m, m.shape(res.alpha), a) < 0.5 * _rms(m, m.shape_mean, a)


def test_a_big_photo_does_not_outweigh_a_small_one(tiny_model, face):
    """Each photo's energy is normalised: the same view at 2x the resolution costs about the same."""
    from engine.fitting import FitOptions
    from engine.fitting._pipeline import build_objective, find_landmarks, initial_pose
    from engine.fitting._multi import _PhotoStreams

    m, opts = tiny_model, FitOptions(n_points=3000)
    energies = []
    for size in (256, 512):
        img, lm = _shot(m, face, 0.2, 1, size)
        marks = find_landmarks(lm, img, opts)
        start = initial_pose(img, m, marks, opts, _PhotoStreams(np.random.default_rng(0)))
        obj = build_objective(m, img, marks, start, opts, np.random.default_rng(0))
        _, parts = obj.energy_full(obj.layout.x_init[None], parts=True)
        energies.append((float(parts["colour"][0]), float(parts["landmarks"][0])))
    (c1, l1), (c2, l2) = energies
    assert c2 == pytest.approx(c1, rel=0.25) and l2 == pytest.approx(l1, rel=0.5, abs=1e-4)


def test_multi_objective_is_the_sum_and_its_gradient_is_exact(tiny_model, face):
    from engine.fitting import FitOptions
    from engine.fitting._multi import _PhotoStreams
    from engine.fitting._pipeline import build_objective, find_landmarks, initial_pose
    from engine.objective._multi import MultiLayout, MultiPhotoObjective

    m, opts = tiny_model, FitOptions(n_points=500)
    objs = []
    for yaw, seed in ((0.3, 1), (-0.3, 2)):
        img, lm = _shot(m, face, yaw, seed)
        marks = find_landmarks(lm, img, opts)
        start = initial_pose(img, m, marks, opts, _PhotoStreams(np.random.default_rng(seed)))
        objs.append(build_objective(m, img, marks, start, opts, np.random.default_rng(seed)))
    w_shape = objs[0].shape_prior.copy()
    layout = MultiLayout.from_layouts([o.layout for o in objs], m.n_shape)
    multi = MultiPhotoObjective(objs, layout)
    x = layout.x_init + 0.01 * np.random.default_rng(0).standard_normal(layout.size) * layout.free
    total, parts = multi.energy_full(x[None], parts=True)
    singles = [o.energy_full(layout.photo_vector(x, p)[None])[0] for p, o in enumerate(objs)]
    prior = x[:m.n_shape] ** 2 @ w_shape + x[m.n_shape:m.n_shape + m.n_colour] ** 2 @ multi.colour_prior
    assert total[0] == pytest.approx(sum(singles) + prior, rel=1e-5)      # the prior counted once
    e, g = multi.energy_and_gradient(x)
    i = layout.free_index[[0, m.n_shape + 1, layout.rho_start(1) + 4]]     # α, β, photo 2's trans_y
    for j in i:
        h = np.zeros(layout.size)
        h[j] = 1e-5
        fd = (multi.energy_and_gradient(x + h)[0] - multi.energy_and_gradient(x - h)[0]) / 2e-5
        assert g[j] == pytest.approx(fd, rel=1e-3, abs=1e-7)


def test_per_photo_landmarks_are_checked_with_a_clear_error(tiny_model, face):
    m = tiny_model
    (i1, l1), (i2, l2) = _shot(m, face, 0.3, 1), _shot(m, face, -0.3, 2)
    with pytest.raises(FitError, match="3 landmark entries for 2 photos"):
        fit([i1, i2], m, landmarks=[l1, l2, l2])
    with pytest.raises(FitError, match="photo 2: expected 68 landmarks, got 67"):
        fit([i1, i2], m, landmarks=[l1, l2[:67]])
    mirrored = l2.copy()
    mirrored[:, 0] = 255 - mirrored[:, 0]            # a left-right flipped file
    with pytest.raises(FitError, match="photo 2: the landmarks are not in iBUG 68 order"):
        fit([i1, i2], m, landmarks=[l1, mirrored])
    with pytest.raises(FitError, match="photo 1: .*outside"):
        fit([i1, i2], m, landmarks=[l1 + 400, l2])


def test_a_photo_of_somebody_else_is_left_out_of_the_identity(tiny_model, face):
    """Two renders of one face and one of another: the stranger is flagged by the leave-one-out
    check, named in the warnings, and the identity is the one of the two photos without it."""
    m, (a, _) = tiny_model, face
    a2, b2 = m.sample(np.random.default_rng(11))
    shots = [_shot(m, face, 0.35, 1), _shot(m, face, -0.35, 2), _shot(m, (0.8 * a2, 0.6 * b2), 0.1, 3)]
    images, marks = [s[0] for s in shots], [s[1] for s in shots]
    exact = {**FAST, "given_landmark_scale": 0.005}     # the model's own landmark vertices, projected
    res = fit(images, m, landmarks=marks, options=exact, rng=0)
    assert [pf.outlier for pf in res.photos] == [False, False, True]
    assert len(res.warnings) == 1 and res.warnings[0].startswith("photo 3 may show somebody else")
    assert res.photos[2].score > 1.5 * max(res.photos[0].score, res.photos[1].score)
    # the stranger no longer pulls the identity: it is the fit of the two photos without it
    pair = fit(images[:2], m, landmarks=marks[:2], options=exact, rng=0)
    assert pair.warnings == []
    assert np.allclose(res.alpha, pair.alpha) and np.allclose(res.beta, pair.beta)
    assert _rms(m, m.shape(res.alpha), a) < 0.5 * _rms(m, m.shape_mean, a)
    # its own camera is still fitted to its photo (for its overlay), with the shared identity
    assert np.mean(res.photos[2].result.landmark_residuals_px) < 5.0


def test_the_odd_photo_rule():
    check = {"photos": [0, 1, 2], "per_coefficient": np.array([0.3, 0.1, 2.0]), "cut": 0.9}
    assert odd_photo(check) == 2
    assert odd_photo({**check, "per_coefficient": np.array([0.3, 0.1, 0.8])}) is None
    # the quadratic check decides on D / E0 against its cut, whatever the per-coefficient nats say
    ratio = {**check, "ratio": np.array([0.4, 0.3, 0.9]), "ratio_cut": np.array([1.0, 1.0, 1.0])}
    assert odd_photo(ratio) is None
    assert odd_photo({**ratio, "ratio": np.array([1.2, 0.3, 3.0])}) == 2       # the furthest above its cut
    assert odd_photo({**ratio, "ratio": np.array([0.4, 0.3, 3.0]), "ratio_cut": np.array([1.0, 1.0, 4.0])}) is None
    # of two photos that disagree the first is the reference
    assert odd_photo({"photos": [0, 2], "per_coefficient": np.array([3.0, 2.0]), "cut": 0.9}) == 2
    # the cut is the chi-square quantile per coefficient: ~1/2 nat each for many coefficients
    from engine.fitting._multi import identity_cut
    assert identity_cut(40) == pytest.approx(0.918, abs=0.01)
    assert 0.5 < identity_cut(198) < identity_cut(40)


@pytest.mark.parametrize("estimator", ["score", "correlation"])
def test_each_photo_term_is_divided_by_its_own_noise(tiny_model, face, estimator):
    """photo_noise per photo: a noisier photo's colour term counts for less (c_p = λ/λ_p), the
    landmark terms and the priors are in the common unit λ, and the energy / λ is in nats."""
    from engine.fitting import FitOptions
    from engine.fitting._multi import _PhotoStreams
    from engine.fitting._pipeline import build_objective, find_landmarks, initial_light, initial_pose, photo_noise
    from engine.objective._multi import MultiLayout, MultiPhotoObjective

    m, opts = tiny_model, FitOptions(n_points=1500, photo_noise_estimator=estimator)
    clean, lm = _shot(m, face, 0.3, 1)
    import cv2
    # blotchy noise (a shading/skin misfit the model cannot explain): larger σ², longer correlation
    # the same in every channel, as a shading misfit is (independent channels would count three times)
    blotches = cv2.GaussianBlur(np.random.default_rng(5).normal(0, 1, clean.shape[:2]).astype(np.float32), (0, 0), 4)
    blotches = np.repeat(blotches[..., None], 3, axis=2)
    noisy = np.clip(clean + 25 * blotches / blotches.std(), 0, 255).astype(np.uint8)
    objs, lams, data = [], [], []
    for img in (clean, noisy):
        marks = find_landmarks(lm, img, opts)
        start = initial_pose(img, m, marks, opts, _PhotoStreams(np.random.default_rng(0)))
        obj = build_objective(m, img, marks, start, opts, np.random.default_rng(0))
        obj.layout.x_init = obj.layout.clip(initial_light(obj, obj.layout.x_init))
        lams.append(photo_noise(obj, obj.layout.x_init, opts)["lambda"])
        objs.append(obj)
    lams = np.array(lams)
    assert lams[1] > 1.5 * lams[0]                 # the noisy photo's residuals say less
    layout = MultiLayout.from_layouts([o.layout for o in objs], m.n_shape)
    x = layout.x_init + 0.01 * np.random.default_rng(0).standard_normal(layout.size) * layout.free
    ns, nc = m.n_shape, m.n_colour
    colour, nll = [], []
    for p, (o, lam) in enumerate(zip(objs, lams)):
        xp = layout.photo_vector(x, p)
        e, parts = o.energy_full(xp[None], parts=True)
        prior = xp[:ns] ** 2 @ o.shape_prior + xp[ns:ns + nc] ** 2 @ o.colour_prior
        colour.append(parts["colour"][0])
        nll.append((e[0] - parts["colour"][0] - prior) / lam)      # landmarks + focal prior, in nats
    unit = 2 / np.sum(1 / lams)
    multi = MultiPhotoObjective(objs, layout, photo_weights=unit / lams, unit=unit)
    prior_nats = 0.5 * (x[:ns] @ x[:ns]) + (opts.colour_prior / opts.shape_prior) * 0.5 * (x[ns:ns + nc] @ x[ns:ns + nc])
    expected = sum(c / lam * unit for c, lam in zip(colour, lams)) + unit * (sum(nll) + prior_nats)
    total = multi.energy_full(x[None])[0]
    assert total == pytest.approx(expected, rel=1e-6)
    # in nats: each colour term divided by its own noise factor, the priors once
    assert multi.nats(total) == pytest.approx(sum(c / lam for c, lam in zip(colour, lams)) + sum(nll) + prior_nats,
                                              rel=1e-6)
    assert multi.photo_weights[1] < multi.photo_weights[0] / 1.5 and np.mean(multi.photo_weights) == pytest.approx(1)


def test_outputs_of_several_photos(tiny_model, face, tmp_path):
    from engine.output import write_outputs

    m = tiny_model
    (i1, l1), (i2, l2) = _shot(m, face, 0.3, 1), _shot(m, face, -0.3, 2)
    res = fit([i1, i2], m, landmarks=[l1, l2], options={"population": 16, "generations": 4, "n_points": 500}, rng=0)
    paths = write_outputs(res, m, [i1, i2], tmp_path, texture="model")
    assert set(paths) == {"mesh.glb", "neutral.glb", "report.json", "overlay.png", "overlay_2.png"}
    doc = json.loads(paths["report.json"].read_text())
    assert [p["overlay"] for p in doc["photos"]] == ["overlay.png", "overlay_2.png"]
    assert doc["warnings"] == [] and len(doc["photos"][1]["landmarks2d"]["fitted"]) == 68


def test_large_photos_are_fitted_at_a_working_scale_and_reported_in_their_own_pixels(tiny_model, face):
    from engine.fitting._multi import working_scales

    assert working_scales([(3000, 4000, 3)] * 8, 16_000_000) == pytest.approx([(16 / 96) ** 0.5] * 8, rel=1e-3)
    assert working_scales([(3000, 4000, 3)], 16_000_000) == [1.0]       # one 12 MP photo: as it is
    m, (a, _) = tiny_model, face
    (i1, l1), (i2, l2) = _shot(m, face, 0.35, 1), _shot(m, face, -0.35, 2)
    opts = {"population": 16, "generations": 20, "n_points": 800, "identity_check": False}
    res = fit([i1, i2], m, landmarks=[l1, l2], options={**opts, "multi_pixels": 256 * 256})   # each at 0.71
    for pf, lm in zip(res.photos, (l1, l2)):
        r = pf.result
        assert (r.camera.width, r.camera.height) == (256, 256) and pf.result.noise["fitted_at_scale"] < 0.75
        assert np.allclose(r.landmarks2d_input, lm)
        # the camera in the photo's own pixels projects the fitted face onto its landmarks
        fitted = r.camera.project(m.shape(res.alpha)[r.landmark_vertices])
        assert np.allclose(fitted, r.landmarks2d_fitted, atol=0.05)
        assert np.median(np.linalg.norm(fitted - lm, axis=1)) < 2.5


def test_the_same_persons_photos_stay_in(tiny_model):
    """Pairs of renders of one face, four faces: none is left out; the check's ratio is D / E0 and
    its cut at least 1 (and at least Wilks' one-coefficient excess in nats)."""
    from engine.fitting._multi import IDENTITY_ALPHA, identity_cut

    m = tiny_model
    for seed in range(4):
        a, b = m.sample(np.random.default_rng(100 + seed))
        face = (0.8 * a, 0.6 * b)
        shots = [_shot(m, face, 0.35, 1), _shot(m, face, -0.35, 2)]
        res = fit([s[0] for s in shots], m, landmarks=[s[1] for s in shots], options=FAST, rng=0)
        assert res.warnings == [] and not any(pf.outlier for pf in res.photos)
        for pf in res.photos:
            e = pf.energy_parts
            assert e["identity_ratio"] == pytest.approx(e["identity_nats"] / e["identity_expected_nats"])
            assert e["identity_ratio_cut"] >= 1.0
            assert e["identity_ratio_cut"] * e["identity_expected_nats"] >= identity_cut(1, IDENTITY_ALPHA) - 1e-9
            assert e["identity_ratio"] < 1.0

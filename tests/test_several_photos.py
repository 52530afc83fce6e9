"""Several photos of one person, one fit (issue 8; one pipeline, issue 27): ``engine.fit([...])`` on renders
of the tiny model, the combined energy it minimises (:class:`engine.objective.MultiPhotoObjective`),
each photo's noise, expression and working resolution. ``fit(photo)`` is ``fit([photo])``.

The identity check (a photo of somebody else left out) is tested in ``test_identity_check.py``, photos
of one moment (``same_moment``) in ``test_one_moment.py``.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from engine.fitting import FitError, FitOptions, fit
from engine.objective import MultiLayout, MultiPhotoObjective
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


def _shot(model, face, yaw, seed, size=256, expression=None):
    """A render of ``face = (α, β)`` (with ``expression``) turned by ``yaw`` on a noisy background of
    ``seed``, ``size``² px, and its landmark vertices projected: ``(image, landmarks)``."""
    a, b = face
    s = size / 256
    cam = Camera(_rotation(0.05, yaw, 0.03), [8.0, -4.0, 950.0], 1300.0 * s, (size - 1) / 2, (size - 1) / 2, size, size)
    light = Light(direction=[0.3, -0.2, -0.93], ambient=[0.5, 0.5, 0.45], diffuse=[0.5, 0.45, 0.45])
    bg = (np.random.default_rng(seed).random((size, size, 3)) * 0.5 + 0.2).astype(np.float32)
    shape = model.shape(a, expression)
    img = render(shape, np.clip(model.colour(b), 0, 1), model.triangles, cam, light, background=bg).to_uint8()
    return img, cam.project(shape[model.landmarks])


def _photo_objective(model, img, lm, opts, seed, light=True):
    """One photo's objective as the pipeline builds it (landmarks, start, the model's resolution in the
    photo, the objective; with ``light`` the start's light least squares) and its stage options."""
    from engine.fitting._expression import fit_view
    from engine.fitting._landmarks import find_landmarks
    from engine.fitting._start import build_objective, initial_pose, model_resolution
    from engine.pose import initial_light

    view = fit_view(model, opts.n_shape, opts.expressions)
    marks = find_landmarks(lm, img, opts)
    start = initial_pose(img, view, marks, opts, np.random.default_rng(seed))
    photo_opts = model_resolution(view, start, opts)
    obj = build_objective(view, img, marks, start, photo_opts, np.random.default_rng(seed))
    if light:
        obj.layout.x_init = obj.layout.clip(initial_light(obj, obj.layout.x_init))
    return obj, photo_opts


def _rms(model, vertices, alpha):
    return float(np.sqrt(np.mean(np.sum((vertices - model.shape(alpha)) ** 2, 1))))


# --------------------------------------------------------------------------- one photo is the list of one
@pytest.mark.parametrize("method, options", [
    ("ga", {"population": 8, "generations": 6, "n_points": 400}),
    ("sgd", {"iterations": 30, "n_points": 400}),
])
def test_one_photo_is_the_list_of_one(tiny_model, face, method, options):
    """``fit(photo)`` and ``fit([photo])`` are the same fit: bit for bit, for the same seed."""
    img, lm = _shot(tiny_model, face, 0.3, 1)
    one = fit(img, tiny_model, method=method, landmarks=lm, options=options, rng=3)
    listed = fit([img], tiny_model, method=method, landmarks=[lm], options=options, rng=3)
    assert one.n_photos == listed.n_photos == 1
    np.testing.assert_array_equal(one.vertices, listed.vertices)
    np.testing.assert_array_equal(one.alpha, listed.alpha)
    np.testing.assert_array_equal(one.beta, listed.beta)
    for f in dataclasses.fields(Camera):
        np.testing.assert_array_equal(getattr(one.camera, f.name), getattr(listed.camera, f.name), err_msg=f.name)
    assert one.parameters == listed.parameters
    assert one.energy == listed.energy
    np.testing.assert_array_equal(one.energy_history, listed.energy_history)


# --------------------------------------------------------------------------- fits of several photos
def test_two_renders_recover_the_face_better_than_either_alone(tiny_model, face):
    m, (a, _) = tiny_model, face
    (i1, l1), (i2, l2) = _shot(m, face, 0.35, 1), _shot(m, face, -0.35, 2)
    # enough generations for the joint genome (20 + 20 shared, 2 x 24 per photo); at this budget a
    # seed's GA luck moves a single-photo fit by about as much as the second photo helps (seeds 0-5:
    # the pair 0.79-1.01 mm, the better single photo 0.94-1.21 mm), so six seeds are averaged
    opts = {**FAST, "generations": 120}
    seeds = range(6)
    alone = [np.mean([_rms(m, fit(i, m, landmarks=lm, options=opts, rng=r).vertices, a) for r in seeds])
             for i, lm in ((i1, l1), (i2, l2))]
    fits = [fit([i1, i2], m, landmarks=[l1, l2], options=opts, rng=r) for r in seeds]
    err = np.mean([_rms(m, m.shape(f.alpha), a) for f in fits])
    assert err < min(alone), (err, alone)
    both = fits[0]
    assert both.n_photos == 2 and len(both.views) == 2 and both.warnings == []
    assert [v.index for v in both.views] == [0, 1] and [v.name for v in both.views] == ["photo 1", "photo 2"]
    # every single-photo field is the first photo's; each photo has its own camera
    assert np.allclose(both.camera.R, both.views[0].camera.R)
    assert not np.allclose(both.views[0].camera.R, both.views[1].camera.R, atol=1e-2)
    for pf, lm in zip(both.views, (l1, l2)):
        assert np.mean(pf.landmark_residuals_px) < 2.0
        assert np.allclose(pf.landmarks2d_input, lm)


def test_sgd_runs_on_several_photos(tiny_model, face):
    m, (a, _) = tiny_model, face
    (i1, l1), (i2, l2) = _shot(m, face, 0.35, 1), _shot(m, face, -0.35, 2)
    res = fit([i1, i2], m, method="sgd", landmarks=[l1, l2], options={"iterations": 200, "n_points": 1000}, rng=0)
    assert res.method == "sgd" and res.n_photos == 2
    assert _rms(m, m.shape(res.alpha), a) < 0.5 * _rms(m, m.shape_mean, a)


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


@pytest.fixture(scope="module")
def expressive():
    from engine.model import synthetic_model

    m = synthetic_model(n_expression=4)
    a, b = m.sample(np.random.default_rng(7))
    return m, 0.8 * a, 0.6 * b


def test_each_photo_gets_its_own_expression(expressive):
    """Two photos of one face, the jaw open in the second: the identity is shared, each photo's
    expression its own, and each photo's mesh carries its expression (as a one-photo fit's does)."""
    m, a, b = expressive
    e2 = np.array([1.5, 0.0, 0.0, 0.0])
    shots = [_shot(m, (a, b), 0.3, 1), _shot(m, (a, b), -0.3, 2, expression=e2)]
    res = fit([s[0] for s in shots], m, landmarks=[s[1] for s in shots], options={**FAST, "generations": 120},
              rng=0)
    assert res.alpha.shape == (m.n_shape,)
    e = [pf.expression for pf in res.views]
    assert all(x.shape == (4,) for x in e)
    assert abs(e[1][0] - 1.5) < 0.5 and abs(e[0][0]) < 0.5, e
    for pf in res.views:          # each photo's mesh: the shared identity with its own expression
        np.testing.assert_allclose(pf.vertices, m.shape(res.alpha, pf.expression), atol=1e-3)
    np.testing.assert_allclose(res.vertices, res.views[0].vertices)
    np.testing.assert_array_equal(res.expression, res.views[0].expression)
    for pf in res.views:          # the identity check's figures in the report, nats
        parts = pf.energy_parts
        assert parts["identity_nats"] == pytest.approx(pf.score * (m.n_shape + m.n_colour), rel=1e-9)
        assert 0 < parts["identity_expected_nats"] < parts["identity_null_cut_nats"]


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
    from engine.fitting._resolution import working_scales

    assert working_scales([(3000, 4000, 3)] * 8, 16_000_000) == pytest.approx([(16 / 96) ** 0.5] * 8, rel=1e-3)
    assert working_scales([(3000, 4000, 3)], 16_000_000) == [1.0]       # one 12 MP photo: as it is
    m = tiny_model
    (i1, l1), (i2, l2) = _shot(m, face, 0.35, 1), _shot(m, face, -0.35, 2)
    opts = {"population": 16, "generations": 20, "n_points": 800, "identity_check": False}
    res = fit([i1, i2], m, landmarks=[l1, l2], options={**opts, "max_pixels": 256 * 256})   # each at 0.71
    for pf, lm in zip(res.views, (l1, l2)):
        assert (pf.camera.width, pf.camera.height) == (256, 256) and pf.noise["fitted_at_scale"] < 0.75
        assert np.allclose(pf.landmarks2d_input, lm)
        # the camera in the photo's own pixels projects the fitted face onto its landmarks
        fitted = pf.camera.project(m.shape(res.alpha)[pf.landmark_vertices])
        assert np.allclose(fitted, pf.landmarks2d_fitted, atol=0.05)
        assert np.median(np.linalg.norm(fitted - lm, axis=1)) < 2.5


# --------------------------------------------------------------------------- the combined energy
def test_a_big_photo_does_not_outweigh_a_small_one(tiny_model, face):
    """Each photo's energy is normalised: the same view at 2x the resolution costs about the same."""
    m, opts = tiny_model, FitOptions(n_points=3000)
    energies = []
    for size in (256, 512):
        img, lm = _shot(m, face, 0.2, 1, size)
        obj, _ = _photo_objective(m, img, lm, opts, 0, light=False)
        _, parts = obj.energy_full(obj.layout.x_init[None], parts=True)
        energies.append((float(parts["colour"][0]), float(parts["landmarks"][0])))
    (c1, l1), (c2, l2) = energies
    assert c2 == pytest.approx(c1, rel=0.25) and l2 == pytest.approx(l1, rel=0.5, abs=1e-4)


def test_multi_objective_is_the_sum_and_its_gradient_is_exact(tiny_model, face):
    m, opts = tiny_model, FitOptions(n_points=500)
    objs = []
    for yaw, seed in ((0.3, 1), (-0.3, 2)):
        img, lm = _shot(m, face, yaw, seed)
        objs.append(_photo_objective(m, img, lm, opts, seed, light=False)[0])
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


def test_each_photo_term_is_divided_by_its_own_noise(tiny_model, face):
    """photo_noise per photo: a noisier photo's colour term counts for less (c_p = λ/λ_p), the
    landmark terms and the priors are in the common unit λ, and the energy / λ is in nats."""
    import cv2

    from engine.fitting._noise import photo_noise
    from engine.fitting._start import PRIOR_WEIGHT

    m, opts = tiny_model, FitOptions(n_points=1500)
    clean, lm = _shot(m, face, 0.3, 1)
    # blotchy noise (a shading/skin misfit the model cannot explain): larger σ², longer correlation
    # the same in every channel, as a shading misfit is (independent channels would count three times)
    blotches = cv2.GaussianBlur(np.random.default_rng(5).normal(0, 1, clean.shape[:2]).astype(np.float32), (0, 0), 4)
    blotches = np.repeat(blotches[..., None], 3, axis=2)
    noisy = np.clip(clean + 25 * blotches / blotches.std(), 0, 255).astype(np.uint8)
    objs, lams = [], []
    for img in (clean, noisy):
        obj, photo_opts = _photo_objective(m, img, lm, opts, 0)
        noise = photo_noise(obj, obj.layout.x_init, 2.0 * PRIOR_WEIGHT, photo_opts.blur[-1], False)
        assert noise.measured and noise.start.lam == noise.lam
        lams.append(noise.lam)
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
    # both priors are N(0, 1) at the weight PRIOR_WEIGHT: ½|α|² + ½|β|² nats
    prior_nats = 0.5 * (x[:ns] @ x[:ns]) + 0.5 * (x[ns:ns + nc] @ x[ns:ns + nc])
    expected = sum(c / lam * unit for c, lam in zip(colour, lams)) + unit * (sum(nll) + prior_nats)
    total = multi.energy_full(x[None])[0]
    assert total == pytest.approx(expected, rel=1e-6)
    # in nats: each colour term divided by its own noise factor, the priors once
    assert multi.nats(total) == pytest.approx(sum(c / lam for c, lam in zip(colour, lams)) + sum(nll) + prior_nats,
                                              rel=1e-6)
    assert multi.photo_weights[1] < multi.photo_weights[0] / 1.5 and np.mean(multi.photo_weights) == pytest.approx(1)


def test_new_photo_noise_moves_the_weights_and_keeps_the_priors_in_nats(tiny_model, face):
    """set_noise: c_p = λ/λ_p with λ the harmonic mean of the λ_p, the shared priors in the new unit
    (so their nats do not change), and the objective's nats the same function of the data terms."""
    m, opts = tiny_model, FitOptions(n_points=600)
    objs = []
    for yaw, seed in ((0.3, 1), (-0.3, 2)):
        img, lm = _shot(m, face, yaw, seed)
        objs.append(_photo_objective(m, img, lm, opts, seed)[0])
    layout = MultiLayout.from_layouts([o.layout for o in objs], m.n_shape)
    multi = MultiPhotoObjective(objs, layout, photo_weights=np.array([0.8, 1.2]), unit=1e-4)
    x = layout.x_init + 0.02 * np.random.default_rng(0).standard_normal(layout.size) * layout.free
    prior_nats = multi.shared_prior_nats(x[None])[0]
    lams = np.array([3e-4, 1e-4])
    for obj, lo, ln in zip(multi.objectives, multi.unit / multi.photo_weights, lams):
        obj.rescale_priors(ln / lo)          # what update_photo_noise does to each photo's objective
    multi.set_noise(lams)
    assert multi.unit == pytest.approx(2 / (1 / 3e-4 + 1 / 1e-4))
    np.testing.assert_allclose(multi.photo_weights, multi.unit / lams)
    assert multi.shared_prior_nats(x[None])[0] == pytest.approx(prior_nats, rel=1e-12)
    total = multi.nats(multi.energy_full(x[None])[0])
    parts = sum(multi.photo_nats(x[None], p)[0] for p in range(2)) + prior_nats
    assert total == pytest.approx(parts, rel=1e-9)
    with pytest.raises(ValueError, match="2 positive noise factors"):
        multi.set_noise([1e-4])


# --------------------------------------------------------------------------- each photo's noise in a fit
def test_each_photo_is_compared_at_the_model_resolution_and_its_noise_re_measured(tiny_model, face):
    """Two photos of one face at different sizes: each gets the blur of the model's resolution in it
    (the larger photo more), and its noise is re-measured before the last stage, the photo weight
    in the report following it (as one photo's fit does)."""
    m = tiny_model
    small, big = _shot(m, face, 0.3, 1), _shot(m, face, -0.3, 2, size=512)
    res = fit([small[0], big[0]], m, landmarks=[small[1], big[1]], options={**FAST, "identity_check": False}, rng=0)
    blur = [pf.noise["blur"] for pf in res.views]          # the finest stage's, where the noise is measured
    assert blur[1] > blur[0] > 0
    lams = np.array([pf.noise["lambda"] for pf in res.views])
    # measured again at the start's solved colour, then before the last stage
    assert all([u.get("after") for u in pf.noise["updates"]] == ["initial colour", None] for pf in res.views)
    assert all(pf.noise["updates"][-1]["lambda"] == pf.noise["lambda"] for pf in res.views)
    unit = 2 / np.sum(1 / lams)
    np.testing.assert_allclose([pf.energy_parts["photo_weight"] for pf in res.views], unit / lams, rtol=1e-9)


def test_several_photos_with_the_robust_photo_likelihood(tiny_model, face):
    """Each photo's weights are its own block M-estimator's E-step, at every stage; the report holds
    the last one's, and the identity check runs on them."""
    m = tiny_model
    shots = [_shot(m, face, yaw, seed) for yaw, seed in ((0.3, 1), (-0.3, 2))]
    res = fit([s[0] for s in shots], m, landmarks=[s[1] for s in shots], options=FAST, rng=0)
    for pf in res.views:
        robust = pf.noise["updates"][-1]["robust"]
        assert robust["likelihood"] == "blocks"
        assert robust["blocks"] >= 8 and 0 < robust["evidence_kept"] <= 1
        assert pf.noise["robust"] == robust          # the last E-step is the one reported
        assert np.isfinite(pf.score) and not pf.outlier
    assert np.isfinite(res.energy)

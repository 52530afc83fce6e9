"""Several photos of one person (issue 8): each photo's expression, the local quadratic model of each
photo's energy (Jacobians, Gauss–Newton) and the identity check built on it."""

from __future__ import annotations

import numpy as np
import pytest

from engine.fitting import fit
from engine.render import Camera, Light, render

FAST = {"population": 30, "generations": 60, "n_points": 1000}


def _rotation(rx, ry, rz):
    from engine.objective import euler_matrices
    return euler_matrices(np.array([rx, ry, rz])) @ np.diag([1.0, -1.0, -1.0])


def _shot(model, alpha, beta, yaw, seed, expression=None, size=256):
    cam = Camera(_rotation(0.05, yaw, 0.03), [8.0, -4.0, 950.0], 1300.0 * size / 256, (size - 1) / 2,
                 (size - 1) / 2, size, size)
    light = Light(direction=[0.3, -0.2, -0.93], ambient=[0.5, 0.5, 0.45], diffuse=[0.5, 0.45, 0.45])
    bg = (np.random.default_rng(seed).random((size, size, 3)) * 0.5 + 0.2).astype(np.float32)
    shape = model.shape(alpha, expression)
    img = render(shape, np.clip(model.colour(beta), 0, 1), model.triangles, cam, light, background=bg).to_uint8()
    return img, cam.project(shape[model.landmarks])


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
    shots = [_shot(m, a, b, 0.3, 1), _shot(m, a, b, -0.3, 2, e2)]
    opts = {**FAST, "generations": 120, "given_landmark_scale": 0.005}
    res = fit([s[0] for s in shots], m, landmarks=[s[1] for s in shots], options=opts, rng=0)
    assert res.alpha.shape == (m.n_shape,)
    e = [pf.expression for pf in res.photos]
    assert all(x.shape == (4,) for x in e)
    assert abs(e[1][0] - 1.5) < 0.5 and abs(e[0][0]) < 0.5, e
    for pf in res.photos:         # each photo's mesh: the shared identity with its own expression
        np.testing.assert_allclose(pf.result.vertices, m.shape(res.alpha, pf.expression), atol=1e-3)
    np.testing.assert_allclose(res.vertices, res.photos[0].result.vertices)
    for pf in res.photos:         # the identity check's figures in the report, nats
        parts = pf.energy_parts
        assert parts["identity_nats"] == pytest.approx(pf.score * (m.n_shape + m.n_colour), rel=1e-9)
        assert 0 < parts["identity_expected_nats"] < parts["identity_null_cut_nats"]


def test_photos_of_one_moment_share_one_expression(expressive):
    """``shared_expression``: two views of one instant, the jaw open in both. The expression joins the
    shared block (one set of coefficients, no per-photo ones), every photo reports it, and it is
    recovered; the layout maps each photo's shape entries onto the same combined ones."""
    m, a, b = expressive
    e = np.array([1.5, 0.0, 0.0, 0.0])
    shots = [_shot(m, a, b, 0.3, 1, e), _shot(m, a, b, -0.3, 2, e)]
    opts = {**FAST, "generations": 120, "given_landmark_scale": 0.005, "shared_expression": True}
    res = fit([s[0] for s in shots], m, landmarks=[s[1] for s in shots], options=opts, rng=0)
    assert res.alpha.shape == (m.n_shape,)
    got = [pf.expression for pf in res.photos]
    np.testing.assert_array_equal(got[0], got[1])
    assert abs(got[0][0] - 1.5) < 0.5, got
    for pf in res.photos:
        np.testing.assert_allclose(pf.result.vertices, m.shape(res.alpha, got[0]), atol=1e-3)
    assert res.options["shared_expression"] is True


@pytest.mark.parametrize("shared", [False, True])
def test_a_fixed_expression_is_every_photos_prior_centre(expressive, shared):
    """``expression_scale=0`` for several photos: no expression coefficients are fitted, and every
    photo reports (and its mesh carries) the prior's centre, with or without ``shared_expression``."""
    m, a, b = expressive
    shots = [_shot(m, a, b, 0.3, 1), _shot(m, a, b, -0.3, 2, np.array([1.5, 0.0, 0.0, 0.0]))]
    opts = {**FAST, "generations": 20, "given_landmark_scale": 0.005, "expression_scale": 0,
            "shared_expression": shared}
    res = fit([s[0] for s in shots], m, landmarks=[s[1] for s in shots], options=opts, rng=0)
    for pf in res.photos:
        np.testing.assert_array_equal(pf.expression, m.neutral_expression())
        np.testing.assert_allclose(pf.result.vertices, m.shape(res.alpha, pf.expression), atol=1e-3)
    for pf in res.photos:   # the identity check compares identity and colour; the expression is profiled out
        assert pf.energy_parts["identity_nats"] == pytest.approx(pf.score * (m.n_shape + m.n_colour), rel=1e-9)


def test_a_shared_expression_layout_has_one_expression_block(expressive):
    from engine.objective import ParameterLayout
    from engine.objective._multi import MultiLayout

    m, _, _ = expressive
    ns, ne, nc = m.n_shape, 4, m.n_colour
    layouts = [ParameterLayout(ns + ne, nc) for _ in range(3)]
    own = MultiLayout.from_layouts(layouts, ns)
    shared = MultiLayout.from_layouts(layouts, ns, shared_expression=True)
    assert (own.n_expression, own.shared_expression, own.n_identity) == (ne, 0, ns)
    assert (shared.n_expression, shared.shared_expression, shared.n_identity) == (0, ne, ns)
    assert shared.size == own.size - 2 * ne
    x = np.arange(shared.size, dtype=float)
    for p in range(3):       # every photo's [α, e] is the head of the combined vector
        np.testing.assert_array_equal(shared.photo_vector(x, p)[:ns + ne], x[:ns + ne])
        np.testing.assert_array_equal(shared.photo_expression(x, p), x[ns:ns + ne])
    with pytest.raises(ValueError, match="shared_expression"):
        from engine.fitting import FitOptions
        FitOptions(shared_expression="yes").validate()


@pytest.fixture(scope="module", params=["none", "group"])
def two_photo_objective(tiny_model, request):
    """A MultiPhotoObjective of two renders of one face at a perturbed joint vector, with
    independent landmarks and with correlated landmark groups."""
    from engine.fitting import FitOptions
    from engine.fitting._multi import _PhotoStreams
    from engine.fitting._pipeline import build_objective, find_landmarks, initial_light, initial_pose
    from engine.objective._multi import MultiLayout, MultiPhotoObjective

    m, opts = tiny_model, FitOptions(n_points=600, landmark_correlation=request.param)
    a, b = m.sample(np.random.default_rng(7))
    objs = []
    for yaw, seed in ((0.3, 1), (-0.3, 2)):
        img, lm = _shot(m, 0.8 * a, 0.6 * b, yaw, seed)
        marks = find_landmarks(lm, img, opts)
        start = initial_pose(img, m, marks, opts, _PhotoStreams(np.random.default_rng(seed)))
        obj = build_objective(m, img, marks, start, opts, np.random.default_rng(seed))
        obj.layout.x_init = obj.layout.clip(initial_light(obj, obj.layout.x_init))
        obj.layout.set("specular", 0.1)
        objs.append(obj)
    assert all((o.lm_shift is not None) == (request.param == "group") for o in objs)
    layout = MultiLayout.from_layouts([o.layout for o in objs], m.n_shape)
    multi = MultiPhotoObjective(objs, layout, photo_weights=np.array([0.8, 1.2]), unit=1e-4)
    x = layout.x_init + 0.02 * np.random.default_rng(0).standard_normal(layout.size) * layout.free
    return multi, x


def test_the_colour_jacobian_is_the_objectives_derivative(two_photo_objective):
    """colour_jacobian: finite differences of the residuals, and Σ 2 r·J / K is the objective's own
    colour gradient (so it differentiates the model the fit evaluates)."""
    from engine.objective._multi import colour_jacobian

    multi, x = two_photo_objective
    obj = multi.objectives[1]
    xp = multi.layout.photo_vector(x, 1)
    res, valid, J = colour_jacobian(obj, xp)
    lw, fp = obj.landmark_weight, obj.focal_prior
    obj.landmark_weight, obj.focal_prior = 0.0, None
    try:
        _, grad = obj.energy_and_gradient(xp)
    finally:
        obj.landmark_weight, obj.focal_prior = lw, fp
    np.testing.assert_allclose(2 * np.einsum("ak,aki->i", res * valid, J) / obj.K, grad, rtol=1e-8, atol=1e-12)
    names = obj.layout.names
    for name in ("alpha_3", "beta_2", "rot_y", "trans_z", "log_focal", "light_azimuth", "diffuse_g", "specular"):
        j = names.index(name)
        h = 1e-6
        xa, xb = xp.copy(), xp.copy()
        xa[j] += h
        xb[j] -= h
        r = [obj.energy_and_gradient(v, _residuals=True)[2] for v in (xa, xb)]
        fd = (r[0] - r[1]) / (2 * h)
        err = np.abs(fd - J[:, :, j])[:, valid]
        # a step that crosses a pixel edge of the bilinear photo has another slope: most points agree
        assert np.mean(err < 1e-4 * (np.abs(J[:, :, j]).max() + 1e-9)) > 0.98, name


def test_the_photo_quadratic_has_the_objectives_gradient(two_photo_objective):
    """photo_quadratic: its gradient is the photo's objective's (colour / λ_p, landmarks, focal
    prior, in nats) over the photo's free entries; the Gauss–Newton Hessian symmetric, positive
    semi-definite, its colour part Σ JᵀJ scaled as the gradient."""
    multi, x = two_photo_objective
    lay = multi.layout
    for p in range(2):
        index, g, H = multi.photo_quadratic(x, p)
        obj = multi.objectives[p]
        lam_p = multi.unit / multi.photo_weights[p]
        _, grad = obj.energy_and_gradient(lay.photo_vector(x, p))
        cols = np.flatnonzero(lay.free[lay.photo_index[p]])
        np.testing.assert_array_equal(index, lay.photo_index[p][cols])
        np.testing.assert_allclose(g, grad[cols] / lam_p, rtol=1e-8, atol=1e-10 * np.abs(g).max())
        assert np.allclose(H, H.T) and np.linalg.eigvalsh(H).min() > -1e-8 * np.abs(H).max()
        _, g2, H2 = multi.photo_quadratic(x, p, colour_scale=2.0)
        _, g0, H0 = multi.photo_quadratic(x, p, colour_scale=0.0)
        np.testing.assert_allclose(H2 - H0, 2 * (H - H0), rtol=1e-10, atol=1e-12 * np.abs(H).max())


def test_the_identity_cut_is_the_quantile_of_a_weighted_chi_square():
    """identity_cut: k equal weights give χ²_k's quantile; unequal weights the quantile of Σ w_i Z_i²
    (checked by simulation)."""
    from scipy.stats import chi2

    from engine.fitting._multi import identity_cut

    assert identity_cut(40) == pytest.approx(chi2.isf(1e-3, 40) / 80, rel=1e-6)
    w = np.r_[np.full(10, 5.0), np.full(50, 0.3), np.full(100, 0.01)]
    q = 2 * len(w) * identity_cut(w, 0.01)
    z = np.random.default_rng(0).standard_normal((200_000, len(w)))
    assert np.mean((z * z) @ w > q) == pytest.approx(0.01, abs=0.0015)


def test_the_quadratic_identity_check_agrees_with_minimisation(tiny_model, monkeypatch):
    """Two renders of one face and one of another: D_p of the local quadratic models against SGD
    minimisations from the same joint fit: both put the stranger first, the quadratic one far
    above the others (on real photos the two agree within 11 % in the median, r = 0.98)."""
    from engine.fitting import FitOptions, _multi

    m = tiny_model
    a, b = m.sample(np.random.default_rng(7))
    a2, b2 = m.sample(np.random.default_rng(11))
    shots = [_shot(m, 0.8 * a, 0.6 * b, 0.35, 1), _shot(m, 0.8 * a, 0.6 * b, -0.35, 2),
             _shot(m, 0.8 * a2, 0.6 * b2, 0.1, 3)]
    seen = {}
    real = _multi.identity_check

    def spy(multi, x_full, photos, opts, rng, **kwargs):
        out = real(multi, x_full, photos, opts, rng, **kwargs)
        if "quad" not in seen:       # the first check, on all three photos (the re-run drops their objectives)
            seen["quad"] = out
            seen["sgd"] = _multi.sgd_identity_check(multi, x_full, photos, FitOptions(
                **{**opts.to_dict(), "iterations": 1000}), np.random.default_rng(0))
        return out

    monkeypatch.setattr(_multi, "identity_check", spy)
    # the approximation against its reference on the plain likelihood: under the block weights SGD's
    # reference, noisier than the quadratic model, put photo 1 (beside the stranger) first on this seed
    fit([s[0] for s in shots], m, landmarks=[s[1] for s in shots], options={**FAST, "photo_likelihood": "gaussian"},
        rng=0)
    quad, sgd = seen["quad"], seen["sgd"]
    assert np.argmax(quad["nats"]) == np.argmax(sgd["nats"]) == 2
    assert quad["nats"][2] > 2 * quad["nats"][:2].max()
    assert np.all(quad["expected"] > 0) and np.all(quad["null_cut"] * quad["k"] > quad["expected"])


def test_new_photo_noise_moves_the_weights_and_keeps_the_priors_in_nats(two_photo_objective):
    """set_noise: c_p = λ/λ_p with λ the harmonic mean of the λ_p, the shared priors in the new unit
    (so their nats do not change), and the objective's nats the same function of the data terms."""
    multi, x = two_photo_objective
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


def test_each_photo_is_compared_at_the_model_resolution_and_its_noise_re_measured(tiny_model):
    """Two photos of one face at different sizes: each gets the blur of the model's resolution in it
    (the larger photo more), and its noise is re-measured before the last stage, the photo weight
    in the report following it (as one photo's fit does)."""
    m = tiny_model
    a, b = m.sample(np.random.default_rng(7))
    small, big = _shot(m, 0.8 * a, 0.6 * b, 0.3, 1), _shot(m, 0.8 * a, 0.6 * b, -0.3, 2, size=512)
    res = fit([small[0], big[0]], m, landmarks=[small[1], big[1]], options={**FAST, "identity_check": False}, rng=0)
    blur = [pf.result.options["blur"] for pf in res.photos]
    assert blur[1][-1] > blur[0][-1] > 0
    lams = np.array([pf.result.noise["lambda"] for pf in res.photos])
    # measured again at the start's solved colour, then before the last stage
    assert all([u.get("after") for u in pf.result.noise["updates"]] == ["initial colour", None] for pf in res.photos)
    unit = 2 / np.sum(1 / lams)
    np.testing.assert_allclose([pf.energy_parts["photo_weight"] for pf in res.photos], unit / lams, rtol=1e-9)


def test_the_colour_jacobian_carries_the_robust_weights(two_photo_objective):
    """With per-point weights (the Student-t photo likelihood's) the residuals and Jacobian are
    √w-weighted, so Σ 2 r·J / K is still the objective's own colour gradient."""
    from engine.objective._multi import colour_jacobian

    multi, x = two_photo_objective
    obj = multi.objectives[0]
    xp = multi.layout.photo_vector(x, 0)
    lw, fp = obj.landmark_weight, obj.focal_prior
    obj.landmark_weight, obj.focal_prior = 0.0, None
    obj.set_point_weights(np.random.default_rng(3).uniform(0.05, 2.0, obj.K))
    try:
        res, valid, J = colour_jacobian(obj, xp)
        _, grad = obj.energy_and_gradient(xp)
        np.testing.assert_allclose(2 * np.einsum("ak,aki->i", res * valid, J) / obj.K, grad, rtol=1e-8, atol=1e-12)
    finally:
        obj.landmark_weight, obj.focal_prior = lw, fp
        obj.set_point_weights(None)


@pytest.mark.parametrize("likelihood", ["student", "blocks"])
def test_several_photos_with_a_robust_photo_likelihood(tiny_model, likelihood):
    """Each photo's weights are its own E-step before the last stage (the block M-estimator's at every
    stage, the default); the identity check runs on them."""
    m = tiny_model
    a, b = m.sample(np.random.default_rng(7))
    shots = [_shot(m, 0.8 * a, 0.6 * b, yaw, seed) for yaw, seed in ((0.3, 1), (-0.3, 2))]
    res = fit([s[0] for s in shots], m, landmarks=[s[1] for s in shots],
              options={**FAST, "photo_likelihood": likelihood}, rng=0)
    for pf in res.photos:
        robust = pf.result.noise["updates"][-1]["robust"]
        assert robust["likelihood"] == likelihood
        if likelihood == "student":
            assert robust["nu"] > 0
        else:
            assert robust["blocks"] >= 8 and 0 < robust["evidence_kept"] <= 1
            assert pf.result.noise["robust"] == robust          # the last E-step is the one reported
        assert np.isfinite(pf.score) and not pf.outlier
    assert np.isfinite(res.energy)


def test_the_joint_landmark_start_with_group_shifts(tiny_model):
    """Two photos whose brows and mouth are each displaced as a whole (a detector's convention):
    with landmark_correlation="group" the joint landmark identity is nearer the truth than with
    independent landmarks, which bend the shape to follow the displaced groups."""
    from engine.fitting import FitOptions
    from engine.fitting._multi import _PhotoStreams, joint_landmark_shape
    from engine.fitting._pipeline import find_landmarks, initial_pose
    from engine.landmarks._noise import GROUPS

    m = tiny_model
    a, b = m.sample(np.random.default_rng(5))
    truth = m.landmark_positions(0.8 * a)
    errs = {}
    for corr in ("none", "group"):
        opts = FitOptions(landmark_correlation=corr)
        marks, starts = [], []
        for yaw, seed in ((0.3, 1), (-0.3, 2)):
            img, lm = _shot(m, 0.8 * a, 0.6 * b, yaw, seed)
            size = np.linalg.norm(lm[36] - lm[45])
            lm[list(GROUPS["brows"])] += [0.0, 0.08 * size]
            lm[list(GROUPS["mouth"])] += [0.0, -0.06 * size]
            mk = find_landmarks(lm, img, opts)
            assert (mk.shift_share is not None) == (corr == "group")
            marks.append(mk)
            starts.append(initial_pose(img, m, mk, opts, _PhotoStreams(np.random.default_rng(seed))))
        out = joint_landmark_shape(m, marks, starts, m.n_shape)
        shape = m.landmark_positions(out[0].alpha)
        errs[corr] = float(np.sqrt(np.mean(np.sum((shape - shape.mean(0) - truth + truth.mean(0)) ** 2, 1))))
    assert errs["group"] < 0.7 * errs["none"], errs


def test_the_joint_landmark_start_with_one_expression(expressive):
    """Photos of one moment: the linear start solves for one expression with the identity, so
    both photos start from the same one (and near the rendered jaw opening)."""
    from engine.fitting import FitOptions
    from engine.fitting._expression import fit_view
    from engine.fitting._multi import _PhotoStreams, joint_landmark_shape
    from engine.fitting._pipeline import find_landmarks, initial_pose

    m, a, b = expressive
    opts = FitOptions(given_landmark_scale=0.005)
    view = fit_view(m, m.n_shape, True, "mean")
    e = np.array([1.5, 0.0, 0.0, 0.0])
    marks, starts = [], []
    for yaw, seed in ((0.3, 1), (-0.3, 2)):
        img, lm = _shot(m, a, b, yaw, seed, e)
        mk = find_landmarks(lm, img, opts)
        marks.append(mk)
        starts.append(initial_pose(img, view, mk, opts, _PhotoStreams(np.random.default_rng(seed))))
    own = joint_landmark_shape(view, marks, starts, m.n_shape, 4)
    one = joint_landmark_shape(view, marks, starts, m.n_shape, 4, shared_expression=True)
    np.testing.assert_array_equal(one[0].alpha, one[1].alpha)
    assert not np.array_equal(own[0].alpha[m.n_shape:], own[1].alpha[m.n_shape:])
    assert abs(one[0].alpha[m.n_shape] - 1.5) < 0.6, one[0].alpha[m.n_shape:]

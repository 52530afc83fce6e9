"""The batched fitting energy and its analytic gradient."""

from __future__ import annotations

import numpy as np
import pytest

from engine.objective import Objective, ParameterLayout, RHO


@pytest.fixture(scope="module")
def scene(tiny_model, render_face):
    """A photo rendered from the tiny model with known parameters, and the true parameter vector."""
    m = tiny_model
    result, cam, light, a, b, _ = render_face(1, 0.5)
    img = result.to_uint8()
    lay = ParameterLayout(m.n_shape, m.n_colour)
    lay.x_init = x = lay.vector(a, b, light)
    lm = cam.project(m.landmark_positions(a))
    obj = Objective(m, img, lay, cam, lm, n_points=400, rng=0)
    return obj, x


def test_true_parameters_explain_the_photo(scene):
    obj, x = scene
    e, parts = obj.energy_full(x[None], parts=True)
    assert parts["colour"][0] < 2e-5            # 8-bit quantisation only
    assert parts["landmarks"][0] < 1e-12
    assert parts["visible_fraction"][0] == 1.0
    worse = x.copy()
    worse[:obj.ns] = 0.0
    e_worse, worse_parts = obj.energy_full(worse[None], parts=True)
    # the mean shape does not explain the photo (at the truth E is mostly the prior's)
    assert worse_parts["colour"][0] > 100 * parts["colour"][0]
    assert e_worse[0] > e[0]


def test_gradient_matches_finite_differences(scene):
    obj, x = scene
    lay = obj.layout
    rng = np.random.default_rng(3)
    xp = x + rng.normal(0, 0.002, x.shape) * (lay.upper - lay.lower)
    r0 = lay.rho0
    xp[r0 + RHO["gain_r"]:r0 + RHO["gain_r"] + 3] = [1.1, 0.9, 1.05]
    xp[r0 + RHO["contrast"]], xp[r0 + RHO["offset_r"]] = 0.9, 0.02
    e, g = obj.energy_and_gradient(xp)
    assert e == pytest.approx(obj.energy_full(xp[None])[0], rel=1e-5)
    h = 1e-6
    fd = np.array([(obj.energy_and_gradient(xp + h * ei)[0] - obj.energy_and_gradient(xp - h * ei)[0])
                   / (2 * h) for ei in np.eye(len(xp))])
    np.testing.assert_allclose(g, fd, rtol=1e-4, atol=1e-7 * np.abs(fd).max())
    # on a subset of points (the SGD minibatch)
    pts = np.arange(0, obj.K, 7)
    e_sub, g_sub = obj.energy_and_gradient(xp, pts)
    i = lay.index("rot_y")
    ei = np.zeros_like(xp)
    ei[i] = h
    fd_i = (obj.energy_and_gradient(xp + ei, pts)[0] - obj.energy_and_gradient(xp - ei, pts)[0]) / (2 * h)
    assert g_sub[i] == pytest.approx(fd_i, rel=1e-4)


def test_fused_kernel_agrees_with_numpy(scene):
    obj, x = scene
    lay = obj.layout
    rng = np.random.default_rng(5)
    X = np.clip(x + 0.05 * rng.standard_normal((32, lay.size)) * (lay.upper - lay.lower),
                lay.lower, lay.upper)
    X[:, lay.index("contrast")] = rng.uniform(0.8, 1.2, 32)
    use = obj.use_kernel
    try:
        obj.use_kernel = True
        e1, p1 = obj.energy_full(X, parts=True)
        obj.use_kernel = False
        e2, p2 = obj.energy_full(X, parts=True)
    finally:
        obj.use_kernel = use
    np.testing.assert_allclose(e1, e2, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(p1["visible_fraction"], p2["visible_fraction"], atol=2e-3)


def test_points_out_of_view_get_the_penalty(scene):
    obj, x = scene
    away = x.copy()
    away[obj.layout.index("trans_x")] = 1e4          # far outside the image
    e, parts = obj.energy_full(away[None], parts=True)
    assert parts["visible_fraction"][0] == 0.0
    assert parts["colour"][0] == pytest.approx(obj.penalty)
    assert np.isfinite(e).all()


def test_free_vector_round_trip(scene):
    obj, x = scene
    lay = obj.layout
    assert lay.n_free < lay.size
    xf = lay.to_free(x)
    np.testing.assert_array_equal(lay.to_full(xf), x)
    np.testing.assert_allclose(obj(xf[None]), obj.energy_full(x[None]))


def test_population_threads_give_the_same_energies(scene, monkeypatch):
    from engine.objective import _objective

    obj, x = scene
    lay = obj.layout
    X = np.clip(x + 0.02 * np.random.default_rng(4).standard_normal((40, lay.size)) * (lay.upper - lay.lower),
                lay.lower, lay.upper)
    monkeypatch.setattr(_objective, "_MIN_SPLIT_POINTS", obj.K + 1)
    whole = obj.energy_full(X)                                     # one column range
    monkeypatch.setattr(_objective, "_MIN_SPLIT_POINTS", obj.K)
    assert obj._split_columns(len(X)) > 0 and obj._split_columns(2 * _objective._MIN_SPLIT_ROWS - 1) == 0
    one = obj.energy_full(X)                                       # two ranges, one after the other
    previous = _objective.set_population_threads(2)
    try:
        two, again = obj.energy_full(X), obj.energy_full(X)        # two ranges, the second on the helper
    finally:
        _objective.set_population_threads(previous)
    assert _objective._HELPER is not None
    assert np.array_equal(one, two) and np.array_equal(one, again)
    np.testing.assert_allclose(one, whole, rtol=1e-5)              # a split moves the last bits at most


def _disc_pixels(width=200, height=150):
    yy, xx = np.mgrid[:height, :width]
    inside = ((yy - 75) / 70.0) ** 2 + ((xx - 100) / 60.0) ** 2 < 1
    return np.flatnonzero(inside.ravel()), xx.ravel(), yy.ravel()


def test_stratified_points_draw_every_pixel_equally_often():
    from engine.objective._objective import stratified_pixels

    covered, _, _ = _disc_pixels()
    rng = np.random.default_rng(0)
    k, draws = 500, 2000
    counts = np.zeros(covered.max() + 1)
    for _ in range(draws):
        pick = stratified_pixels(covered, 200, k, rng)
        assert len(pick) == k and np.isin(pick, covered).all()
        counts[pick] += 1
    rate = counts[covered] / draws
    p = k / len(covered)
    assert abs(rate.mean() - p) < 1e-3                        # the same inclusion probability as a uniform draw ...
    assert rate.std() < 1.2 * np.sqrt(p * (1 - p) / draws)     # ... for every pixel (binomial scatter only)


def test_stratified_points_estimate_a_smooth_field_with_less_variance():
    from engine.objective._objective import stratified_pixels

    covered, xx, yy = _disc_pixels()
    field = np.sin(xx / 9.0) + np.cos(yy / 7.0)                 # a residual correlated over ~10 px
    rng = np.random.default_rng(1)
    strat = [field[stratified_pixels(covered, 200, 300, rng)].mean() for _ in range(400)]
    uniform = [field[rng.choice(covered, 300, replace=False)].mean() for _ in range(400)]
    assert abs(np.mean(strat) - field[covered].mean()) < 3 * np.std(strat) / np.sqrt(400)   # unbiased
    assert np.var(strat) < 0.3 * np.var(uniform)


def test_objective_points_depend_on_the_seed_only(scene):
    """Stratified points: the same seed draws the same points, another seed others, both near the optimum."""
    obj, x = scene
    energies = []
    for seed in (0, 0, 1):
        other = Objective(obj.model, obj.photo, obj.layout, obj.camera0, obj.landmarks2d, n_points=400, rng=seed)
        assert other.K == 400
        energies.append(other.energy_full(x[None])[0])
    assert energies[0] == energies[1] and energies[0] != energies[2]
    assert max(energies) < 1e-3 + 2 * other.penalty / other.K     # a silhouette point or two may miss the face

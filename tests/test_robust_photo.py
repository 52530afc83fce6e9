"""The photo term's Student-t likelihood: its ML fit, its EM weights, and the energy paths that carry them."""

from __future__ import annotations

import numpy as np
import pytest

from engine.fitting._robust import HUBER_K, block_photo_weights, fit_student_t_scale, robust_photo_weights
from engine.objective import Objective, ParameterLayout


def _t_sample(rng, n, c, nu, sigma):
    """``n`` draws of a c-dimensional Student-t (scale σ per dimension) as a Gaussian scale mixture."""
    tau = rng.gamma(nu / 2, 2 / nu, n) if np.isfinite(nu) else np.ones(n)
    return rng.normal(0, sigma, (n, c)) / np.sqrt(tau)[:, None]


@pytest.mark.parametrize("nu", [2.0, 6.0])
def test_student_t_fit_recovers_scale_and_degrees_of_freedom(nu):
    rng = np.random.default_rng(0)
    r = _t_sample(rng, 20000, 3, nu, 0.05)
    sigma2, nu_hat = fit_student_t_scale(np.sum(r * r, 1), 3.0)
    assert np.sqrt(sigma2) == pytest.approx(0.05, rel=0.05)
    assert nu_hat == pytest.approx(nu, rel=0.2)


def test_gaussian_residuals_get_a_large_nu():
    rng = np.random.default_rng(1)
    r = rng.normal(0, 0.03, (20000, 3))
    sigma2, nu_hat = fit_student_t_scale(np.sum(r * r, 1), 3.0)
    assert nu_hat > 50
    assert np.sqrt(sigma2) == pytest.approx(0.03, rel=0.05)


@pytest.fixture(scope="module")
def patched_scene(tiny_model, render_face):
    """A clean render with a patch of the photo painted over (what the model cannot explain)."""
    m = tiny_model
    result, cam, light, a, b, rng = render_face(2, 0.4)
    clean = result.image.astype(np.float32)
    img = clean + rng.normal(0, 0.02, clean.shape).astype(np.float32)
    img[110:130, 100:125] = [0.0, 0.9, 0.0]          # a green sticker on the face
    lay = ParameterLayout(m.n_shape, m.n_colour)
    lay.x_init = x = lay.vector(a, b, light)
    obj = Objective(m, img, lay, cam, None, n_points=3000, rng=0)
    obj.clean = Objective(m, clean, lay, cam, None, n_points=400, rng=0)   # smooth: for finite differences
    return obj, x


def test_em_weights_single_out_what_the_model_cannot_explain(patched_scene):
    obj, x = patched_scene
    u, v, _, valid = obj.energy_and_gradient(x, _residuals=True)
    on_patch = valid & (u >= 101) & (u <= 123) & (v >= 111) & (v <= 128)
    assert on_patch.sum() > 20
    fit = robust_photo_weights(obj, x)
    w = obj.point_weights
    assert fit["likelihood"] == "student" and fit["nu"] < 10        # the sticker is a heavy tail
    assert np.mean(w[valid]) == pytest.approx(1.0, rel=1e-5)
    assert np.max(w[on_patch]) < 0.1 < np.median(w[valid & ~on_patch])
    e_weighted = obj.energy_full(x[None])[0]
    obj.set_point_weights(None)
    assert obj.energy_full(x[None])[0] > 3 * e_weighted              # the sticker dominated the Gaussian energy


def test_weighted_energy_paths_agree(patched_scene, both_paths):
    """The fused kernel, its numpy twin and the gradient path weigh the points the same, and the
    weighted gradient is the weighted energy's (on the smooth photo: the sticker's edges are kinks
    of the bilinear photo that finite differences straddle)."""
    obj, x = patched_scene
    obj = obj.clean
    rng = np.random.default_rng(4)
    obj.set_point_weights(rng.uniform(0.05, 2.0, obj.K))
    lay = obj.layout
    try:
        X = np.clip(x + 0.03 * rng.standard_normal((16, lay.size)) * (lay.upper - lay.lower), lay.lower, lay.upper)
        e1, e2 = both_paths(obj, X)
        np.testing.assert_allclose(e1, e2, rtol=1e-4, atol=1e-6)
        xp = X[0]
        e, g = obj.energy_and_gradient(xp)
        assert e == pytest.approx(e2[0], rel=1e-5)
        h = 1e-6
        for name in ("rot_y", "light_azimuth", "gain_g"):
            i = lay.index(name)
            ei = np.zeros_like(xp)
            ei[i] = h
            fd = (obj.energy_and_gradient(xp + ei)[0] - obj.energy_and_gradient(xp - ei)[0]) / (2 * h)
            assert g[i] == pytest.approx(fd, rel=1e-4, abs=1e-9)
        fd0 = (obj.energy_and_gradient(xp + h * np.eye(len(xp))[0])[0]
               - obj.energy_and_gradient(xp - h * np.eye(len(xp))[0])[0]) / (2 * h)
        assert g[0] == pytest.approx(fd0, rel=1e-4, abs=1e-9)
    finally:
        obj.set_point_weights(None)


def test_point_weights_are_checked(patched_scene):
    obj, _ = patched_scene
    with pytest.raises(ValueError, match="point weights"):
        obj.set_point_weights(np.ones(obj.K + 1))
    with pytest.raises(ValueError, match="point weights"):
        obj.set_point_weights(-np.ones(obj.K))


def test_resampling_resets_the_weights(patched_scene):
    obj, x = patched_scene
    robust_photo_weights(obj, x)
    assert obj.point_weights.min() < 0.5
    obj.resample(x)
    assert np.all(obj.point_weights == 1.0)


def test_student_likelihood_in_the_noise_update(patched_scene):
    """With ``photo_likelihood="student"`` the EM update sets the weights before it measures the
    noise: the sticker no longer inflates σ², so λ (the priors' weight) is smaller than Gaussian's."""
    from engine.fitting import FitOptions
    from engine.fitting._pipeline import photo_noise, update_photo_noise

    obj, x = patched_scene
    prior0 = obj.shape_prior.copy()
    try:
        out = {}
        for likelihood in ("gaussian", "student"):
            obj.shape_prior = prior0.copy()
            noise = photo_noise(obj, x, FitOptions(photo_likelihood=likelihood))
            update_photo_noise(obj, x, noise)
            out[likelihood] = noise
            assert (obj.point_weights.min() < 0.5) == (likelihood == "student")
            obj.set_point_weights(None)
        assert "robust" in out["student"] and "robust" not in out["gaussian"]
        assert out["student"]["robust"]["nu"] < 10
        assert out["student"]["sigma2"] < 0.5 * out["gaussian"]["sigma2"]
    finally:
        obj.shape_prior = prior0
        obj.set_point_weights(None)


@pytest.fixture(scope="module")
def region_scene(tiny_model, render_face):
    """A render with white noise and a dark region painted over a quarter of the face (a beard the
    colour model has no component for), and the same render without it."""
    m = tiny_model
    result, cam, light, a, b, rng = render_face(3, 0.3)
    clean = result.image.astype(np.float32) + rng.normal(0, 0.02, result.image.shape).astype(np.float32)
    lay = ParameterLayout(m.n_shape, m.n_colour)
    lay.x_init = x = lay.vector(a, b, light)
    plain = Objective(m, clean, lay, cam, None, n_points=3000, rng=0)
    u, v, _, valid = plain.energy_and_gradient(x, _residuals=True)
    v_cut = np.quantile(v[valid], 0.75)                       # the lowest quarter of the face in the photo
    img = clean.copy()
    img[int(np.ceil(v_cut)):] *= 0.35
    beard = Objective(m, img, lay, cam, None, n_points=3000, rng=0)
    return plain, beard, x, v_cut


def test_block_weights_bound_a_region_the_model_cannot_explain(region_scene):
    _, obj, x, v_cut = region_scene
    try:
        out = block_photo_weights(obj, x)
        u, v, _, valid = obj.energy_and_gradient(x, _residuals=True)
        w = obj.point_weights.astype(np.float64)
        below = valid & (v > v_cut + 3)
        above = valid & (v < v_cut - 40)
        assert out["likelihood"] == "blocks" and out["blocks"] >= 8 and out["evidence_kept"] < 0.9
        assert np.mean(w[valid]) == pytest.approx(1.0, rel=1e-5)
        assert np.median(w[below]) < 0.5 * np.median(w[above])     # the region pulls less
        # each block's pull is bounded: weight x RMS residual at most HUBER_K times the typical block's
        _, _, res, _ = obj.energy_and_gradient(x, _residuals=True)
        rms_below = np.sqrt(np.mean(np.sum(res[:, below] ** 2, 0)))
        rms_above = np.sqrt(np.mean(np.sum(res[:, above] ** 2, 0)))
        assert np.median(w[below]) / np.median(w[above]) * rms_below < 1.5 * HUBER_K * rms_above
    finally:
        obj.set_point_weights(None)


def test_block_weights_leave_homoscedastic_noise_nearly_alone(region_scene):
    obj, _, x, _ = region_scene
    try:
        out = block_photo_weights(obj, x)
        # white noise has no correlation length: single-point blocks, Huber on each point's residual,
        # which keeps most of the evidence (Huber: 95 % efficiency) and cuts no point below half
        assert out["block_px"] == 2.0
        assert out["evidence_kept"] > 0.9 and out["weight_min"] > 0.45
    finally:
        obj.set_point_weights(None)


def test_block_likelihood_weights_every_stage(region_scene, tiny_model):
    """``photo_likelihood="blocks"``: the E-step before the noise is measured at the start, and again on
    every stage's new points (resampling resets the weights)."""
    from engine.fitting import FitOptions
    from engine.fitting._pipeline import Landmarks2D, photo_noise, stage_refresh
    from engine.fitting._stages import Stage

    _, obj, x, _ = region_scene
    prior0 = obj.shape_prior.copy()
    try:
        gaussian = photo_noise(obj, x, FitOptions(photo_likelihood="gaussian"))
        assert np.all(obj.point_weights == 1.0) and "robust" not in gaussian
        obj.shape_prior = prior0.copy()
        noise = photo_noise(obj, x, FitOptions(photo_likelihood="blocks"))
        assert noise["robust"]["likelihood"] == "blocks" and obj.point_weights.min() < 0.5
        assert noise["sigma2"] < gaussian["sigma2"]                   # the region no longer inflates it
        hook = stage_refresh(tiny_model, Landmarks2D(None, None, None), noise)
        for index in (0, 1):
            hook(obj, Stage(index, 0.0, 10, 2000), x)
            assert obj.K == 2000 and obj.point_weights.min() < 0.5
        assert len(noise["updates"]) == 1
    finally:
        obj.shape_prior = prior0
        obj.set_point_weights(None)


def test_unknown_photo_likelihood_is_refused():
    from engine.fitting import FitOptions

    with pytest.raises(ValueError, match="photo_likelihood"):
        FitOptions(photo_likelihood="cauchy").validate()

"""The photo term's noise (``engine.fitting._noise``, ``engine.objective``): the residuals' variance and
correlation, the score estimator, the EM re-measurement."""

from __future__ import annotations

import numpy as np
import pytest

from engine.objective import Objective, ParameterLayout
from engine.render import Camera, Light, render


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

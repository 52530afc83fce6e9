"""The photo term's robust likelihood (engine/fitting/_robust.py): the block M-estimator's weights, the
energy paths that carry per-point weights, and the weights' E-step in the noise measurement and the stages."""

from __future__ import annotations

import numpy as np
import pytest

from engine.fitting._robust import HUBER_K, block_photo_weights
from engine.objective import MultiLayout, MultiPhotoObjective, Objective, ParameterLayout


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
    try:
        out = block_photo_weights(obj, x)
        assert out["likelihood"] == "blocks" and obj.point_weights.min() < 0.5      # the sticker's blocks
        obj.resample(x)
        assert np.all(obj.point_weights == 1.0)
    finally:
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
    """The block E-step comes before the noise is measured at the start (so the region no longer inflates
    σ²), and again on every stage's new points (resampling resets the weights); the noise is re-measured
    from the second stage on."""
    from engine.fitting import FitOptions
    from engine.fitting._landmarks import Landmarks2D
    from engine.fitting._noise import measure, photo_noise
    from engine.fitting._pipeline import stage_refresh
    from engine.fitting._stages import Stage
    from engine.fitting._start import PRIOR_WEIGHT

    _, beard, x, _ = region_scene
    # a fresh objective on the same photo: the stages' hook resamples it and the combined objective takes
    # its priors over
    obj = Objective(tiny_model, beard.photo, beard.layout, beard.camera0, None, n_points=3000, rng=0)
    gaussian = measure(obj, x, 0.0)                               # the unweighted residuals' noise
    assert np.all(obj.point_weights == 1.0)
    noise = photo_noise(obj, x, 2.0 * PRIOR_WEIGHT, 0.0, False)
    assert noise.robust["likelihood"] == "blocks" and obj.point_weights.min() < 0.5
    assert noise.start.sigma2 < gaussian.sigma2                   # the region no longer inflates it
    assert noise.measured and noise.lam == noise.start.lam and noise.updates == []
    multi = MultiPhotoObjective([obj], MultiLayout.from_layouts([obj.layout], tiny_model.n_shape))
    hook = stage_refresh(tiny_model, [Landmarks2D(None, None)], [noise], [FitOptions(blur=(0.0, 0.0))])
    for index in (0, 1):
        hook(multi, Stage(index, 0.0, 10, 2000), x)
        assert obj.K == 2000 and obj.point_weights.min() < 0.5
        assert noise.robust["likelihood"] == "blocks"
    assert len(noise.updates) == 1 and noise.updates[0].robust == noise.robust

"""The landmark noise model (``engine.landmarks``): the Student-t fit and the scales in pixels."""

from __future__ import annotations

import numpy as np
import pytest

from engine.landmarks import GROUPS, LandmarkNoise, face_size, fit_student_t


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

"""An identity free of expression: each scan's expression estimated and removed (engine.model._neutralise)."""

import numpy as np
import pytest

from engine.model._neutralise import INNER_LIP_PAIRS, lip_gap_per_sigma, lip_gaps, scan_expressions


def _lip_landmarks(n_vertices: int) -> np.ndarray:
    return np.arange(68) * (n_vertices // 68)


def _population(rng, n=120, nv=680, noise=1.0):
    """Scans = a closed-mouth mean + isotropic identity noise + the prior's mean expression + X e_true; X's
    first component opens the lips (moves the lower-lip landmarks down), the second moves other vertices."""
    lm = _lip_landmarks(nv)
    mean = rng.normal(0, 10, (nv, 3))
    for up, low in INNER_LIP_PAIRS:
        mean[lm[low], 1] = mean[lm[up], 1]                         # lips together at rest
    X = np.zeros((2, nv, 3))
    X[0, lm[[p[1] for p in INNER_LIP_PAIRS]], 1] = -3.0            # +1σ: the lower lip 3 mm down
    X[0, :40, 1] = -2.0                                             # and the chin with it
    X[1, 100:200, 2] = 1.5                                          # a smile-like bulge, no lip gap
    d_bar = 0.5 * X[0]                                              # the prior's mean expression: mouth a little open
    e_true = rng.normal(0, 1, (n, 2))
    shapes = mean + rng.normal(0, noise, (n, nv, 3)) + d_bar + np.tensordot(e_true, X, axes=1)
    return shapes, lm, X, d_bar, e_true, mean


def test_scan_expressions_recovers_known_expressions_and_closes_the_lips():
    rng = np.random.default_rng(0)
    shapes, lm, X, d_bar, e_true, mean = _population(rng)
    coeffs, record = scan_expressions(shapes, lm, X, d_bar)
    assert np.corrcoef(coeffs[:, 0], e_true[:, 0])[0, 1] > 0.99
    assert np.corrcoef(coeffs[:, 1], e_true[:, 1])[0, 1] > 0.99
    neutral = shapes - d_bar - np.tensordot(coeffs, X, axes=1)
    gaps_before = np.abs(lip_gaps(shapes, lm)).mean()
    # what is left is the identity noise: |N(0, 2 mm²)| has mean 2/√π ≈ 1.13 mm
    assert np.abs(lip_gaps(neutral, lm)).mean() < 1.25 < gaps_before
    assert np.abs(lip_gaps(neutral.mean(0), lm)).max() < 0.3       # the neutral mean is at rest
    # the noise level is estimated, not set: the identity's 1 mm per coordinate
    assert record["noise_sd_mm"][-1] == pytest.approx(1.0, abs=0.05)


def test_identity_components_of_neutralised_scans_no_longer_open_the_mouth():
    rng = np.random.default_rng(1)
    shapes, lm, X, d_bar, _, _ = _population(rng)
    coeffs, _ = scan_expressions(shapes, lm, X, d_bar)
    neutral = shapes - d_bar - np.tensordot(coeffs, X, axes=1)

    def leading(data):
        centred = (data - data.mean(0)).reshape(len(data), -1)
        _, s, vt = np.linalg.svd(centred, full_matrices=False)
        return vt[:3].reshape(3, *data.shape[1:]), s[:3] / np.sqrt(len(data) - 1)

    before = np.abs(lip_gap_per_sigma(*leading(shapes), lm)).max()
    after = np.abs(lip_gap_per_sigma(*leading(neutral), lm)).max()
    assert before > 2.5 and after < 0.5


def test_lip_gaps_are_upper_minus_lower_heights():
    nv = 680
    lm = _lip_landmarks(nv)
    shape = np.zeros((nv, 3))
    shape[lm[[61, 62, 63]], 1] = 2.0
    shape[lm[[67, 66, 65]], 1] = -1.0
    assert np.allclose(lip_gaps(shape, lm), 3.0)
    assert lip_gaps(np.stack([shape, shape]), lm).shape == (2, 3)

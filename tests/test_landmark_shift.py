"""The equicorrelated landmark likelihood: a group's errors share a shift (GroupShift)."""

from __future__ import annotations

import numpy as np
import pytest

from engine.landmarks._noise import GROUPS, GroupShift, LandmarkNoise, group_scales
from engine.objective import Objective, ParameterLayout
from engine.pose._landmark_fit import fit_landmarks

SHARE = group_scales({"jaw": 0.35, "brows": 0.8, "nose": 0.7, "eyes": 0.7, "mouth": 0.55})


def _covariance(sigma: np.ndarray, share: np.ndarray) -> np.ndarray:
    """One coordinate's covariance: per group ``σ² ((1 − ρ) I + ρ 11ᵀ)``."""
    cov = np.zeros((68, 68))
    for idx in GROUPS.values():
        i = np.array(list(idx))
        s, rho = sigma[i], share[i]
        cov[np.ix_(i, i)] = rho[0] * np.outer(s, s)
        cov[i, i] = s ** 2
    return cov


def test_gaussian_cost_is_the_equicorrelated_likelihood():
    """For a Gaussian ρ the profiled cost equals ½ rᵀ Σ⁻¹ r per coordinate, Σ block-equicorrelated."""
    sigma = group_scales({"jaw": 3.0, "brows": 2.5, "nose": 1.5, "eyes": 1.2, "mouth": 1.8})
    shift = GroupShift(1.0 / sigma ** 2, SHARE)
    rng = np.random.default_rng(0)
    r = rng.normal(0, 3.0, (4, 68))
    own, c = shift.split(r)
    cost = 0.5 * (own ** 2 * shift.own_inv_s2).sum(1) + shift.shift_cost(c, np.zeros_like(c))
    exact = 0.5 * np.einsum("pi,ij,pj->p", r, np.linalg.inv(_covariance(sigma, SHARE)), r)
    np.testing.assert_allclose(cost, exact, rtol=1e-10)
    # a shift of a whole group costs far less than independent points would charge; its shape more
    brows = np.array(list(GROUPS["brows"]))
    moved = np.zeros(68)
    moved[brows] = 5.0
    own, c = shift.split(moved)
    shifted = 0.5 * (own ** 2 * shift.own_inv_s2).sum() + shift.shift_cost(c, 0 * c)
    assert shifted < 0.3 * 0.5 * np.sum(moved ** 2 / sigma ** 2)
    bent = np.zeros(68)
    bent[brows] = 5.0 * np.array([1, -1, 1, -1, 1, 1, -1, 1, -1, 1])
    own, c = shift.split(bent)
    assert 0.5 * (own ** 2 * shift.own_inv_s2).sum() + shift.shift_cost(c, 0 * c) > 0.5 * np.sum(bent ** 2 / sigma ** 2)


def test_left_out_points_and_zero_share():
    """A landmark with zero precision does not move its group's shift; zero share is the independent model."""
    inv = np.full(68, 0.25)
    inv[3] = 0.0
    shift = GroupShift(inv, SHARE)
    r = np.random.default_rng(1).normal(size=68)
    r2 = r.copy()
    r2[3] += 100.0
    np.testing.assert_allclose(shift.split(r)[1], shift.split(r2)[1])
    none = GroupShift(inv, np.zeros(68))
    own, c = none.split(r)
    np.testing.assert_array_equal(own, r)
    assert np.all(c == 0) and np.all(none.own_inv_s2 == inv)


@pytest.fixture(scope="module")
def scene(render_face, tiny_model):
    m = tiny_model
    result, cam, light, a, b, rng = render_face(11, 0.5)
    lay = ParameterLayout(m.n_shape, m.n_colour)
    lay.x_init = x = lay.vector(a, b, light)
    lm = cam.project(m.landmark_positions(a))
    return m, result.to_uint8(), lay, cam, x, lm, a


def test_shifted_landmark_term_gradient_and_paths_agree(scene, landmark_paths_agree):
    """With group shifts: analytic gradient = finite differences, the batched energy = the
    gradient path's, and the kernel is not used for it (the two paths agree exactly)."""
    m, img, lay, cam, x, lm, _ = scene
    noisy = lm + np.random.default_rng(2).normal(0, 2.0, lm.shape)
    noisy[list(GROUPS["brows"])] += [3.0, 6.0]
    noise = LandmarkNoise.detected()
    obj = Objective(m, img, lay, cam, noisy, n_points=300, rng=0, landmark_weight=1e-3,
                    landmark_sigma=noise.sigma_px(noisy), landmark_nu=2.0, landmark_shift_share=SHARE)
    xp = x + np.random.default_rng(3).normal(0, 0.002, x.shape) * (lay.upper - lay.lower)
    landmark_paths_agree(obj, xp, x, lay, rtol=0.0)


def test_a_displaced_group_bends_the_landmark_shape_less(scene):
    """Exact landmarks with the brows and the mouth each displaced as a whole (a detector's
    convention): the MAP start with group shifts recovers the face's landmarks better than the
    independent model, which bends the shape to follow them."""
    m, img, lay, cam, x, lm, a = scene
    off = lm.copy()
    size = np.linalg.norm(lm[36] - lm[45])
    off[list(GROUPS["brows"])] += [0.0, 0.08 * size]
    off[list(GROUPS["mouth"])] += [0.0, -0.06 * size]
    sigma = LandmarkNoise.detected().sigma_px(off)
    truth = m.landmark_positions(a)
    errs = {}
    for name, share in (("independent", None), ("shift", SHARE)):
        est = fit_landmarks(off, m, img.shape[:2], sigma_px=sigma, nu=2.0, focal=cam.focal, shift_share=share)
        shape = m.landmark_positions(est.alpha)
        shape = shape - shape.mean(0) + truth.mean(0)
        errs[name] = float(np.sqrt(np.mean(np.sum((shape - truth) ** 2, 1))))
    assert errs["shift"] < 0.5 * errs["independent"]

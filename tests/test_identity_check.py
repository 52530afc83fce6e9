"""Several photos of one person: is every photo of the same person? (issue 8; engine/fitting/_identity_check.py)

The local quadratic model of each photo's energy (the colour Jacobian, Gauss–Newton), the leave-one-out
check built on it, its cut and decision rule, and a fit that leaves a photo of somebody else out.
"""

from __future__ import annotations

import numpy as np
import pytest

from engine.fitting import FitOptions, fit
from engine.fitting._identity_check import (DECISIONS, IDENTITY_ALPHA, fit_own_parameters, identity_cut,
                                            identity_decisions, identity_record, identity_warning)
from engine.objective import MultiLayout, MultiPhotoObjective
from engine.render import Camera, Light, render

FAST = {"population": 30, "generations": 60, "n_points": 1000}


def _rotation(rx, ry, rz):
    from engine.objective import euler_matrices
    return euler_matrices(np.array([rx, ry, rz])) @ np.diag([1.0, -1.0, -1.0])


def _shot(model, alpha, beta, yaw, seed, size=256):
    """A render of ``(α, β)`` turned by ``yaw`` on a noisy background of ``seed`` and its landmark
    vertices projected: ``(image, landmarks)``."""
    cam = Camera(_rotation(0.05, yaw, 0.03), [8.0, -4.0, 950.0], 1300.0 * size / 256, (size - 1) / 2,
                 (size - 1) / 2, size, size)
    light = Light(direction=[0.3, -0.2, -0.93], ambient=[0.5, 0.5, 0.45], diffuse=[0.5, 0.45, 0.45])
    bg = (np.random.default_rng(seed).random((size, size, 3)) * 0.5 + 0.2).astype(np.float32)
    shape = model.shape(alpha)
    img = render(shape, np.clip(model.colour(beta), 0, 1), model.triangles, cam, light, background=bg).to_uint8()
    return img, cam.project(shape[model.landmarks])


def _rms(model, vertices, alpha):
    return float(np.sqrt(np.mean(np.sum((vertices - model.shape(alpha)) ** 2, 1))))


# --------------------------------------------------------------------------- the local quadratic models
@pytest.fixture(scope="module")
def two_photo_objective(tiny_model):
    """A MultiPhotoObjective of two renders of one face (each photo's objective as the pipeline builds
    it) at a perturbed joint vector."""
    from engine.fitting._landmarks import find_landmarks
    from engine.fitting._start import build_objective, initial_pose
    from engine.pose import initial_light

    m, opts = tiny_model, FitOptions(n_points=600)
    a, b = m.sample(np.random.default_rng(7))
    objs = []
    for yaw, seed in ((0.3, 1), (-0.3, 2)):
        img, lm = _shot(m, 0.8 * a, 0.6 * b, yaw, seed)
        marks = find_landmarks(lm, img, opts)
        start = initial_pose(img, m, marks, opts, np.random.default_rng(seed))
        obj = build_objective(m, img, marks, start, opts, np.random.default_rng(seed))
        obj.layout.x_init = obj.layout.clip(initial_light(obj, obj.layout.x_init))
        obj.layout.set("specular", 0.1)
        objs.append(obj)
    layout = MultiLayout.from_layouts([o.layout for o in objs], m.n_shape)
    multi = MultiPhotoObjective(objs, layout, photo_weights=np.array([0.8, 1.2]), unit=1e-4)
    x = layout.x_init + 0.02 * np.random.default_rng(0).standard_normal(layout.size) * layout.free
    return multi, x


@pytest.mark.parametrize("weights", ["none", "robust"])
def test_the_colour_jacobian_is_the_objectives_derivative(two_photo_objective, weights):
    """colour_jacobian: finite differences of the residuals, and Σ 2 r·J / K is the objective's own
    colour gradient (so it differentiates the model the fit evaluates); with per-point weights (the
    robust photo likelihood's) the residuals and Jacobian are √w-weighted, so that still holds."""
    from engine.objective._formation import colour_jacobian

    multi, x = two_photo_objective
    obj = multi.objectives[1]
    xp = multi.layout.photo_vector(x, 1)
    lw, fp = obj.landmark_weight, obj.focal_prior
    obj.landmark_weight, obj.focal_prior = 0.0, None
    if weights == "robust":
        obj.set_point_weights(np.random.default_rng(3).uniform(0.05, 2.0, obj.K))
    try:
        res, valid, J = colour_jacobian(obj, xp)
        _, grad = obj.energy_and_gradient(xp)
        np.testing.assert_allclose(2 * np.einsum("ak,aki->i", res * valid, J) / obj.K, grad, rtol=1e-8, atol=1e-12)
        names = obj.layout.names
        for name in ("alpha_3", "beta_2", "rot_y", "trans_z", "log_focal", "light_azimuth", "diffuse_g", "specular"):
            j = names.index(name)
            h = 1e-6
            xa, xb = xp.copy(), xp.copy()
            xa[j] += h
            xb[j] -= h
            r = [obj.energy_and_gradient(v, _residuals=True)[2] for v in (xa, xb)]     # √w r, as the energy
            fd = (r[0] - r[1]) / (2 * h)
            err = np.abs(fd - J[:, :, j])[:, valid]
            # a step that crosses a pixel edge of the bilinear photo has another slope: most points agree
            assert np.mean(err < 1e-4 * (np.abs(J[:, :, j]).max() + 1e-9)) > 0.98, name
    finally:
        obj.landmark_weight, obj.focal_prior = lw, fp
        obj.set_point_weights(None)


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


# --------------------------------------------------------------------------- the cut and the rule
def test_the_identity_cut_is_the_quantile_of_a_weighted_chi_square():
    """identity_cut: k equal weights give χ²_k's quantile (~1/2 nat per coefficient for many
    coefficients); unequal weights the quantile of Σ w_i Z_i² (checked by simulation)."""
    from scipy.stats import chi2

    assert identity_cut(40) == pytest.approx(chi2.isf(1e-3, 40) / 80, rel=1e-6)
    assert identity_cut(40) == pytest.approx(0.918, abs=0.01)
    assert 0.5 < identity_cut(198) < identity_cut(40)
    assert identity_cut(1, IDENTITY_ALPHA) == pytest.approx(chi2.isf(IDENTITY_ALPHA, 1) / 2, rel=1e-6)
    w = np.r_[np.full(10, 5.0), np.full(50, 0.3), np.full(100, 0.01)]
    q = 2 * len(w) * identity_cut(w, 0.01)
    z = np.random.default_rng(0).standard_normal((200_000, len(w)))
    assert np.mean((z * z) @ w > q) == pytest.approx(0.01, abs=0.0015)


def test_the_three_way_decision():
    """Same at or below the cut, doubtful (kept) between the cut and the strong-evidence threshold,
    and beyond that the photo furthest beyond it (relative to it) left out, the others beyond it
    doubtful; of two photos that disagree the first is the reference. The issue's case — a photo at
    1.02 × its cut — is kept."""
    one = np.ones(3)
    check = {"photos": [0, 1, 2], "ratio": np.array([0.4, 0.3, 0.9]), "ratio_cut": one,
             "ratio_strong": np.full(3, 1.6)}
    assert identity_decisions(check) == (["same", "same", "same"], None)
    assert identity_decisions({**check, "ratio": np.array([0.4, 1.0, 1.02])}) == (["same", "same", "doubtful"], None)
    assert identity_decisions({**check, "ratio": np.array([1.2, 0.3, 1.59])}) == (["doubtful", "same", "doubtful"],
                                                                                  None)
    assert identity_decisions({**check, "ratio": np.array([1.7, 0.3, 3.0])}) == (["doubtful", "same", "left_out"], 2)
    # relative to each photo's own threshold: 2.5 / 2.0 beyond 3.0 / 2.9
    strong = {**check, "ratio": np.array([2.5, 0.3, 3.0]), "ratio_strong": np.array([2.0, 1.6, 2.9])}
    assert identity_decisions(strong) == (["left_out", "same", "doubtful"], 0)
    # a photo that says little about the identity: a cut above 1 (Wilks' one-coefficient excess)
    assert identity_decisions({**check, "ratio": np.array([0.4, 0.3, 3.0]), "ratio_cut": np.array([1.0, 1.0, 4.0]),
                               "ratio_strong": np.array([1.6, 1.6, 5.0])})[0] == ["same", "same", "same"]
    # of two photos that disagree the first is the reference, whichever is beyond
    pair = {"photos": [0, 2], "ratio": np.array([3.0, 0.9]), "ratio_cut": np.ones(2), "ratio_strong": np.full(2, 1.6)}
    assert identity_decisions(pair) == (["doubtful", "left_out"], 2)
    assert set(identity_decisions(strong)[0]) < set(DECISIONS)


def test_each_photos_account_and_warning_say_the_evidence():
    """identity_record: the decision with the statistic, both thresholds, the nats and the photos it
    was compared with; identity_warning names the photo and the evidence, and says what was done."""
    check = {"photos": [0, 1, 2], "ratio": np.array([0.4, 1.2, 2.5]), "ratio_cut": np.ones(3),
             "ratio_strong": np.full(3, 1.6), "nats": np.array([10.0, 30.0, 62.5]), "expected": np.full(3, 25.0)}
    decisions, odd = identity_decisions(check)
    names = ["front.jpg", "left.jpg", "other.jpg"]
    records = [identity_record(check, i, d, names) for i, d in enumerate(decisions)]
    assert records[1] == {"decision": "doubtful", "ratio": 1.2, "cut": 1.0, "strong": 1.6, "nats": 30.0,
                          "expected_nats": 25.0, "compared_with": ["front.jpg", "other.jpg"]}
    assert identity_warning(names[0], records[0]) is None
    doubtful, left = identity_warning(names[1], records[1]), identity_warning(names[2], records[2])
    assert doubtful.startswith("left.jpg may show somebody else") and "kept" in doubtful
    assert "1.20 ×" in doubtful and "cut 1.00" in doubtful and "beyond 1.60" in doubtful
    assert left.startswith("other.jpg may show somebody else") and "left out" in left and "2.50 ×" in left


# --------------------------------------------------------------------------- the check in a fit
def _minimised_identity_check(multi, x_full, photos, opts, rng) -> np.ndarray:
    """The check's reference by minimisation: ``D_p`` from minimisations from the joint fit of
    photo ``p``'s negative log-posterior with its own identity and with the other photos', and of
    the other photos' (:func:`fit_own_parameters`, ``opts.iterations`` each)."""
    head = multi.layout.n_shape + multi.layout.n_colour
    cache: dict[tuple, tuple] = {}

    def fitted(group):
        if group not in cache:
            cache[group] = fit_own_parameters(multi, list(group), x_full, opts, rng)
        return cache[group]

    nats = []
    for p in photos:
        _, own = fitted((p,))
        x_others, _ = fitted(tuple(q for q in photos if q != p))
        _, held = fit_own_parameters(multi, [p], x_full, opts, rng, shared=x_others[:head])
        nats.append(held - own)
    return np.array(nats)


@pytest.fixture(scope="module")
def stranger(tiny_model):
    """Two renders of one face and one of another, fitted together: ``(model, α, images, landmarks,
    result, quadratic check, minimised D_p)``, the checks of the first identity check (on all three
    photos, before the re-run without the stranger drops their objectives)."""
    from engine.fitting import _pipeline

    m = tiny_model
    a, b = m.sample(np.random.default_rng(7))
    a, b = 0.8 * a, 0.6 * b
    a2, b2 = m.sample(np.random.default_rng(11))
    shots = [_shot(m, a, b, 0.35, 1), _shot(m, a, b, -0.35, 2), _shot(m, 0.8 * a2, 0.6 * b2, 0.1, 3)]
    images, marks = [s[0] for s in shots], [s[1] for s in shots]
    seen = {}
    real = _pipeline.identity_check

    def spy(multi, x_full, photos, opts, *args, **kwargs):
        out = real(multi, x_full, photos, opts, *args, **kwargs)
        if "quad" not in seen:
            seen["quad"] = out
            seen["sgd"] = _minimised_identity_check(multi, x_full, photos, FitOptions(
                **{**opts.to_dict(), "iterations": 300, "sgd_points": opts.n_points}), np.random.default_rng(0))
        return out

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(_pipeline, "identity_check", spy)
        res = fit(images, m, landmarks=marks, options=FAST, rng=0)
    return m, a, images, marks, res, seen["quad"], seen["sgd"]


def test_the_quadratic_identity_check_agrees_with_minimisation(stranger):
    """D_p of the local quadratic models against minimisations from the same joint fit (full-batch
    gradient steps: SGD's sampled points would make the reference's differences noise): both put the
    stranger first, the quadratic one far above the others (on real photos the two agree within
    11 % in the median, r = 0.98)."""
    *_, quad, sgd = stranger
    assert quad["photos"] == [0, 1, 2] and quad["k"] > 0
    assert np.argmax(quad["nats"]) == np.argmax(sgd) == 2
    assert quad["nats"][2] > 2 * quad["nats"][:2].max()
    assert np.all(quad["expected"] > 0) and np.all(quad["null_cut"] * quad["k"] > quad["expected"])


def test_a_photo_of_somebody_else_is_left_out_of_the_identity(stranger):
    """The stranger is flagged by the leave-one-out check, named in the warnings, and the identity is
    the one of the two photos without it."""
    m, a, images, marks, res, _, _ = stranger
    assert [pf.outlier for pf in res.views] == [False, False, True]
    assert [pf.index for pf in res.views] == [0, 1, 2] and res.views[2].name == "photo 3"
    assert len(res.warnings) == 1 and res.warnings[0].startswith("photo 3 may show somebody else")
    assert "left out" in res.warnings[0]
    assert res.views[2].score > 1.5 * max(res.views[0].score, res.views[1].score)
    # report.json says each photo's decision with its evidence: the stranger's from the check of all
    # three, beyond its strong threshold; the pair's from the re-run's check of the two of them
    from engine.output import make_report

    photos = make_report(res, m)["photos"]
    assert [p["identity"]["decision"] for p in photos] == ["same", "same", "left_out"]
    odd = photos[2]["identity"]
    assert odd["ratio"] > odd["strong"] >= odd["cut"] >= 1.0 and odd["compared_with"] == ["photo 1", "photo 2"]
    assert odd["ratio"] == pytest.approx(odd["nats"] / odd["expected_nats"])
    assert photos[2]["energy_parts"]["identity_ratio_strong"] == odd["strong"] and photos[2]["outlier"]
    assert [p["identity"]["compared_with"] for p in photos[:2]] == [["photo 2"], ["photo 1"]]
    assert all(p["identity"]["ratio"] <= p["identity"]["cut"] for p in photos[:2])
    # the stranger no longer pulls the identity: it is the fit of the two photos without it
    pair = fit(images[:2], m, landmarks=marks[:2], options=FAST, rng=0)
    assert pair.warnings == []
    assert np.allclose(res.alpha, pair.alpha) and np.allclose(res.beta, pair.beta)
    assert _rms(m, m.shape(res.alpha), a) < 0.5 * _rms(m, m.shape_mean, a)
    # its own camera is still fitted to its photo (for its overlay), with the shared identity
    assert np.mean(res.views[2].landmark_residuals_px) < 5.0


def test_the_same_persons_photos_stay_in(tiny_model):
    """Pairs of renders of one face, four faces: none is left out; the check's ratio is D / E0,
    its cut at least 1 (and at least Wilks' one-coefficient excess in nats) and its strong threshold
    the null's own quantile in the ratio's units (at least the cut)."""
    m = tiny_model
    for seed in range(4):
        a, b = m.sample(np.random.default_rng(100 + seed))
        shots = [_shot(m, 0.8 * a, 0.6 * b, 0.35, 1), _shot(m, 0.8 * a, 0.6 * b, -0.35, 2)]
        res = fit([s[0] for s in shots], m, landmarks=[s[1] for s in shots], options=FAST, rng=0)
        assert res.warnings == [] and not any(pf.outlier for pf in res.views)
        for pf in res.views:
            e = pf.energy_parts
            assert e["identity_ratio"] == pytest.approx(e["identity_nats"] / e["identity_expected_nats"])
            assert e["identity_ratio_cut"] >= 1.0
            assert e["identity_ratio_cut"] * e["identity_expected_nats"] >= identity_cut(1, IDENTITY_ALPHA) - 1e-9
            assert e["identity_ratio"] < 1.0
            assert e["identity_ratio_strong"] == pytest.approx(
                max(e["identity_ratio_cut"], e["identity_null_cut_nats"] / e["identity_expected_nats"]))
            assert pf.identity["decision"] == "same" and pf.identity["strong"] == e["identity_ratio_strong"]


def test_a_doubtful_photo_is_kept_with_a_warning(tiny_model):
    """A photo between its cut and its strong-evidence threshold (here the check's statistic of the
    second photo set there) stays in the shared identity — the fit is the one of both photos —
    and a warning names it with its evidence; report.json says ``doubtful``."""
    from engine.fitting import _pipeline
    from engine.output import make_report

    m = tiny_model
    a, b = m.sample(np.random.default_rng(100))
    shots = [_shot(m, 0.8 * a, 0.6 * b, 0.35, 1), _shot(m, 0.8 * a, 0.6 * b, -0.35, 2)]
    images, marks = [s[0] for s in shots], [s[1] for s in shots]
    real = _pipeline.identity_check

    def doubtful(*args, **kwargs):
        out = real(*args, **kwargs)
        ratio = out["ratio"].copy()
        ratio[1] = 0.5 * (out["ratio_cut"][1] + out["ratio_strong"][1])
        return {**out, "ratio": ratio}

    plain = fit(images, m, landmarks=marks, options=FAST, rng=0)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(_pipeline, "identity_check", doubtful)
        res = fit(images, m, landmarks=marks, options=FAST, rng=0)
    assert np.array_equal(res.alpha, plain.alpha) and not any(pf.outlier for pf in res.views)
    assert [pf.identity["decision"] for pf in res.views] == ["same", "doubtful"]
    assert len(res.warnings) == 1 and res.warnings[0].startswith("photo 2 may show somebody else")
    assert "kept" in res.warnings[0] and f"{res.views[1].identity['ratio']:.2f} ×" in res.warnings[0]
    photos = make_report(res, m)["photos"]
    assert [p["identity"]["decision"] for p in photos] == ["same", "doubtful"]
    assert photos[1]["identity"]["cut"] < photos[1]["identity"]["ratio"] < photos[1]["identity"]["strong"]

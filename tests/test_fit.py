"""engine.fit: the one fitting API (GA and SGD), on photos rendered from the tiny model."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from engine.fitting import FitError, FitOptions, FitProgress, FitResult, fit
from engine.render import Camera, Light, render

FAST = {"population": 30, "generations": 60, "iterations": 300, "n_points": 1000}


def _rotation(rx, ry, rz):
    from engine.objective import euler_matrices
    return euler_matrices(np.array([rx, ry, rz])) @ np.diag([1.0, -1.0, -1.0])


@pytest.fixture(scope="module")
def photo(tiny_model):
    m = tiny_model
    rng = np.random.default_rng(7)
    a, b = m.sample(rng)
    a, b = 0.8 * a, 0.6 * b
    cam = Camera(_rotation(0.05, 0.25, 0.03), [8.0, -4.0, 950.0], 1300.0, 127.5, 127.5, 256, 256)
    light = Light(direction=[0.3, -0.2, -0.93], ambient=[0.5, 0.5, 0.45], diffuse=[0.5, 0.45, 0.45])
    bg = (np.random.default_rng(1).random((256, 256, 3)) * 0.5 + 0.2).astype(np.float32)
    img = render(m.shape(a), np.clip(m.colour(b), 0, 1), m.triangles, cam, light, background=bg).to_uint8()
    lm = cam.project(m.landmark_positions(a))
    return img, lm, a, b, cam


def _shape_rms(model, vertices, alpha):
    return float(np.sqrt(np.mean(np.sum((vertices - model.shape(alpha)) ** 2, 1))))


def test_options_validation():
    with pytest.raises(ValueError, match="populaton"):
        FitOptions.from_dict({"populaton": 10})
    with pytest.raises(ValueError, match="generations"):
        FitOptions.from_dict({"generations": 0})
    with pytest.raises(ValueError, match="init"):
        FitOptions(init="sideways")
    with pytest.raises(ValueError, match="point_sampling"):       # a retired option is unknown
        FitOptions.from_dict({"point_sampling": "grid"})
    with pytest.raises(ValueError, match="max_pixels"):
        FitOptions(max_pixels=0)
    with pytest.raises(ValueError, match="landmark_convention"):
        FitOptions(landmark_convention="4d")
    opts = FitOptions.from_dict({"population": 12, "blur": [1.0]})
    assert opts.population == 12 and opts.blur == (1.0,)
    assert FitOptions.from_dict(opts.to_dict()) == opts


@pytest.mark.parametrize("method", ["ga", "sgd"])
def test_fit_recovers_rendered_face(tiny_model, photo, method):
    img, lm, a, b, cam = photo
    # 120 generations: the weights are re-estimated between the stages (EM), and 60 left one seed short
    res = fit(img, tiny_model, method=method, landmarks=lm, options={**FAST, "generations": 120}, rng=0)
    assert isinstance(res, FitResult)
    mean_err = _shape_rms(tiny_model, tiny_model.shape_mean, a)
    err = _shape_rms(tiny_model, res.vertices, a)
    # well under the mean face's error; not tighter: the GA's path (and so its end point) differs
    # in the last bits between CPUs, and seeds 0–4 spread over 0.38–0.50 of it on one of them
    assert err < 0.55 * mean_err, (err, mean_err)
    assert np.corrcoef(res.alpha[:5], a[:5])[0, 1] > 0.9
    assert np.mean(res.landmark_residuals_px) < 1.5
    # the pose: the model's landmark vertices land where the camera put them
    assert np.abs(res.camera.project(tiny_model.landmark_positions(a)) - lm).mean() < 2.0
    assert res.energy_history.ndim == 1 and len(res.energy_history) > 10
    h = {k: np.asarray(v) for k, v in res.history.items()}
    if method == "ga":       # elitism: within a stage (blur and weights change between them) E never rises
        for s in np.unique(h["stage"]):
            e = h["best"][h["stage"] == s]
            assert len(e) > 1 and np.all(np.diff(e) <= 0), s
    else:                    # SGD's monitored (full) energy: down in the first stage; later stages start
        # at the optimum, where a point or two flipping visibility (PENALTY / K each) is all that moves it
        from engine.fitting._start import PENALTY

        flips = 3 * PENALTY / FAST["n_points"]
        for s in np.unique(h["stage"]):
            e = h["monitored"][(h["stage"] == s) & np.isfinite(h["monitored"])]
            assert len(e) > 2 and (e[-1] < e[0] if s == 0 else e[-1] < e[0] + flips), (s, e[0], e[-1])
    assert res.evaluations > 0 and res.seconds > 0 and "optimise" in res.timings
    assert res.vertices.shape == (tiny_model.n_vertices, 3)
    assert res.colours.min() >= 0 and res.colours.max() <= 1
    mesh = res.to_trimesh(tiny_model)
    assert len(mesh.faces) == tiny_model.n_triangles


def test_fit_is_deterministic_and_the_callback_can_stop(tiny_model, photo):
    img, lm, *_ = photo
    opts = dict(FAST, generations=20)
    r1 = fit(img, tiny_model, method="ga", landmarks=lm, options=opts, rng=3)
    r2 = fit(img, tiny_model, method="ga", landmarks=lm, options=opts, rng=3)
    np.testing.assert_array_equal(r1.alpha, r2.alpha)
    assert r1.energy == r2.energy
    seen: list[FitProgress] = []

    def stop_early(p: FitProgress):
        seen.append(p)
        return p.iteration >= 5

    r3 = fit(img, tiny_model, method="ga", landmarks=lm, options=FAST, rng=3, callback=stop_early)
    assert r3.stopped and 5 <= seen[-1].iteration < 10
    assert 0 < seen[-1].fraction < 0.2 and seen[-1].method == "ga"
    assert r3.evaluations < r1.evaluations * 2


def test_photo_only_setting_runs(tiny_model, photo):
    img, lm, a, *_ = photo
    res = fit(img, tiny_model, method="ga", landmarks=None, options=dict(FAST, generations=20), rng=0)
    assert res.landmarks2d_input is None
    assert np.isnan(res.landmark_residuals_px).all()
    assert np.isfinite(res.energy)
    assert res.landmarks2d_fitted.shape == (68, 2)


@pytest.mark.parametrize("method", ["ga", "sgd"])
def test_no_shape_components_fits_the_mean_shape(tiny_model, photo, method):
    """``n_shape=0``: pose, light and colour only, on the model's mean shape (a fixed-shape fit)."""
    img, lm, *_ = photo
    assert tiny_model.shape(np.zeros(0)).shape == tiny_model.shape_mean.shape
    res = fit(img, tiny_model, method=method, landmarks=lm, options=dict(FAST, n_shape=0, generations=10,
                                                                        iterations=50), rng=0)
    assert res.alpha.shape == (0,)
    np.testing.assert_allclose(res.vertices, tiny_model.shape_mean, atol=1e-5)
    assert np.isfinite(res.energy) and np.nanmedian(res.landmark_residuals_px) < 10


def test_random_initialisation_does_not_diverge(tiny_model, photo):
    img, lm, a, *_ = photo
    res = fit(img, tiny_model, method="sgd", landmarks=lm, options=dict(FAST, init="random"), rng=1)
    assert np.isfinite(res.energy) and np.all(np.abs(res.alpha) <= 3)
    assert res.energy_history[-1] < res.energy_history[0]


def test_bad_input_gives_clear_errors(tiny_model, photo):
    img, lm, *_ = photo
    with pytest.raises(FitError, match="uint8"):
        fit(img.astype(np.float32), tiny_model, landmarks=lm)
    with pytest.raises(FitError, match="RGB"):
        fit(img[..., 0], tiny_model, landmarks=lm)
    with pytest.raises(FitError, match="method"):
        fit(img, tiny_model, method="annealing", landmarks=lm)
    with pytest.raises(ValueError):
        fit(img, tiny_model, landmarks=lm[:10])


def test_fit_result_has_the_interface_fields(tiny_model, photo):
    """The shared face in FitResult, each photo's pose, light and landmarks in its PhotoFit, and the
    single-photo accessors are the first view's."""
    from engine.fitting import PhotoFit

    shared = {f.name for f in dataclasses.fields(FitResult)}
    assert {"method", "alpha", "beta", "colours", "energy", "energy_history", "history", "evaluations",
            "seconds", "timings", "options", "stopped", "optimizer_result", "views", "warnings",
            "consistency"} <= shared
    per_photo = {f.name for f in dataclasses.fields(PhotoFit)}
    assert {"index", "name", "camera", "light", "vertices", "expression", "landmarks2d_input",
            "landmarks2d_fitted", "landmark_residuals_px", "noise", "energy"} <= per_photo
    img, lm, *_ = photo
    res = fit(img, tiny_model, landmarks=lm, options=dict(FAST, generations=4, population=8), rng=0)
    assert res.n_photos == 1 and len(res.views) == 1 and isinstance(res.views[0], PhotoFit)
    view = res.views[0]
    for name in ("camera", "light", "vertices", "expression", "landmarks2d_input", "landmarks2d_fitted",
                 "landmark_residuals_px"):
        assert getattr(res, name) is getattr(view, name), name


def test_bad_ga_options_fail_before_the_landmarks_are_detected(tiny_model, photo, monkeypatch):
    import engine.landmarks

    img, *_ = photo

    def detector_must_not_run(image):
        raise AssertionError("detection ran before the options were checked")

    monkeypatch.setattr(engine.landmarks, "detect_face", detector_must_not_run)
    with pytest.raises(ValueError, match="coarse_points"):
        fit(img, tiny_model, landmarks="detect", options=dict(FAST, ga={"coarse_points": 10}))
    with pytest.raises(ValueError, match="option ga: unknown or reserved key.*'generations'"):
        fit(img, tiny_model, landmarks="detect", options=dict(FAST, ga={"generations": 5}))
    with pytest.raises(ValueError, match="option sgd: unknown or reserved key.*'step'"):
        FitOptions(sgd={"step": 0.1})
    with pytest.raises(FitError, match="method"):
        fit(img, tiny_model, method="annealing", landmarks="detect")


def test_landmarks_source_is_recorded(tiny_model, photo, monkeypatch):
    import engine.landmarks

    img, lm, *_ = photo
    opts = dict(FAST, generations=4, population=8, blur=[0.0])
    assert fit(img, tiny_model, landmarks=lm, options=opts, rng=0).landmarks_source == "given"
    assert fit(img, tiny_model, landmarks=None, options=opts, rng=0).landmarks_source is None
    box = np.array([[60.0, 60, 190, 190]])
    monkeypatch.setattr(engine.landmarks, "detect_face", lambda image: engine.landmarks.FaceDetection(
        points=lm + 0.25, boxes=box, scores=np.ones(1), detector="hog"))
    detected = fit(img, tiny_model, landmarks="detect", options=opts, rng=0)
    assert detected.landmarks_source == "detected"
    np.testing.assert_allclose(detected.landmarks2d_input, lm + 0.25)
    assert detected.views[0].faces["count"] == 1 and detected.warnings == []


@pytest.mark.parametrize("landmarks", ["given", None])
def test_step_timings_do_not_overlap(tiny_model, photo, landmarks):
    img, lm, *_ = photo
    res = fit(img, tiny_model, landmarks=lm if landmarks else None,
              options=dict(FAST, generations=4, population=8), rng=0)
    steps = ("landmarks", "pose", "objective", "light", "optimise")
    assert set(steps) <= set(res.timings)
    # photo only, the pose search used to be counted in "pose" and again in "light"
    assert sum(res.timings[k] for k in steps) <= res.timings["total"]
    assert res.timings["light"] < res.timings["pose"] or landmarks


def test_stopped_is_the_callback_stop_not_the_time_limit(tiny_model, photo):
    from engine.optimise import STATUS_CALLBACK, STATUS_TIME_LIMIT

    img, lm, *_ = photo
    timed = fit(img, tiny_model, landmarks=lm, options=dict(FAST, generations=10 ** 5, time_limit=0.3), rng=0)
    assert timed.optimizer_result.status == STATUS_TIME_LIMIT and not timed.stopped
    assert timed.history["stage"][-1] == len(FitOptions().blur) - 1     # every stage ran, ending on the sharp photo
    stopped = fit(img, tiny_model, landmarks=lm, options=FAST, rng=0, callback=lambda p: p.iteration >= 3)
    assert stopped.optimizer_result.status == STATUS_CALLBACK and stopped.stopped


def test_ga_stages_share_one_solver(tiny_model, photo, monkeypatch):
    import engine.fitting._stages as stages

    made = []
    original = stages.GeneticOptimizer

    class Counting(original):
        def __init__(self, *args, **kwargs):
            made.append(self)
            super().__init__(*args, **kwargs)

    monkeypatch.setattr(stages, "GeneticOptimizer", Counting)
    img, lm, *_ = photo
    res = fit(img, tiny_model, landmarks=lm, options=dict(FAST, generations=20, blur=[3.0, 1.0, 0.0]), rng=0)
    assert len(made) == 1
    assert np.array_equal(np.unique(res.history["stage"]), [0, 1, 2])
    assert len(res.energy_history) == 20


def test_fit_recovers_an_expression(photo):
    """A face rendered with an open jaw: identity and expression fitted together recover the
    expression, and the face comes out closer than a fit without the expression space."""
    from engine.model import synthetic_model

    m = synthetic_model(n_expression=4)
    img0, lm0, a, b, cam = photo
    e_true = np.array([1.5, 0.0, 0.0, 0.0])
    light = Light(direction=[0.3, -0.2, -0.93], ambient=[0.5, 0.5, 0.45], diffuse=[0.5, 0.45, 0.45])
    bg = (np.random.default_rng(1).random((256, 256, 3)) * 0.5 + 0.2).astype(np.float32)
    truth = m.shape(a, e_true)
    img = render(truth, np.clip(m.colour(b), 0, 1), m.triangles, cam, light, background=bg).to_uint8()
    lm = cam.project(truth[m.landmarks])
    with_e = fit(img, m, landmarks=lm, options=FAST, rng=0)
    without = fit(img, m, landmarks=lm, options={**FAST, "expressions": False}, rng=0)
    assert with_e.expression.shape == (4,) and without.expression.shape == (0,)
    assert with_e.expression_names == m.expression_names
    assert abs(with_e.expression[0] - e_true[0]) < 0.5, with_e.expression
    rms = lambda v: float(np.sqrt(np.mean(np.sum((v - truth) ** 2, 1))))  # noqa: E731
    assert rms(with_e.vertices) < 0.8 * rms(without.vertices)
    # the identity alone (neutral.glb) is the mesh without the expression displacement
    np.testing.assert_allclose(m.shape(with_e.alpha, with_e.expression), with_e.vertices, atol=1e-4)


TWO_FACES = dict(FAST, generations=2, population=8)


def test_a_photo_with_two_faces_warns_and_reports_the_faces(tiny_model, two_faces):
    from engine.landmarks import detect_face
    from engine.output import make_report

    image = two_faces["image"]
    box = detect_face(image).box
    res = fit(image, tiny_model, landmarks="detect", options=TWO_FACES, rng=0, names=["pair.png"])
    words = ", ".join(str(int(round(v))) for v in box)
    assert res.warnings[0].startswith(f"photo 1 (pair.png): 2 faces found; fitted the largest, box [{words}] px")
    assert len(res.warnings) == 1
    faces = res.views[0].faces
    assert faces["count"] == 2 and faces["detector"] == "hog"
    np.testing.assert_array_equal(faces["box_used"], box)
    np.testing.assert_array_equal(faces["boxes"][0], box)
    doc = make_report(res, tiny_model)
    assert doc["warnings"] == res.warnings
    entry = doc["photos"][0]["faces"]
    assert entry["count"] == 2 and entry["box_used"] == box.tolist() and len(entry["boxes"]) == 2
    assert entry["detector"] == "hog" and len(entry["scores"]) == 2
    # the default names: "photo 1" alone
    assert fit(image, tiny_model, options=TWO_FACES, rng=0).warnings[0].startswith("photo 1: 2 faces found")


def test_one_face_or_given_landmarks_give_no_faces_warning(tiny_model, two_faces):
    from engine.output import make_report

    one = fit(two_faces["single"], tiny_model, landmarks="detect", options=TWO_FACES, rng=0)
    assert one.warnings == [] and one.views[0].faces["count"] == 1
    given = fit(two_faces["image"], tiny_model, landmarks=two_faces["pts"], options=TWO_FACES, rng=0)
    assert given.warnings == [] and given.views[0].faces is None      # no detection ran
    assert make_report(given, tiny_model)["photos"][0]["faces"] is None


def test_face_boxes_are_in_the_photos_own_pixels(tiny_model, two_faces):
    from engine.landmarks import detect_face

    big = np.repeat(np.repeat(two_faces["image"], 2, axis=0), 2, axis=1)     # fitted at half size: the pair again
    res = fit(big, tiny_model, options=dict(TWO_FACES, max_pixels=big.shape[0] * big.shape[1] // 4), rng=0)
    assert res.views[0].noise["fitted_at_scale"] == 0.5
    at_half = detect_face(two_faces["image"]).boxes
    faces = res.views[0].faces
    np.testing.assert_allclose(faces["boxes"], (at_half + 0.5) * 2 - 0.5)
    np.testing.assert_allclose(faces["box_used"], (at_half[0] + 0.5) * 2 - 0.5)
    words = ", ".join(str(int(round(v))) for v in faces["box_used"])
    assert f"2 faces found; fitted the largest, box [{words}] px" in res.warnings[0]

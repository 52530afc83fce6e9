"""Photos of one moment (``FitOptions.same_moment``: a stereo pair, a camera rig): one expression for all
(the layout's shared block, the joint landmark start), the photos compared with each other through the
shape (:class:`engine.objective.PhotoConsistency`), the colour terms weighed down where the photos share a
residual (engine/fitting/_one_moment.py, _robust.py), and what a fit reports of them (``result.consistency``)."""

from __future__ import annotations

import numpy as np
import pytest

from engine.objective import (MultiLayout, MultiPhotoObjective, Objective, ParameterLayout, PhotoConsistency,
                              euler_matrices)
from engine.render import Camera, Light, render

YAWS = (0.35, -0.35)


def _camera(yaw: float) -> Camera:
    R = euler_matrices(np.array([0.04, yaw, 0.0])) @ np.diag([1.0, -1.0, -1.0])
    return Camera(R, R @ np.array([0.0, 0.0, -30.0]) + [0.0, 0.0, 900.0], 1200.0, 127.5, 127.5, 256, 256)


def _light(cam: Camera) -> Light:
    """One light for both photos, fixed in the face's frame (so given in each camera's frame); matte,
    so a point has the same colour from both cameras."""
    d = np.array([0.3, 0.35, 1.0])
    return Light(direction=cam.R @ (d / np.linalg.norm(d)), ambient=[0.5, 0.5, 0.5], diffuse=[0.5, 0.5, 0.5])


def _moment(model, alpha, beta, paint=None, noise=0.0):
    """Two photos of one moment: ``(images, cameras, lights)``; ``paint``: per-vertex albedo factors
    (a texture the colour model cannot explain, on the face in both photos); ``noise``: each photo's
    own sensor noise (s.d., of [0, 1])."""
    colour = np.clip(model.colour(beta), 0, 1)
    if paint is not None:
        colour = colour * paint[:, None]
    shape = model.shape(alpha)
    images, cams, lights = [], [], []
    for yaw in YAWS:
        cam = _camera(yaw)
        light = _light(cam)
        img = render(shape, colour, model.triangles, cam, light, background=(0.3, 0.3, 0.35)).image
        img = img + noise * np.random.default_rng(int(1000 * (yaw + 1))).standard_normal(img.shape)
        images.append(np.round(np.clip(img, 0, 1) * 255).astype(np.uint8))
        cams.append(cam)
        lights.append(light)
    return images, cams, lights


def _objectives(model, alpha, beta, shots, n_points, landmarks=False):
    """Each photo's objective built on its true camera (so the true vector has ρ offsets 0), blur 1 px."""
    objs = []
    for img, cam, light, seed in zip(*shots, (1, 2, 3)):
        lay = ParameterLayout(model.n_shape, model.n_colour)
        lay.x_init = lay.vector(alpha, beta, light)
        marks = cam.project(model.landmark_positions(alpha)) if landmarks else None
        obj = Objective(model, img, lay, cam, marks, n_points=n_points, rng=seed)
        obj.set_blur(1.0)
        objs.append(obj)
    return objs


def _painted_face(model):
    """A face and a dark, speckled paint on its lower face (per vertex): ``(α, β, painted, factors)``."""
    rng = np.random.default_rng(5)
    a, b = model.sample(rng)
    painted = model.shape_mean[:, 1] < -20
    return 0.8 * a, 0.5 * b, painted, np.where(painted, 0.35 + 0.5 * rng.random(model.n_vertices), 1.0)


@pytest.fixture(scope="module")
def true_pair(tiny_model):
    """Both photos' objectives built on their true cameras, so the true vector has ρ offsets 0."""
    m = tiny_model
    a, b = m.sample(np.random.default_rng(3))
    a, b = 0.8 * a, 0.6 * b
    objs = _objectives(m, a, b, _moment(m, a, b), 800, landmarks=True)
    term = PhotoConsistency(objs[0], objs[1], n_points=400, rng=0)
    assert term.resample(objs[0].layout.x_init, objs[1].layout.x_init) == 400
    return term, objs


def test_the_surface_looks_the_same_to_both_cameras_at_the_truth(true_pair, tiny_model):
    """At the true shape and cameras the two photos agree (bilinear sampling of a render's pixels, and
    the few points at photo b's silhouette, are all that differs); a wrong shape, or one camera
    turned, puts the points on other pixels."""
    term, (oa, ob) = true_pair
    xa, xb = oa.layout.x_init, ob.layout.x_init
    e_true = term.energy_full(xa[None], xb[None])[0]
    wrong = xa.copy()
    wrong[:4] += 1.0                       # a different face (1 σ on four identity components)
    e_shape = term.energy_full(wrong[None], xb[None])[0]
    moved = xb.copy()
    moved[ob.layout.rho0 + 1] += 0.05      # photo b's camera turned by 2.9°
    e_pose = term.energy_full(xa[None], moved[None])[0]
    assert e_true < 0.25 * e_shape and e_true < 0.5 * e_pose, (e_true, e_shape, e_pose)
    u, v, r, valid, _ = term.residuals_and_jacobian(xa, xb)
    assert np.median(np.sum(r[:, valid] ** 2, 0)) < 1e-4          # most points: the same colour


def test_the_points_are_seen_by_both_cameras(true_pair):
    """Every point projects into photo b, facing it; none lies in the mouth's cavity."""
    term, (oa, ob) = true_pair
    xa, xb = oa.layout.x_init, ob.layout.x_init
    cam = ob.camera_for(xb)
    S = term.s_mean + np.tensordot(xa[:term.ns], term.s_basis, 1)        # about the pivot
    world = S.T + oa.pivot
    uv = cam.project(world)
    assert np.all((uv >= 0) & (uv <= 255))
    # a point behind another part of the face would be nearer the z-buffer's far side: none is
    assert np.all(cam.to_camera(world)[:, 2] > 0)


def test_the_gradient_is_the_energys_derivative(true_pair):
    """Analytic gradient (shape block, both photos' pose and focal) against central differences, and
    the Jacobian's Σ 2 r·J / M is the shape gradient."""
    term, (oa, ob) = true_pair
    rng = np.random.default_rng(5)
    xa, xb = oa.layout.x_init.copy(), ob.layout.x_init.copy()
    xa[:term.ns] += 0.1 * rng.standard_normal(term.ns)
    xb[:term.ns] = xa[:term.ns]
    xa[oa.layout.rho0:oa.layout.rho0 + 7] += 0.01 * rng.standard_normal(7)
    xb[ob.layout.rho0:ob.layout.rho0 + 7] += 0.01 * rng.standard_normal(7)
    term.use_kernel = False
    try:
        e, g_shape, g_a, g_b = term.energy_and_gradient(xa, xb)
        assert e == pytest.approx(term.energy_full(xa[None], xb[None])[0], rel=1e-12)
        h = 1e-6

        def fd(which, j):
            da, db = np.zeros_like(xa), np.zeros_like(xb)
            if which in ("shape", "a"):
                da[j] = h
            if which in ("shape", "b"):
                db[j] = h
            hi = term.energy_full((xa + da)[None], (xb + db)[None])[0]
            lo = term.energy_full((xa - da)[None], (xb - db)[None])[0]
            return (hi - lo) / (2 * h)

        for j in range(0, term.ns, 3):
            assert fd("shape", j) == pytest.approx(g_shape[j], rel=1e-4, abs=1e-9), j
        for j in range(7):                       # rotation, translation, focal of each photo
            assert fd("a", oa.layout.rho0 + j) == pytest.approx(g_a[j], rel=1e-4, abs=1e-9), ("a", j)
            assert fd("b", ob.layout.rho0 + j) == pytest.approx(g_b[j], rel=1e-4, abs=1e-9), ("b", j)
        u, v, r, valid, J = term.residuals_and_jacobian(xa, xb)
        np.testing.assert_allclose(2 * np.einsum("ck,ckn->n", r, J) / term.M, g_shape, rtol=1e-8, atol=1e-12)
    finally:
        term.use_kernel = True


def test_the_compiled_loop_is_the_numpy_path(true_pair):
    term, (oa, ob) = true_pair
    rng = np.random.default_rng(2)
    Xa = oa.layout.x_init + 0.05 * rng.standard_normal((40, oa.layout.size)) * oa.layout.free
    Xb = ob.layout.x_init + 0.05 * rng.standard_normal((40, ob.layout.size)) * ob.layout.free
    Xb[:, :term.ns] = Xa[:, :term.ns]
    Xa[0, oa.layout.rho0 + 3] += 500.0            # one member off the image: the penalty
    term.use_kernel = False
    try:
        numpy_path = term.energy_full(Xa, Xb)
    finally:
        term.use_kernel = True
    compiled = term.energy_full(Xa, Xb)
    np.testing.assert_allclose(compiled, numpy_path, rtol=1e-10)
    assert compiled[0] == pytest.approx(term.penalty)


def test_no_common_points_switches_the_comparison_off(true_pair):
    """A camera that sees none of photo a's points (turned away): no points, energy 0."""
    term, (oa, ob) = true_pair
    other = PhotoConsistency(oa, ob, n_points=100, rng=0)
    xb = ob.layout.x_init.copy()
    xb[ob.layout.rho0 + 3] += 2000.0              # photo b's face far outside its image
    assert other.resample(oa.layout.x_init, xb) == 0
    assert other.energy_full(oa.layout.x_init[None], xb[None])[0] == 0.0
    e, g, ga, gb = other.energy_and_gradient(oa.layout.x_init, xb)
    assert e == 0.0 and not g.any() and not ga.any() and not gb.any()


def test_options_are_validated():
    from engine.fitting import FitOptions

    assert FitOptions().same_moment is False                     # photos of one person at different times
    with pytest.raises(ValueError, match="same_moment"):
        FitOptions(same_moment="yes").validate()


# --------------------------------------------------------------------------- one expression for all
FAST = {"population": 30, "generations": 60, "n_points": 1000, "same_moment": True}


def test_a_shared_expression_layout_has_one_expression_block():
    ns, ne, nc = 20, 4, 20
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


@pytest.fixture(scope="module")
def expressive():
    from engine.model import synthetic_model

    m = synthetic_model(n_expression=4)
    a, b = m.sample(np.random.default_rng(7))
    return m, 0.8 * a, 0.6 * b


def _expression_shots(model, alpha, beta, expression):
    """Two renders of one face with one expression, turned ±0.3 rad, and their landmark vertices
    projected: ``(images, landmarks)``."""
    shape = model.shape(alpha, expression)
    images, marks = [], []
    for yaw, seed in ((0.3, 1), (-0.3, 2)):
        R = euler_matrices(np.array([0.05, yaw, 0.03])) @ np.diag([1.0, -1.0, -1.0])
        cam = Camera(R, [8.0, -4.0, 950.0], 1300.0, 127.5, 127.5, 256, 256)
        light = Light(direction=[0.3, -0.2, -0.93], ambient=[0.5, 0.5, 0.45], diffuse=[0.5, 0.45, 0.45])
        bg = (np.random.default_rng(seed).random((256, 256, 3)) * 0.5 + 0.2).astype(np.float32)
        images.append(render(shape, np.clip(model.colour(beta), 0, 1), model.triangles, cam, light,
                             background=bg).to_uint8())
        marks.append(cam.project(shape[model.landmarks]))
    return images, marks


def test_the_joint_landmark_start_with_one_expression(expressive):
    """Photos of one moment: the linear start solves for one expression with the identity, so
    both photos start from the same one (and near the rendered jaw opening)."""
    from engine.fitting import FitOptions
    from engine.fitting._expression import fit_view
    from engine.fitting._landmarks import find_landmarks
    from engine.fitting._pipeline import joint_start
    from engine.fitting._start import initial_pose

    m, a, b = expressive
    opts = FitOptions()
    view = fit_view(m, m.n_shape, True)
    images, lms = _expression_shots(m, a, b, np.array([1.5, 0.0, 0.0, 0.0]))
    marks = [find_landmarks(lm, img, opts) for img, lm in zip(images, lms)]
    starts = [initial_pose(img, view, mk, opts, np.random.default_rng(seed))
              for img, mk, seed in zip(images, marks, (1, 2))]
    own = joint_start(view, marks, starts, False)
    one = joint_start(view, marks, starts, True)
    ns = m.n_shape
    np.testing.assert_array_equal(one[0].alpha, one[1].alpha)
    np.testing.assert_array_equal(own[0].alpha[:ns], own[1].alpha[:ns])       # one identity either way
    assert not np.array_equal(own[0].alpha[ns:], own[1].alpha[ns:])
    e = view.model_expression(one[0].alpha[ns:])
    assert abs(e[0] - 1.5) < 0.6, e


def test_photos_of_one_moment_share_one_expression(expressive):
    """``same_moment``: two views of one instant, the jaw open in both. The expression joins the
    shared block (one set of coefficients, no per-photo ones), every photo reports it, and it is
    recovered; the photos are compared with each other."""
    from engine.fitting import fit

    m, a, b = expressive
    e = np.array([1.5, 0.0, 0.0, 0.0])
    images, marks = _expression_shots(m, a, b, e)
    res = fit(images, m, landmarks=marks, options={**FAST, "generations": 120}, rng=0)
    assert res.alpha.shape == (m.n_shape,)
    got = [pf.expression for pf in res.views]
    np.testing.assert_array_equal(got[0], got[1])
    assert abs(got[0][0] - 1.5) < 0.5, got
    for pf in res.views:
        np.testing.assert_allclose(pf.vertices, m.shape(res.alpha, got[0]), atol=1e-3)
    assert res.options["same_moment"] is True
    assert [rep["photos"] for rep in res.consistency["consistency"]] == [[1, 2]]
    assert "colour" not in res.timings          # photos of one moment start from the mean colour


# --------------------------------------------------------------------------- fits of one moment
@pytest.fixture(scope="module")
def moment_fit(tiny_model):
    """A default fit of two photos of one moment: ``(model, images, landmarks, result)``."""
    from engine.fitting import fit

    m = tiny_model
    a, b = m.sample(np.random.default_rng(4))
    images, cams, _ = _moment(m, 0.7 * a, 0.6 * b)
    marks = [cam.project(m.landmark_positions(0.7 * a)) for cam in cams]
    return m, images, marks, fit(images, m, landmarks=marks, options=FAST, rng=0)


def test_a_fit_of_one_moment_reports_its_comparison(moment_fit):
    """The comparison's figures are in ``result.consistency``; photos of different moments have none.
    A model without an expression space (the tiny one) has them too."""
    from engine.fitting import fit

    m, images, marks, res = moment_fit
    (rep,) = res.consistency["consistency"]
    assert rep["photos"] == [1, 2] and rep["points"] == 500 and rep["lambda"] > 0 and rep["blocks"] >= 8
    assert rep["energy_at_fit"] < rep["energy"]                   # the fit made the photos agree more
    alone = fit(images, m, landmarks=marks, options={**FAST, "same_moment": False}, rng=0)
    assert alone.consistency == {}                                # photos of different moments


def test_a_texture_the_colour_model_cannot_explain_leaves_the_photos_in_agreement(tiny_model):
    """Both photos show a painted region (a dark, speckled albedo the colour model has no component
    for, on the face in both). The colour term cannot explain it at the true shape — it is what
    pulls a fit's shape to explain the paint by shading — but the two photos still agree with each
    other there: the comparison's minimum stays at the truth."""
    m = tiny_model
    a, b, _, paint = _painted_face(m)
    objs = {painted: _objectives(m, a, b, _moment(m, a, b, paint if painted else None), 800)
            for painted in (False, True)}
    (oa, _), (pa, pb) = objs[False], objs[True]
    x = oa.layout.x_init
    colour = {k: float(v[0].energy_full(x[None])[0]) for k, v in objs.items()}
    assert colour[True] > 5 * colour[False]                      # the paint is far from the colour model
    term = PhotoConsistency(pa, pb, n_points=400, rng=0)
    term.resample(x, pb.layout.x_init)
    direction = np.zeros_like(x)
    direction[:4] = 1.0                                          # a different face along four components
    steps = np.linspace(-0.6, 0.6, 13)
    X = x + steps[:, None] * direction
    e = term.energy_full(X, X)
    assert steps[np.argmin(e)] == 0.0, e
    assert e[0] > 3 * e[6] and e[-1] > 3 * e[6], e


def test_where_both_photos_miss_the_colour_model_alike_their_colour_terms_weigh_less(tiny_model):
    """The painted lower face: both photos' residuals there agree with each other (the colour model's
    error, shared) while elsewhere they are each photo's own sensor noise. The painted blocks' points
    lose most of their weight in both photos; the rest keep theirs."""
    from engine.fitting._robust import shared_albedo_weights

    m = tiny_model
    a, b, painted_vertex, paint = _painted_face(m)
    objs = _objectives(m, a, b, _moment(m, a, b, paint, noise=0.03), 1500)
    layout = MultiLayout.from_layouts([o.layout for o in objs], m.n_shape)
    multi = MultiPhotoObjective(objs, layout, unit=1e-4)
    term = PhotoConsistency(objs[0], objs[1], n_points=800, rng=0)
    multi.add_consistency(term, (0, 1), 1e-3)
    x = layout.x_init
    multi.resample_consistency(x)
    (found,) = shared_albedo_weights(multi, x, length_px=12.0)
    assert found["photos"] == [1, 2] and found["blocks"] >= 8 and 0 < found["weight_min"] < 0.2
    for obj in objs:
        painted = np.all(painted_vertex[obj.corners], 1)
        clean = ~np.any(painted_vertex[obj.corners], 1)
        w = obj.point_weights
        assert np.median(w[painted]) < 0.3 and np.median(w[clean]) > 0.9, (np.median(w[painted]), np.median(w[clean]))


def test_a_fit_of_one_moment_reports_the_shared_albedo_weights(moment_fit):
    """Both photos' point weights are scaled where they disagree beyond the photo noise (shared albedo)."""
    m, images, marks, res = moment_fit
    (found,) = res.consistency["shared_albedo"]
    assert found["photos"] == [1, 2] and found["blocks"] > 0 and len(found["weight_mean"]) == 2


def test_three_photos_of_one_moment_each_compared_with_the_first(tiny_model):
    """Three photos: two comparisons (photo 1 with 2, 1 with 3); photo 1's weights are scaled once (the
    mean of its two pairs' factors), not once per pair."""
    from engine.fitting import fit

    m = tiny_model
    a, b = m.sample(np.random.default_rng(4))
    images, cams, _ = _moment(m, 0.7 * a, 0.6 * b)
    cam3 = _camera(0.0)
    light3 = _light(cam3)
    images.append(render(m.shape(0.7 * a), np.clip(m.colour(0.6 * b), 0, 1), m.triangles, cam3, light3,
                         background=(0.3, 0.3, 0.35)).to_uint8())
    marks = [cam.project(m.landmark_positions(0.7 * a)) for cam in cams + [cam3]]
    res = fit(images, m, landmarks=marks, options=FAST, rng=0)
    assert [rep["photos"] for rep in res.consistency["consistency"]] == [[1, 2], [1, 3]]
    assert [rep["photos"] for rep in res.consistency["shared_albedo"]] == [[1, 2], [1, 3]]
    assert all(rep["points"] > 100 and rep["lambda"] > 0 for rep in res.consistency["consistency"])


def test_the_combined_objective_adds_the_comparison_at_its_weight_with_its_gradient(true_pair):
    """In a MultiPhotoObjective the comparison enters as (λ/λ_ab) E_ab: the energy and the gradient of
    the combined vector with it are those without it plus the term's own, mapped onto the shared
    shape block and each photo's ρ; λ_ab = None leaves it out."""
    import copy

    term, objs = true_pair
    oa, ob = (copy.copy(o) for o in objs)        # the combined objective takes their priors over
    layout = MultiLayout.from_layouts([oa.layout, ob.layout], oa.ns)
    multi = MultiPhotoObjective([oa, ob], layout, unit=1e-4)
    x = layout.x_init + 0.02 * np.random.default_rng(1).standard_normal(layout.size) * layout.free
    e0, g0 = multi.energy_and_gradient(x)
    E0 = multi.energy_full(x[None])[0]
    multi.add_consistency(term, (0, 1), None)
    assert multi.energy_full(x[None])[0] == E0                        # unusable: weight 0
    multi.consistency[0][2] = 2e-4
    c = multi.consistency_weight(0)
    assert c == pytest.approx(0.5)
    xa, xb = layout.photo_vector(x, 0), layout.photo_vector(x, 1)
    et, gs, ga, gb = term.energy_and_gradient(xa, xb)
    e1, g1 = multi.energy_and_gradient(x)
    assert e1 == pytest.approx(e0 + c * et, rel=1e-12)
    expected = g0.copy()
    expected[:term.ns] += c * gs
    ra, rb = layout.rho_start(0), layout.rho_start(1)
    expected[ra:ra + len(ga)] += c * ga
    expected[rb:rb + len(gb)] += c * gb
    np.testing.assert_allclose(g1, expected, rtol=1e-10, atol=1e-14)
    E1, parts = multi.energy_full(x[None], parts=True)
    assert E1[0] == pytest.approx(E0 + c * term.energy_full(xa[None], xb[None])[0], rel=1e-6)
    assert parts["consistency"].shape == (1, 1)
    sub, _ = multi.subset([1])                                        # one photo: no comparison
    assert sub.consistency == []

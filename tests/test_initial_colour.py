"""The start's colour at its MAP (engine.pose.colour_map / initial_colour on the fit's
MultiPhotoObjective): the colour term's exact curvature in β, the Newton step, the pipeline."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from engine.fitting import fit
from engine.objective import RHO, MultiLayout, MultiPhotoObjective, Objective, ParameterLayout
from engine.pose import colour_map, initial_colour


@pytest.fixture(scope="module")
def scene(tiny_model, render_face):
    """A photo of a face with a colour far from the mean, the objective at the true shape and pose
    with the mean colour, the fit's objective of that one photo (over a copy: it takes the priors
    over; its vector is the photo's, the model having no expressions), and the true vector."""
    m = tiny_model
    result, cam, light, a, b, _ = render_face(4, 1.0)
    lay = ParameterLayout(m.n_shape, m.n_colour)
    x = lay.vector(a, b, light)
    lay.x_init = x.copy()
    obj = Objective(m, result.to_uint8(), lay, cam, cam.project(m.landmark_positions(a)), n_points=600, rng=0)
    obj.rescale_priors(0.01)         # a precise photo: the colour is the photo's, hardly the prior's
    one = copy.copy(obj)
    multi = MultiPhotoObjective([one], MultiLayout.from_layouts([one.layout], m.n_shape))
    assert multi.layout.size == lay.size and np.array_equal(multi.layout.photo_index[0], np.arange(lay.size))
    return obj, multi, x


def test_curvature_is_the_colour_terms_exact_hessian(scene):
    obj, _, x = scene
    lay = obj.layout
    xp = x.copy()
    r0 = lay.rho0
    xp[r0 + RHO["gain_r"]:r0 + RHO["gain_r"] + 3] = [1.1, 0.9, 1.05]     # through the colour transform too
    xp[r0 + RHO["contrast"]] = 0.85
    ns, nc = obj.ns, obj.nc
    H = obj.colour_curvature(xp) + np.diag(2 * obj.colour_prior)
    h = 1e-3                 # the term is quadratic in β: central differences of the gradient are exact
    fd = np.empty((nc, nc))
    for j in range(nc):
        d = np.zeros_like(xp)
        d[ns + j] = h
        fd[:, j] = (obj.energy_and_gradient(xp + d)[1] - obj.energy_and_gradient(xp - d)[1])[ns:ns + nc] / (2 * h)
    np.testing.assert_allclose(H, fd, rtol=1e-6, atol=1e-9 * np.abs(fd).max())


def test_colour_map_is_the_conditional_minimum(scene):
    obj, multi, x = scene
    ns, nc = obj.ns, obj.nc
    start = x.copy()
    start[ns:ns + nc] = 0.0                  # the mean colour
    out = colour_map(multi, start)
    assert multi.energy_and_gradient(out)[0] == pytest.approx(obj.energy_and_gradient(out)[0], rel=1e-9)
    assert np.array_equal(np.delete(out, np.s_[ns:ns + nc]), np.delete(start, np.s_[ns:ns + nc]))
    g = obj.energy_and_gradient(out)[1][ns:ns + nc]
    g0 = obj.energy_and_gradient(start)[1][ns:ns + nc]
    assert np.abs(g).max() < 1e-6 * np.abs(g0).max()          # one step lands on the minimum
    e_start, e_out, e_true = (obj.energy_and_gradient(v)[0] for v in (start, out, x))
    assert e_out <= e_true < 0.1 * e_start         # everything else at the truth: no colour does better
    # the photo's colour is recovered from the mean
    assert np.linalg.norm(out[ns:ns + nc] - x[ns:ns + nc]) < 0.1 * np.linalg.norm(x[ns:ns + nc])


def test_colour_map_keeps_the_bounds(scene):
    obj, multi, x = scene
    ns, nc = obj.ns, obj.nc
    lay = multi.layout
    saved = lay.upper.copy()
    try:
        lay.upper[ns:ns + nc] = 0.1
        out = colour_map(multi, np.where(np.arange(len(x)) < ns + nc, 0.0, x) + np.eye(len(x))[0] * x[0])
        assert np.all(out[ns:ns + nc] <= 0.1)
    finally:
        lay.upper[:] = saved


def test_initial_colour_alternates_with_the_light(scene):
    obj, multi, x = scene
    ns, nc, r0 = obj.ns, obj.nc, obj.layout.rho0
    start = x.copy()
    start[ns:ns + nc] = 0.0
    start[r0 + RHO["ambient_r"]:r0 + RHO["diffuse_r"] + 3] = [0.3, 0.3, 0.3, 0.8, 0.8, 0.8]   # a wrong light
    starts = (start, initial_colour(multi, start, 0), initial_colour(multi, start), initial_colour(multi, start, 2))
    e = [obj.energy_and_gradient(v)[0] for v in starts]
    assert e[1] < e[0] and e[2] < e[1] and e[3] < e[2]          # rounds=1 is the default
    again = initial_colour(multi, start, 2)
    assert np.array_equal(again, initial_colour(multi, start, 2))      # deterministic


def test_shared_colour_of_two_photos(tiny_model):
    """Two photos of one face: the shared colour's MAP zeroes the combined gradient along β."""
    from engine.render import Camera, render

    m = tiny_model
    rng = np.random.default_rng(4)
    a, b = m.sample(rng)
    from engine.render import Light
    light = Light(direction=[0.2, -0.3, -0.93], ambient=[0.5, 0.55, 0.5], diffuse=[0.45, 0.4, 0.4])
    objs = []
    for yaw in (0.0, 0.3):
        c, s = np.cos(yaw), np.sin(yaw)
        R = np.diag([1.0, -1, -1]) @ np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
        cam = Camera(R, [0, 0, 900], 1200, 128, 128, 256, 256)
        result = render(m.shape(a), np.clip(m.colour(b), 0, 1), m.triangles, cam, light,
                        background=np.array([0.2, 0.3, 0.4]))
        lay = ParameterLayout(m.n_shape, m.n_colour)
        lay.x_init = lay.vector(a, b, light)
        objs.append(Objective(m, result.to_uint8(), lay, cam, cam.project(m.landmark_positions(a)),
                              n_points=400, rng=1))
    layout = MultiLayout.from_layouts([o.layout for o in objs], m.n_shape)
    multi = MultiPhotoObjective(objs, layout, photo_weights=[0.7, 1.3])
    multi.colour_prior = 0.01 * multi.colour_prior        # precise photos, as above
    ns, nc = layout.n_shape, layout.n_colour
    x0 = layout.x_init.copy()
    truth = x0[ns:ns + nc].copy()
    x0[ns:ns + nc] = 0.0
    out = colour_map(multi, x0)
    g = multi.energy_and_gradient(out)[1][ns:ns + nc]
    assert np.abs(g).max() < 1e-6 * np.abs(multi.energy_and_gradient(x0)[1][ns:ns + nc]).max()
    assert np.linalg.norm(out[ns:ns + nc] - truth) < 0.1 * np.linalg.norm(truth)
    assert multi.energy_and_gradient(out)[0] <= multi.energy_and_gradient(layout.x_init)[0]


def test_fit_starts_from_the_solved_colour(tiny_model, render_face):
    """The colour step is timed, and the report says where the noise was measured again: the solved
    colour explains the photo better than the mean colour, so the noise measured after it is below the
    start's; a short fit ends near the solved colour, far nearer the photo's than the mean colour."""
    result, cam, light, a, b, _ = render_face(4, 1.0)
    img = result.to_uint8()
    lm = cam.project(tiny_model.landmark_positions(a))
    opts = dict(generations=3, population=8, n_points=300, expressions=False)
    on = fit(img, tiny_model, landmarks=lm, options=opts, rng=0)
    after = [u.get("after") for u in on.noise["updates"]]
    assert after[0] == "initial colour" and "colour" in on.timings
    # the solved colour explains the photo: the first re-measured noise is below the start's
    assert on.noise["updates"][0]["lambda"] < on.noise["lambda_start"]
    # (the mean colour's error is |β|: a fit this short from it stays there)
    assert np.linalg.norm(on.beta - b) < 0.6 * np.linalg.norm(b)


def test_photos_of_one_moment_keep_the_mean_colour(tiny_model):
    """The colour's MAP starts one photo and photos of different moments, not photos of one moment
    (their comparison carries the shape where the colour model fails).
    A model without an expression space (the tiny one) has them too."""
    from engine.render import Camera, Light, render

    m = tiny_model
    a, b = m.sample(np.random.default_rng(5))
    light = Light(direction=[0.2, -0.3, -0.93], ambient=[0.5, 0.55, 0.5], diffuse=[0.45, 0.4, 0.4])
    imgs, lms = [], []
    for yaw in (0.25, -0.25):
        c, s = np.cos(yaw), np.sin(yaw)
        cam = Camera(np.diag([1.0, -1, -1]) @ np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]), [0, 0, 900], 1200,
                     128, 128, 256, 256)
        imgs.append(render(m.shape(a), np.clip(m.colour(b), 0, 1), m.triangles, cam, light,
                           background=np.array([0.2, 0.3, 0.4])).to_uint8())
        lms.append(cam.project(m.landmark_positions(a)))
    opts = dict(generations=2, population=8, n_points=300, expressions=False, identity_check=False)

    def colour_step(**extra):
        res = fit(imgs, m, landmarks=lms, options={**opts, **extra}, rng=0)
        steps = ["initial colour" in [u.get("after") for u in pf.noise["updates"]] for pf in res.views]
        assert all(steps) == any(steps) == ("colour" in res.timings)
        return all(steps)

    assert colour_step()                                    # different moments
    assert not colour_step(same_moment=True)                # one moment

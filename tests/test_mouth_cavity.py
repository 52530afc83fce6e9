"""The mouth's opening closed by an unlit cavity: found on the mesh, rendered black by the objective."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.ndimage import map_coordinates

from engine.fitting._expression import ShapeWithExpression, fit_view
from engine.model import synthetic_model
from engine.objective import RHO, Objective, ParameterLayout
from engine.render import Camera, Light, boundary_loops, mouth_cavity, render

from conftest import photo_of


@pytest.fixture(scope="module")
def mouthed():
    """The synthetic model with a slit cut between its inner lips (as a scanned face mesh has)."""
    m = synthetic_model(resolution=64)
    v = m.shape_mean[m.triangles].mean(1)
    lips = m.shape_mean[m.landmarks[60:68]]
    cy = lips[:, 1].mean()
    inside = (v[:, 0] / 19.0) ** 2 + ((v[:, 1] - cy) / 4.0) ** 2 < 1.0
    return replace(m, triangles=m.triangles[~inside])


def test_cavity_spans_the_mouth_opening(mouthed):
    loops = boundary_loops(mouthed.triangles)
    assert len(loops) == 2                                  # the face's outline and the mouth
    cav = mouth_cavity(mouthed)
    assert len(cav) > 0 and cav.dtype == np.int32
    mouth = min(loops, key=len)
    assert set(np.unique(cav)) == set(mouth.tolist())       # made of the opening's own vertices
    closed = np.concatenate([mouthed.triangles, cav])
    assert len(boundary_loops(closed)) == 1                 # the opening is gone ...
    directed = np.concatenate([closed[:, [0, 1]], closed[:, [1, 2]], closed[:, [2, 0]]])
    assert len(np.unique(directed, axis=0)) == len(directed)   # ... and the orientation is the face's
    p = mouthed.shape_mean[cav].astype(np.float64)
    area = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    assert np.all(area[:, 2] >= -1e-9)                      # facing out of the face (+z), none folded
    assert area[:, 2].sum() > 0.9 * np.linalg.norm(area, axis=1).sum()
    assert mouth_cavity(mouthed) is cav                     # made once per model


def test_a_mesh_without_an_opening_has_no_cavity(tiny_model):
    assert mouth_cavity(tiny_model).shape == (0, 3)


@pytest.fixture(scope="module")
def cavity_scene(mouthed):
    """A photo of the mouthed face (its opening shows the background) and an objective with the cavity."""
    result, cam, light, a, b, _ = photo_of(mouthed, 4, 0.5, Camera(np.diag([1.0, -1, -1]), [0, 0, 700], 1400,
                                                                   128, 128, 256, 256), background=(0.6, 0.5, 0.4))
    photo = result.to_uint8()
    lay = ParameterLayout(mouthed.n_shape, mouthed.n_colour)
    lay.x_init = x = lay.vector(a, b, light)
    obj = Objective(mouthed, photo, lay, cam, cam.project(mouthed.landmark_positions(a)), n_points=3000,
                    rng=0, cavity=mouth_cavity(mouthed))
    return obj, x, photo


def test_cavity_points_are_drawn_and_rendered_black(cavity_scene):
    obj, x, photo = cavity_scene
    assert 5 <= obj.cavity.sum() < 0.1 * obj.K              # area-weighted: a few percent of the face
    assert np.all(obj.lit[obj.cavity] == 0) and np.all(obj.lit[~obj.cavity] == 1)
    u, v, res, valid = obj.energy_and_gradient(x, _residuals=True)
    img = photo.astype(np.float64) / 255.0
    cav = obj.cavity & valid
    at = np.stack([map_coordinates(img[..., c], [v[cav], u[cav]], order=1) for c in range(3)])
    np.testing.assert_allclose(res[:, cav], at, atol=1e-6)  # the model's colour there is 0: r = photo
    # and the rest of the face is explained by the true parameters as before
    assert np.median(np.abs(res[:, ~obj.cavity & valid])) < 0.02


def test_cavity_gradient_and_kernel_agree(cavity_scene, landmark_paths_agree, both_paths):
    obj, x, _ = cavity_scene
    lay = obj.layout
    rng = np.random.default_rng(3)
    xp = x + rng.normal(0, 0.002, x.shape) * (lay.upper - lay.lower)
    xp[lay.rho0 + RHO["specular"]] = 0.2          # the cavity's points must not reflect it either
    landmark_paths_agree(obj, xp, x, lay)           # the gradient = finite differences, E = the batched E
    X = np.clip(xp + 0.05 * rng.standard_normal((16, lay.size)) * (lay.upper - lay.lower), lay.lower, lay.upper)
    np.testing.assert_allclose(*both_paths(obj, X), rtol=1e-4, atol=1e-6)


def _cut_mouth(m):
    v = m.shape_mean[m.triangles].mean(1)
    cy = m.shape_mean[m.landmarks[60:68], 1].mean()
    return replace(m, triangles=m.triangles[(v[:, 0] / 19.0) ** 2 + ((v[:, 1] - cy) / 4.0) ** 2 >= 1.0])


def test_neutral_expression_closes_the_mean_mouth():
    m = _cut_mouth(synthetic_model(resolution=64, n_expression=3))
    up, low = m.landmarks[[61, 62, 63]], m.landmarks[[67, 66, 65]]

    def gap(v):
        return np.abs(v[up, 1] - v[low, 1]).mean()

    e = m.neutral_expression()
    assert e.shape == (3,) and np.linalg.norm(e) > 0
    assert gap(m.shape(None, e)) < 0.5 * gap(m.shape_mean)          # the lips brought together ...

    def cost(c):                                                     # ... by the MAP expression
        v = m.shape(None, c).astype(np.float64)
        return 0.5 * c @ c + 0.5 * np.sum((v[up, 1] - v[low, 1]) ** 2)

    rng = np.random.default_rng(0)
    assert all(cost(e) < cost(e + 0.05 * d) for d in rng.standard_normal((20, 3)))
    assert np.array_equal(m.neutral_expression(), e)
    # no opening in the mesh, or no expression space: nothing to close
    assert not np.any(synthetic_model(n_expression=3).neutral_expression())
    assert m.truncated(n_expression=0).neutral_expression().shape == (0,)


def test_the_fit_sees_the_expression_relative_to_its_prior_centre():
    m = _cut_mouth(synthetic_model(resolution=64, n_expression=3))
    e = m.neutral_expression()
    view = fit_view(m, m.n_shape, True)
    zero = np.zeros(view.n_shape)
    np.testing.assert_allclose(view.shape(zero), m.shape(None, e), atol=1e-4)
    np.testing.assert_allclose(view.shape_mean, m.shape(None, e), atol=1e-4)   # the view's mean: at the centre
    alpha, expression = view.split(zero)
    assert not np.any(alpha) and np.allclose(expression, e)                    # the model's coefficients
    assert fit_view(m, m.n_shape, False).n_shape == m.n_shape                    # identity only


def test_the_cavity_makes_an_open_mouth_over_a_closed_one_cost():
    """The photo of a (nearly) closed mouth: opening the model's costs the photo term far more with the
    cavity than without it, where the opening is simply not sampled."""
    m = _cut_mouth(synthetic_model(resolution=64))
    v = m.shape_mean.astype(np.float64)
    up, low = m.landmarks[[61, 62, 63]], m.landmarks[[67, 66, 65]]
    cy = v[m.landmarks[60:68], 1].mean()
    # one expression that lifts the lower lip (a smooth bump below the mouth), 1 σ = the whole opening
    lift = np.where(v[:, 1] < cy, np.exp(-((v[:, 1] - cy) / 12.0) ** 2 - (v[:, 0] / 30.0) ** 2), 0.0)
    basis = np.zeros((1, len(v), 3))
    basis[0, :, 1] = lift / np.linalg.norm(lift)
    opening = float(np.mean(v[up, 1] - v[low, 1]))
    std = np.array([opening / float(np.mean(basis[0, low, 1]))])
    m = m.with_expressions(basis, std, ["lift"])
    closed = np.array([0.85])                                  # lips 1 mm apart: a dark line between them
    assert np.mean(m.shape(None, closed)[up, 1] - m.shape(None, closed)[low, 1]) == pytest.approx(
        0.15 * opening, rel=0.05)
    cam = Camera(np.diag([1.0, -1, -1]), [0, 0, 700], 1400, 128, 128, 256, 256)
    light = Light(direction=[0.2, -0.3, -0.93], ambient=[0.5, 0.55, 0.5], diffuse=[0.45, 0.4, 0.4])
    photo = render(m.shape(None, closed), np.clip(m.colour(), 0, 1), m.triangles, cam, light,
                   background=np.array([0.0, 0.0, 0.0])).to_uint8()     # the mouth's interior is dark
    view = ShapeWithExpression(m, m.n_shape, 1, np.zeros(1))  # coefficients [α, e], e from the scans' mean
    lay = ParameterLayout(view.n_shape, m.n_colour)
    x_open = lay.vector(np.zeros(view.n_shape), np.zeros(m.n_colour), light)
    x_closed = x_open.copy()
    x_closed[m.n_shape] = closed[0]
    lay.x_init = x_open                                        # points drawn on the open mouth
    gap = {}
    for with_cavity in (False, True):
        obj = Objective(view, photo, lay, cam, None, n_points=4000, rng=0,
                        cavity=mouth_cavity(m) if with_cavity else None)
        assert obj.cavity.any() == with_cavity
        e_open, e_closed = obj.energy_full(np.stack([x_open, x_closed]))
        gap[with_cavity] = e_open - e_closed
    assert gap[True] > 0 and gap[True] > 3 * abs(gap[False])


def test_a_resampled_models_own_mouth_patches_are_its_cavity(tiny_model):
    """The resampled model spans its opening with interpolated patches: they are the cavity, and the
    objective renders them as that and not as face."""
    m = replace(tiny_model, provenance={**tiny_model.provenance, "method": "resample"})
    cav = mouth_cavity(m)
    assert len(cav) > 0
    own = {tuple(t) for t in m.triangles.tolist()}
    assert all(tuple(t) in own for t in cav.tolist())                 # the mesh's own triangles ...
    centres = m.shape_mean[cav].mean(1)
    lips = m.shape_mean[m.landmarks[60:68]]
    assert np.all((centres[:, :2] >= lips[:, :2].min(0)) & (centres[:, :2] <= lips[:, :2].max(0)))  # ... between the lips
    result, cam, light, a, b, _ = photo_of(m, 1, 0.5)
    lay = ParameterLayout(m.n_shape, m.n_colour)
    obj = Objective(m, result.to_uint8(), lay, cam, None, n_points=500, rng=0, cavity=cav)
    assert obj.n_face_triangles == len(m.triangles) - len(cav)
    assert len(obj.surface_triangles) == len(m.triangles)             # each triangle once: face or cavity
    assert mouth_cavity(tiny_model).shape == (0, 3)                  # the same surface built otherwise is skin

"""The one image formation (engine/objective/_formation.py): the numba kernel and the numpy fallback
agree with its float64 reference pass, and its Jacobian is the derivative of that pass."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from engine.model import synthetic_model
from engine.objective import RHO, Objective, ParameterLayout
from engine.objective._formation import colour_energy, form
from engine.render import mouth_cavity

from conftest import photo_of



def _mouthed():
    """The synthetic model with a slit between its inner lips (closed by an unlit cavity)."""
    m = synthetic_model(resolution=48)
    v = m.shape_mean[m.triangles].mean(1)
    lips = m.shape_mean[m.landmarks[60:68]]
    inside = (v[:, 0] / 19.0) ** 2 + ((v[:, 1] - lips[:, 1].mean()) / 4.0) ** 2 < 1.0
    return replace(m, triangles=m.triangles[~inside])


@pytest.fixture(scope="module", params=["plain", "cavity"])
def scene(request, tiny_model):
    """An objective on a rendered face (with a mouth cavity or not), its true vector, and a vector off
    it with a colour transform, a highlight and robust point weights."""
    m = tiny_model if request.param == "plain" else _mouthed()
    cavity = mouth_cavity(m) if request.param == "cavity" else None
    result, cam, light, a, b, _ = photo_of(m, 2, 0.5)
    lay = ParameterLayout(m.n_shape, m.n_colour)
    lay.x_init = x = lay.vector(a, b, light)
    obj = Objective(m, result.to_uint8(), lay, cam, cam.project(m.landmark_positions(a)), n_points=300, rng=0,
                    cavity=cavity)
    if cavity is not None:
        assert obj.cavity.any()
    xp = x + np.random.default_rng(3).normal(0, 0.002, x.shape) * (lay.upper - lay.lower)
    r0 = lay.rho0
    xp[r0 + RHO["gain_r"]:r0 + RHO["gain_r"] + 3] = [1.1, 0.9, 1.05]
    xp[r0 + RHO["contrast"]], xp[r0 + RHO["offset_g"]] = 0.9, 0.02
    xp[r0 + RHO["specular"]] = 0.15
    weights = np.random.default_rng(4).uniform(0.3, 1.0, obj.K)
    return obj, x, xp, weights


def _population(obj, x, n=12, seed=5):
    lay = obj.layout
    rng = np.random.default_rng(seed)
    X = np.clip(x + 0.03 * rng.standard_normal((n, lay.size)) * (lay.upper - lay.lower), lay.lower, lay.upper)
    X[:, lay.index("contrast")] = rng.uniform(0.85, 1.15, n)
    X[:, lay.index("specular")] = rng.uniform(0.0, 0.2, n)
    return X


def _reference(obj, X):
    """The float64 reference pass's colour term and visible fraction of each member (one pass per member)."""
    out = [colour_energy(form(obj, x), obj.point_weights.astype(np.float64), obj.penalty) for x in X]
    return np.array([e for e, _ in out]), np.array([f for _, f in out])


@pytest.mark.parametrize("kernel", [True, False], ids=["numba", "numpy"])
def test_the_batched_energy_is_the_reference_pass(scene, kernel):
    obj, x, _, weights = scene
    if kernel and not obj.use_kernel:
        pytest.skip("no numba")
    X = _population(obj, x)
    use = obj.use_kernel
    obj.set_point_weights(weights)
    try:
        obj.use_kernel = kernel
        _, parts = obj.energy_full(X, parts=True)
        e_ref, vis_ref = _reference(obj, X)
    finally:
        obj.use_kernel = use
        obj.set_point_weights(None)
    # float32 (and the kernel's fastmath) against float64: a point on the visibility edge may flip
    np.testing.assert_allclose(parts["colour"], e_ref, rtol=2e-4, atol=1e-6)
    np.testing.assert_allclose(parts["visible_fraction"], vis_ref, atol=2e-3)


def test_the_gradient_of_the_jacobian_is_the_energys_slope(scene):
    """``Formation.gradient`` (the backward contraction) = finite differences of the reference pass's
    colour term, and = the forward contraction ``Σ_k w_k r_kᵀ J_k`` of ``Formation.jacobian``."""
    obj, _, xp, weights = scene
    obj.set_point_weights(weights)
    try:
        w = obj.point_weights.astype(np.float64)
        energy = lambda x: colour_energy(form(obj, x), w, obj.penalty)[0]      # noqa: E731
        fm = form(obj, xp)
        weight = fm.valid * w * (2.0 / obj.K)
        g = fm.gradient(weight)
        h = 1e-6
        fd = np.array([(energy(xp + h * e) - energy(xp - h * e)) / (2 * h) for e in np.eye(len(xp))])
        np.testing.assert_allclose(g, fd, rtol=1e-4, atol=1e-7 * np.abs(fd).max())
        J = fm.jacobian()
        forward = np.einsum("ck,ckn->n", fm.res * weight, J)
        np.testing.assert_allclose(forward, g, rtol=1e-9, atol=1e-12 * np.abs(g).max())
    finally:
        obj.set_point_weights(None)


def test_the_jacobian_columns_are_the_residuals_derivatives(scene):
    """Each column of ``∂r/∂x`` against central differences of the residuals, on the points that stay
    away from a pixel edge (the bilinear photo's slope jumps there)."""
    obj, _, xp, _ = scene
    fm = form(obj, xp)
    J = fm.jacobian()
    h = 1e-7
    frac = lambda a: np.abs(a - np.round(a))                                     # noqa: E731
    for i in range(len(xp)):
        e = np.zeros_like(xp)
        e[i] = h
        hi, lo = form(obj, xp + e), form(obj, xp - e)
        keep = fm.valid & hi.valid & lo.valid
        keep &= (frac(fm.u) > 1e-3) & (frac(fm.v) > 1e-3)
        fd = (hi.res - lo.res)[:, keep] / (2 * h)
        scale = max(np.abs(fd).max(), 1e-8)
        np.testing.assert_allclose(J[:, keep, i], fd, rtol=1e-3, atol=1e-4 * scale, err_msg=obj.layout.names[i])


def test_the_cavity_takes_no_light(scene):
    obj, _, xp, _ = scene
    fm = form(obj, xp)
    assert np.all(fm.lam[obj.cavity] == 0) and np.all(fm.spec[obj.cavity] == 0)
    assert np.all(fm.C[:, obj.cavity] == 0)

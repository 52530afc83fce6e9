"""Photo-consistency of photos taken at one moment: a surface point looks the same to every camera.

Two photos of one moment (a stereo pair, a camera rig) see one surface under one light, so a
(Lambertian) point of the face has the same colour in both, up to the cameras' colour response. The
colour model cannot explain what the scans do not hold (stubble, a moustache, make-up), but whatever
the skin shows, it shows it at the same place in both photos. Beside each photo's colour term, the
fit of photos of one moment therefore compares the photos with each other through the shape::

    E_ab = (1/M) Σ_k |I_a(π_a X_k) − g ⊙ I_b(π_b X_k)|²

over ``M`` surface points ``X_k`` seen by both cameras — drawn from photo ``a``'s sample points, kept
where photo ``b``'s z-buffer at the reference estimate sees them — with ``g`` the per-channel gain
between the two cameras, profiled out (its least-squares value for each member, so by the envelope
theorem the gradient is the one at fixed ``g``). It is multi-view stereo's photo-consistency with the
morphable model as the surface: the shape and both cameras move the two projections of ``X_k``; the
colour model does not enter. Like the colour terms it samples each photo at its stage's blur, and
its weight is its own noise scale ``λ_ab`` from the information equality
(:func:`engine.objective._information.block_scale`).
"""

from __future__ import annotations

import numpy as np

from ..render import rasterise
from ._formation import euler_derivatives, euler_matrices
from ._objective import Objective
from ._params import N_RHO, RHO

__all__ = ["PhotoConsistency"]

#: How far (mm) behind photo ``b``'s visible surface a point may lie and still count as seen by ``b``
#: (the z-buffer's own surface is a different triangulation of the same shape; a face's
#: self-occlusions — the nose over a cheek — are centimetres deep).
OCCLUSION_TOLERANCE_MM = 2.0

#: Fewest points seen by both cameras for the term to be used.
MIN_POINTS = 20


def _pose(obj: Objective, rho: np.ndarray):
    """Rotation ``(…, 3, 3)``, translation ``(…, 3)`` and focal ``(…)`` of photo ``obj``'s ``ρ`` (rows)."""
    Q = euler_matrices(rho[..., 0:3]) @ obj.R0
    return Q, obj.T0 + rho[..., 3:6], obj.f0 * np.exp(rho[..., RHO["log_focal"]])


def _bilinear(obj: Objective, u: np.ndarray, v: np.ndarray, gradient: bool = False):
    """Photo ``obj`` (at its current blur) at pixels ``u, v`` (any shape): ``(3, …)`` colours, the
    points inside the image, and with ``gradient`` the colours' derivatives along ``u`` and ``v``."""
    w, h = obj.width, obj.height
    inside = (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    uc, vc = np.clip(u, 0, w - 1.001), np.clip(v, 0, h - 1.001)
    x0, y0 = uc.astype(np.int64), vc.astype(np.int64)
    fx, fy = uc - x0, vc - y0
    i00 = y0 * w + x0
    out, du, dv = [], [], []
    for plane in obj._img_planes:
        a, b = plane[i00], plane[i00 + 1]
        c, d = plane[i00 + w], plane[i00 + w + 1]
        top, bottom = a + fx * (b - a), c + fx * (d - c)
        out.append(top + fy * (bottom - top))
        if gradient:
            du.append((1 - fy) * (b - a) + fy * (d - c))
            dv.append(bottom - top)
    if gradient:
        return np.array(out, np.float64), inside, np.array(du, np.float64), np.array(dv, np.float64)
    return np.array(out, np.float64), inside


class PhotoConsistency:
    """``E_ab`` of two photos of one moment (see the module docstring), batched over a population.

    Parameters
    ----------
    a, b : Objective
        The two photos' objectives (same model and shape block); the points are drawn from ``a``'s.
    n_points : int
        ``M``, points seen by both cameras (fewer when fewer are).
    penalty : float, optional
        Cost of a point that leaves either image (default ``a``'s).
    rng : numpy.random.Generator or int
        For the choice of points.
    """

    def __init__(self, a: Objective, b: Objective, n_points: int = 500, penalty: float | None = None,
                 rng=None) -> None:
        if a.ns != b.ns:
            raise ValueError(f"the photos' shape blocks differ ({a.ns} and {b.ns} entries)")
        self.a, self.b = a, b
        self.ns = a.ns
        self.n_points = int(n_points)
        self.penalty = float(a.penalty if penalty is None else penalty)
        self.rng = np.random.default_rng(rng)
        self.M = 0
        self.index = self.seen_by_both = np.zeros(0, np.int64)
        self.use_kernel = a.use_kernel          # the compiled loop (False: the numpy path, same formulas)
        self.s_mean = np.zeros((3, 0))
        self.s_basis = np.zeros((self.ns, 3, 0))

    # ------------------------------------------------------------ points
    def resample(self, x_a: np.ndarray, x_b: np.ndarray) -> int:
        """Take up to ``M`` of photo ``a``'s current sample points (its mouth's cavity left out) that
        photo ``b`` sees at the reference ``x_b``: inside its image, facing it, not behind its
        z-buffer. Returns how many; below :data:`MIN_POINTS` the term is switched off (``M = 0``)."""
        a, b = self.a, self.b
        x_a, x_b = np.asarray(x_a, np.float64), np.asarray(x_b, np.float64)
        S = a.s_mean + np.tensordot(x_a[:self.ns], a.s_basis, 1)                  # (3, K), about the pivot
        Q, T, f = _pose(b, x_b[b.layout.rho0:])
        Xc = Q @ S + T[:, None]
        z = Xc[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = f * Xc[0] / z + b.camera0.cx
            v = f * Xc[1] / z + b.camera0.cy
        normals = Q @ a.n_ref
        ok = ~a.cavity & (z > 1e-3) & (np.sum(normals * Xc, 0) < 0)
        ok &= (u >= 0) & (u <= b.width - 1) & (v >= 0) & (v <= b.height - 1)
        # b's z-buffer of its reference surface
        shape = b.model.shape_mean.astype(np.float64) + np.tensordot(x_b[:b.ns], b._shape_basis, 1)
        cam = b.camera_for(x_b)
        xc = cam.to_camera(shape)
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = cam.focal * xc[:, :2] / xc[:, 2:3] + np.array([cam.cx, cam.cy])
        depth = rasterise(uv, xc[:, 2], b.surface_triangles, b.width, b.height).depth
        idx = np.flatnonzero(ok)
        px = np.clip(np.round(u[idx]).astype(np.int64), 0, b.width - 1)
        py = np.clip(np.round(v[idx]).astype(np.int64), 0, b.height - 1)
        idx = idx[z[idx] <= depth[py, px] + OCCLUSION_TOLERANCE_MM]
        if len(idx) < MIN_POINTS:
            idx = idx[:0]
        self.seen_by_both = idx                 # every one of a's points b sees (colour_residuals)
        if len(idx) > self.n_points:
            idx = np.sort(self.rng.choice(idx, size=self.n_points, replace=False))
        self.M = len(idx)
        self.index = idx                    # which of photo a's sample points
        self.s_mean = np.ascontiguousarray(a.s_mean[:, idx])
        self.s_basis = np.ascontiguousarray(a.s_basis[:, :, idx])
        self._basis_flat = self.s_basis.reshape(self.ns, 3 * self.M)
        return self.M

    # ------------------------------------------------------------ energies
    def energy_full(self, Xa: np.ndarray, Xb: np.ndarray) -> np.ndarray:
        """``E_ab`` ``(P,)`` of the photos' single-photo vectors ``Xa``, ``Xb`` ``(P, D)`` (0 without points)."""
        Xa, Xb = np.atleast_2d(Xa), np.atleast_2d(Xb)
        P, M = Xa.shape[0], self.M
        if M == 0:
            return np.zeros(P)
        S = (Xa[:, :self.ns] @ self._basis_flat).reshape(P, 3, M) + self.s_mean
        if self.use_kernel:
            from ._consistency_kernel import consistency_energy

            cams, planes, sizes = [], [], []
            for obj, X in ((self.a, Xa), (self.b, Xb)):
                Q, T, f = _pose(obj, X[:, obj.layout.rho0:])
                cams.append((Q, T, f, obj.camera0.cx, obj.camera0.cy))
                planes.append(obj._img_planes)
                sizes.append((obj.width, obj.height))
            out = consistency_energy(S, cams, planes, sizes, self.penalty)
            if out is not None:
                return out
        colours, valid = [], np.ones((P, M), bool)
        for obj, X in ((self.a, Xa), (self.b, Xb)):
            Q, T, f = _pose(obj, X[:, obj.layout.rho0:])
            Xc = np.einsum("pij,pjm->pim", Q, S) + T[:, :, None]
            z = Xc[:, 2]
            ok = z > 1e-3
            zs = np.where(ok, z, 1.0)
            u = f[:, None] * Xc[:, 0] / zs + obj.camera0.cx
            v = f[:, None] * Xc[:, 1] / zs + obj.camera0.cy
            c, inside = _bilinear(obj, u, v)                                   # (3, P, M)
            colours.append(c)
            valid &= ok & inside
        Ia, Ib = colours
        g = self._gain(Ia, Ib, valid)                                          # (3, P)
        r = Ia - g[:, :, None] * Ib
        sq = np.sum(r * r, 0)
        return np.mean(np.where(valid, sq, self.penalty), 1)

    @staticmethod
    def _gain(Ia, Ib, valid):
        """Each member's least-squares gain per channel, ``Σ I_a I_b / Σ I_b²`` over its valid points."""
        num = np.sum(np.where(valid, Ia * Ib, 0.0), -1)
        den = np.sum(np.where(valid, Ib * Ib, 0.0), -1)
        return np.where(den > 1e-12, num / np.maximum(den, 1e-12), 1.0)

    def _geometry(self, x_a, x_b, idx):
        """Per photo at one ``(x_a, x_b)``: pose, camera-space points, pixels, colours and their derivatives."""
        S = self.s_mean[:, idx] + np.tensordot(x_a[:self.ns], self.s_basis[:, :, idx], 1)     # (3, m)
        out = []
        for obj, x in ((self.a, x_a), (self.b, x_b)):
            rho = x[obj.layout.rho0:]
            Q, T, f = _pose(obj, rho)
            Xc = Q @ S + T[:, None]
            z = Xc[2]
            ok = z > 1e-3
            zs = np.where(ok, z, 1.0)
            cx, cy = obj.camera0.cx, obj.camera0.cy
            u, v = f * Xc[0] / zs + cx, f * Xc[1] / zs + cy
            c, inside, cu, cv = _bilinear(obj, u, v, gradient=True)
            out.append({"obj": obj, "rho": rho, "Q": Q, "f": f, "z": zs, "u": u, "v": v, "cx": cx, "cy": cy,
                        "colour": c, "du": cu, "dv": cv, "valid": ok & inside})
        return S, out

    def energy_and_gradient(self, x_a: np.ndarray, x_b: np.ndarray, points: np.ndarray | None = None):
        """``E_ab`` and its gradient at one pair of single-photo vectors, on ``points`` (indices into
        this term's points; default all): ``(E, dE/d shape block (ns,), dE/dρ_a (24,), dE/dρ_b (24,))``."""
        x_a, x_b = np.asarray(x_a, np.float64), np.asarray(x_b, np.float64)
        g_shape, g_a, g_b = np.zeros(self.ns), np.zeros(N_RHO), np.zeros(N_RHO)
        if self.M == 0:
            return 0.0, g_shape, g_a, g_b
        idx = np.arange(self.M) if points is None else np.asarray(points)
        m = len(idx)
        S, (pa, pb) = self._geometry(x_a, x_b, idx)
        valid = pa["valid"] & pb["valid"]
        g = self._gain(pa["colour"], pb["colour"], valid)
        r = pa["colour"] - g[:, None] * pb["colour"]
        e = float(np.mean(np.where(valid, np.sum(r * r, 0), self.penalty)))
        for geo, factor, grad in ((pa, np.ones(3), g_a), (pb, -g, g_b)):
            coeff = (2.0 / m) * valid * factor[:, None] * r                  # dE/d colour of this photo
            gu = np.sum(coeff * geo["du"], 0)
            gv = np.sum(coeff * geo["dv"], 0)
            f, z, du_, dv_ = geo["f"], geo["z"], geo["u"] - geo["cx"], geo["v"] - geo["cy"]
            gX = np.stack([gu * f / z, gv * f / z, -(gu * du_ + gv * dv_) / z])   # dE/d camera-space point
            grad[RHO["log_focal"]] = np.sum(gu * du_ + gv * dv_)
            grad[3:6] = gX.sum(1)
            dRd = euler_derivatives(geo["rho"][0:3])
            for j in range(3):
                grad[j] = np.sum(gX * ((dRd[j] @ geo["obj"].R0) @ S))
            g_shape += np.einsum("ck,nck->n", geo["Q"].T @ gX, self.s_basis[:, :, idx])
        return e, g_shape, g_a, g_b

    def residuals_and_jacobian(self, x_a: np.ndarray, x_b: np.ndarray):
        """At one pair of vectors: photo ``a``'s pixels ``u, v`` (M,), the residuals ``r`` (3, M), which
        points are valid, and ``∂r/∂`` shape block ``(3, M, ns)`` (the gain held, as the envelope
        theorem allows) — the input of :func:`engine.objective._information.block_scale`."""
        x_a, x_b = np.asarray(x_a, np.float64), np.asarray(x_b, np.float64)
        idx = np.arange(self.M)
        S, (pa, pb) = self._geometry(x_a, x_b, idx)
        valid = pa["valid"] & pb["valid"]
        g = self._gain(pa["colour"], pb["colour"], valid)
        r = pa["colour"] - g[:, None] * pb["colour"]
        J = np.zeros((3, self.M, self.ns))
        for geo, factor in ((pa, np.ones(3)), (pb, -g)):
            f, z = geo["f"], geo["z"]
            zero = np.zeros_like(z)
            du_dX = np.stack([f / z, zero, -(geo["u"] - geo["cx"]) / z])          # (3, M)
            dv_dX = np.stack([zero, f / z, -(geo["v"] - geo["cy"]) / z])
            dI_dX = geo["du"][:, None] * du_dX[None] + geo["dv"][:, None] * dv_dX[None]   # (3 colour, 3 xyz, M)
            dI_dS = np.einsum("cxm,xy->cym", dI_dX, geo["Q"])
            J += factor[:, None, None] * np.einsum("cym,nym->cmn", dI_dS, self.s_basis)
        J[:, ~valid] = 0.0
        return pa["u"], pa["v"], np.where(valid, r, 0.0), valid, J

    def colour_residuals(self, x_a: np.ndarray, x_b: np.ndarray):
        """Both photos' colour-term residuals ``I − I_model`` (unweighted) at every one of photo ``a``'s
        sample points that photo ``b`` sees (not only this term's ``M``): their indices among ``a``'s
        points, ``a``'s pixels ``u, v``, ``r_a``, ``r_b`` (3, n) and where both are valid. Photo ``b``'s
        model colour is rendered at ``a``'s points with ``b``'s camera and light (a copy of ``b``'s
        objective on those points; ``b`` itself keeps its own)."""
        import copy

        a, b = self.a, self.b
        x_a, x_b = np.asarray(x_a, np.float64), np.asarray(x_b, np.float64)
        idx = self.seen_by_both
        on_a = copy.copy(a)
        on_a.point_weights = np.ones(a.K, np.float32)
        u, v, r_a, ok_a = on_a.energy_and_gradient(x_a, idx, _residuals=True)
        on_b = copy.copy(b)
        ref = b.model.shape_mean.astype(np.float64) + np.tensordot(x_b[:b.ns], b._shape_basis, 1)
        on_b._set_points(a.corners[idx], a.bary[idx], ref, x_b[:b.ns], cavity=np.zeros(len(idx), bool))
        _, _, r_b, ok_b = on_b.energy_and_gradient(x_b, _residuals=True)
        return idx, u, v, r_a, r_b, ok_a & ok_b

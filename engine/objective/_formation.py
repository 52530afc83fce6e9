"""One image formation: the model's colour of a sample point beside the photo's, and its derivatives.

A sample point of a member has an object-space position ``S`` (about the model's pivot), an albedo
``C`` and a linearised, unnormalised normal ``m`` (see :class:`engine.objective.Objective`). The
colour term compares, at every point,

* camera: ``X = Q S + T``, ``(u, v) = f (X₀, X₁) / X₂ + (c_x, c_y)``, the normal ``n = Q m / |m|``;
* Phong shading: ``λ = lit · max(n·d, 0)`` (``lit`` is 0 in the mouth's cavity, 1 elsewhere),
  ``ρ_v = max(2 (n·d)(n·w) − d·w, 0)`` with ``w = −X / |X|``, and
  ``L = C ⊙ (a + e λ) + k_s e · lit ρ_v^ν``;
* colour transform: ``I = M (g ⊙ L) + o``, ``M = c 𝟙 + (1 − c) 1 lumᵀ`` (gain, offset, contrast);
* photo: ``J``, the photo's bilinear sample at ``(u, v)``;

as the residual ``r = J − I``; a point is visible when it is inside the photo, in front of the
camera (``X₂ > 10⁻³``) and facing it (``n·X < 0``).

:func:`forward` is that pass, written once for any leading (population) axes and in its inputs'
dtype: float64 for one vector (:func:`form`, the reference: the gradient, the curvature and the
Jacobian) and float32 for a population (the numpy fallback of the numba kernel,
:mod:`engine.objective._kernel`, which is tested against it). :class:`Formation` keeps the pass's
intermediates and differentiates it: the per-point derivatives of ``r`` with respect to the
camera-space point, the normal, the light direction, the albedo and the photometric entries of ρ,
chained to the shape, colour and every ρ entry and contracted either forward
(:meth:`Formation.jacobian`: columns of ``∂r/∂x``, for Gauss–Newton models) or backward
(:meth:`Formation.gradient`: ``Σ_k w_k r_kᵀ ∂r_k/∂x``, the colour term's gradient, without forming
the columns). The landmarks' projection and its Jacobian (:func:`project_landmarks`,
:func:`landmark_jacobian`) are here too.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import numpy as np

from ..render import LUMINANCE
from ._params import RHO, RHO_NAMES, light_direction

__all__ = ["Rendering", "Formation", "euler_matrices", "euler_derivatives", "rendering", "forward", "form",
           "colour_energy", "colour_jacobian", "LandmarkProjection", "project_landmarks", "landmark_jacobian"]

#: Nearest depth (model units) in front of the camera that a point may have and be visible.
Z_MIN = 1e-3
#: Smallest squared length of a normal before it is normalised (a degenerate point's stays short).
NORMAL_MIN2 = 1e-3
#: How far inside the photo's last column and row a sample's pixel is clamped (px).
EDGE = 1.001


def euler_matrices(angles: np.ndarray) -> np.ndarray:
    """``Rz(c) @ Ry(b) @ Rx(a)`` for ``(..., 3)`` angles ``(a, b, c)`` → ``(..., 3, 3)``."""
    a, b, c = angles[..., 0], angles[..., 1], angles[..., 2]
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    out = np.empty(angles.shape[:-1] + (3, 3), dtype=np.float64)
    out[..., 0, 0] = cc * cb
    out[..., 0, 1] = cc * sb * sa - sc * ca
    out[..., 0, 2] = cc * sb * ca + sc * sa
    out[..., 1, 0] = sc * cb
    out[..., 1, 1] = sc * sb * sa + cc * ca
    out[..., 1, 2] = sc * sb * ca - cc * sa
    out[..., 2, 0] = -sb
    out[..., 2, 1] = cb * sa
    out[..., 2, 2] = cb * ca
    return out


def euler_derivatives(angles: np.ndarray) -> np.ndarray:
    """``d(Rz Ry Rx)/d(a, b, c)`` for one angle triple → ``(3, 3, 3)``."""
    a, b, c = angles
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
    ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    rz = np.array([[cc, -sc, 0], [sc, cc, 0], [0, 0, 1]])
    drx = np.array([[0, 0, 0], [0, -sa, -ca], [0, ca, -sa]])
    dry = np.array([[-sb, 0, cb], [0, 0, 0], [-cb, 0, -sb]])
    drz = np.array([[-sc, -cc, 0], [cc, -sc, 0], [0, 0, 0]])
    return np.stack([rz @ ry @ drx, rz @ dry @ rx, drz @ ry @ rx])


class Rendering(NamedTuple):
    """A member's camera, light and colour transform (any leading axes: one per member).

    ``Q`` (…, 3, 3) rotation and ``T`` (…, 3) translation of the pivot-centred points into the
    camera, ``f`` (…) focal length (px), ``d`` (…, 3) unit direction to the light, ``ambient``,
    ``diffuse``, ``gain``, ``offset`` (…, 3) per channel, ``specular``, ``shininess``,
    ``contrast`` (…).
    """

    Q: np.ndarray
    T: np.ndarray
    f: np.ndarray
    d: np.ndarray
    ambient: np.ndarray
    diffuse: np.ndarray
    specular: np.ndarray
    shininess: np.ndarray
    gain: np.ndarray
    offset: np.ndarray
    contrast: np.ndarray

    def astype(self, dtype) -> "Rendering":
        """The same rendering with every entry as C-contiguous ``dtype`` arrays."""
        return Rendering(*(np.ascontiguousarray(a, dtype) for a in self))


def rendering(rho: np.ndarray, R0: np.ndarray, T0: np.ndarray, f0: float) -> Rendering:
    """The :class:`Rendering` of ρ vectors ``(…, 24)`` about the initial pose ``R0, T0, f0``
    (ρ's pose entries are offsets from it: rotation angles, translation, log focal)."""
    take = lambda name, n=1: rho[..., RHO[name]:RHO[name] + n] if n > 1 else rho[..., RHO[name]]  # noqa: E731
    return Rendering(euler_matrices(rho[..., 0:3]) @ R0, T0 + rho[..., 3:6], f0 * np.exp(take("log_focal")),
                     light_direction(take("light_azimuth"), take("light_elevation")), take("ambient_r", 3),
                     take("diffuse_r", 3), take("specular"), take("shininess"), take("gain_r", 3),
                     take("offset_r", 3), take("contrast"))


def _push(coef: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """``Σ_n coef_n basis_n``: ``(k,)`` coefficients of a ``(k, 3, K)`` basis (one GEMV, no einsum set-up)."""
    return (coef @ basis.reshape(len(basis), math.prod(basis.shape[1:]))).reshape(basis.shape[1:])


def _pull(cotangent: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """``Σ_{c,k} cotangent_ck basis_nck`` per ``n``: a ``(3, K)`` cotangent through a ``(k, 3, K)`` basis."""
    return basis.reshape(len(basis), cotangent.size) @ cotangent.reshape(-1)


def _rows(a: np.ndarray) -> np.ndarray:
    """``(…, 3)`` per-member vectors as ``(…, 3, 1)`` columns against ``(…, 3, K)`` point arrays."""
    return np.asarray(a)[..., :, None]


def _per_member(a) -> np.ndarray:
    """``(…)`` per-member scalars as ``(…, 1)`` against ``(…, K)`` point arrays."""
    return np.asarray(a)[..., None]


def forward(S: np.ndarray, C: np.ndarray, m: np.ndarray, rend: Rendering, lit: np.ndarray, planes, width: int,
            height: int, cx: float, cy: float, *, specular: bool = True) -> "Formation":
    """The image formation of sample points: model colour, photo colour, residual and visibility.

    Parameters
    ----------
    S, C, m : (…, 3, K) arrays
        Pivot-centred object-space positions, albedos and (unnormalised) object-space normals; the
        dtype of ``S`` is the dtype of the whole pass (float64: the reference; float32: a population).
    rend : Rendering
        Per member, with the same leading axes.
    lit : (K,) array
        The share of the light each point receives (0 in the mouth's cavity).
    planes : three (H·W,) arrays
        The photo's colour planes (RGB in [0, 1]).
    width, height : int
        The photo's size (px).
    cx, cy : float
        The principal point (px).
    specular : bool
        False skips the specular term when every member's ``specular`` is 0 (its value is then 0;
        the derivatives need it, so only a caller of the energy alone may skip it).

    Returns
    -------
    Formation
    """
    dt = S.dtype.type
    Q = rend.Q
    Xc = Q @ S + _rows(rend.T)                                     # (…, 3, K) camera space
    z = Xc[..., 2, :]
    zc = np.maximum(z, dt(Z_MIN))                                  # a point behind the camera: finite u, v
    f = _per_member(rend.f)
    cx, cy = dt(cx), dt(cy)
    u = f * Xc[..., 0, :] / zc + cx
    v = f * Xc[..., 1, :] / zc + cy
    m_len = np.maximum(np.linalg.norm(m, axis=-2), dt(np.sqrt(NORMAL_MIN2)))
    n0 = m / m_len[..., None, :]                                   # the member's own unit normal (object space)
    N = Q @ n0
    d = rend.d
    ndl = (d[..., None, :] @ N)[..., 0, :]
    lam = lit * np.maximum(ndl, 0)
    amb, dif, ks = _rows(rend.ambient), _rows(rend.diffuse), np.asarray(rend.specular)[..., None, None]
    L = C * (amb + dif * lam[..., None, :])
    xlen = w = nw = rv = spec = None
    if specular or np.any(rend.specular != 0):
        xlen = np.linalg.norm(Xc, axis=-2)
        w = -Xc / xlen[..., None, :]                               # towards the camera
        nw = np.sum(N * w, -2)
        rv = np.maximum(2 * ndl * nw - (d[..., None, :] @ w)[..., 0, :], 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            spec = lit * np.where(rv > 0, rv ** _per_member(rend.shininess), 0.0)
        L = L + ks * dif * spec[..., None, :]
    G = _rows(rend.gain) * L
    con = np.asarray(rend.contrast)[..., None, None]
    M = con * np.eye(3, dtype=dt) + (1 - con) * np.outer(np.ones(3, dt), LUMINANCE.astype(dt))
    I = M @ G + _rows(rend.offset)
    valid = (u >= 0) & (u <= width - 1) & (v >= 0) & (v <= height - 1) & (z > Z_MIN)
    valid &= np.sum(N * Xc, -2) < 0                                # facing the camera
    uc = np.clip(u, 0, width - EDGE)
    vc = np.clip(v, 0, height - EDGE)
    x0 = uc.astype(np.int64)
    y0 = vc.astype(np.int64)
    fx, fy = uc - x0.astype(uc.dtype), vc - y0.astype(vc.dtype)
    i00 = y0 * width + x0
    w00, w01, w10, w11 = (1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy
    J = np.stack([w00 * p.take(i00) + w01 * p.take(i00 + 1) + w10 * p.take(i00 + width)
                  + w11 * p.take(i00 + width + 1) for p in planes], -2)
    return Formation(rend=rend, S=S, C=C, lit=lit, Xc=Xc, z=z, u=u, v=v, m_len=m_len, n0=n0, N=N, ndl=ndl,
                     lam=lam, xlen=xlen, w=w, nw=nw, rv=rv, spec=spec, L=L, G=G, M=M, I=I, J=J, res=J - I,
                     valid=valid, fx=fx, fy=fy, i00=i00, planes=planes, width=width, cx=cx, cy=cy)


def colour_energy(fm: "Formation", weights: np.ndarray, penalty: float) -> tuple[np.ndarray, np.ndarray]:
    """The colour term ``(1/K) Σ_k (w_k |r_k|² if visible else penalty)`` and the visible fraction,
    per member (float64), of a :func:`forward` pass with ``(K,)`` point weights ``w``."""
    sq = weights * np.sum(fm.res * fm.res, -2)
    return np.mean(np.where(fm.valid, sq, penalty), -1, dtype=np.float64), fm.valid.mean(-1)


class Formation:
    """The intermediates of one :func:`forward` pass, and (for one float64 vector made by
    :func:`form`) the derivatives of its residuals ``r = J − I`` (3, K).

    Attributes
    ----------
    u, v : (…, K) arrays
        The points' pixels.
    res : (…, 3, K) array
        ``r``, the photo's colour minus the model's (unweighted).
    valid : (…, K) bool array
        Inside the photo, in front of the camera and facing it.
    I, J : (…, 3, K) arrays
        The model's colour and the photo's.
    """

    def __init__(self, **parts) -> None:
        self.__dict__.update(parts)
        self.bases = None                  # set by form(): the points' basis rows and the vector's layout

    # ---------------------------------------------------------------- local derivatives
    def shade(self) -> np.ndarray:
        """``∂L/∂C`` (3, K): the light each channel of the albedo reflects, ``a + e λ``."""
        return _rows(self.rend.ambient) + _rows(self.rend.diffuse) * self.lam

    def photo_slopes(self) -> tuple[np.ndarray, np.ndarray]:
        """``∂J/∂u, ∂J/∂v`` (3, K): the bilinear photo's slopes at the points."""
        if getattr(self, "_slopes", None) is None:
            W, i = self.width, self.i00
            dt = self.fx.dtype
            I00, I01, I10, I11 = (np.stack([p.take(j).astype(dt) for p in self.planes]) for j in
                                  (i, i + 1, i + W, i + W + 1))
            fx, fy = self.fx, self.fy
            self._slopes = ((1 - fy) * (I01 - I00) + fy * (I11 - I10), (1 - fx) * (I10 - I00) + fx * (I11 - I01))
        return self._slopes

    def _specular_slopes(self):
        """``dspec/dρ_v`` and ``log ρ_v`` (K,) (0 where the highlight is off)."""
        rv, nu, lit = self.rv, self.rend.shininess, self.lit
        with np.errstate(divide="ignore", invalid="ignore"):
            dspec = lit * np.where(rv > 0, nu * rv ** (nu - 1), 0.0)
            logrv = np.where(rv > 0, np.log(np.where(rv > 0, rv, 1.0)), 0.0)
        return dspec, logrv

    def _highlight_geometry(self):
        """``∂ρ_v/∂X``, ``∂ρ_v/∂n``, ``∂ρ_v/∂d`` (3, K) (before the clamp at 0)."""
        N, w, d, ndl, nw = self.N, self.w, self.rend.d, self.ndl, self.nw
        refl = 2 * ndl * N - d[:, None]
        drv_dX = -(refl - np.sum(refl * w, 0) * w) / self.xlen
        return drv_dX, 2 * nw * d[:, None] + 2 * ndl * w, 2 * nw * N - w

    def _light_tangents(self) -> tuple[np.ndarray, np.ndarray]:
        """``∂d/∂azimuth``, ``∂d/∂elevation`` (3,)."""
        rho = self.bases["rho"]
        az, el = rho[RHO["light_azimuth"]], rho[RHO["light_elevation"]]
        return (np.array([np.cos(az) * np.cos(el), 0.0, np.sin(az) * np.cos(el)]),
                np.array([-np.sin(az) * np.sin(el), -np.cos(el), np.cos(az) * np.sin(el)]))

    def _photometric(self, logrv: np.ndarray) -> list:
        """The photometric ρ entries as ``(first name, channels, through, factors)``: each enters
        through ``L`` (``∂r/∂θ = −M diag(g) ∂L/∂θ``), ``G`` (``−M ∂G/∂θ``) or ``I`` (``−∂I/∂θ``), its
        derivative there (3, K) the product of ``factors`` (kept apart: both contractions multiply
        them in this order); a per-channel entry's derivative is row ``c`` for its channel ``c``."""
        rd = self.rend
        dif, ks = _rows(rd.diffuse), rd.specular
        return [("ambient_r", 3, "L", (self.C,)), ("diffuse_r", 3, "L", (self.C * self.lam + ks * self.spec,)),
                ("specular", 1, "L", (dif, self.spec)), ("shininess", 1, "L", (ks, dif, self.spec, logrv)),
                ("gain_r", 3, "G", (self.L,)), ("offset_r", 3, "I", (np.ones_like(self.G),)),
                ("contrast", 1, "I", (self.G - LUMINANCE @ self.G,))]

    # ---------------------------------------------------------------- backward: the gradient
    def gradient(self, weight: np.ndarray) -> np.ndarray:
        """``Σ_k weight_k r_kᵀ ∂r_k/∂x`` over the full vector ``[α, β, ρ]`` (the gradient of
        ``½ Σ_k weight_k |r_k|²``; ``weight`` (K,), 0 for a point that is not to count)."""
        b = self.bases
        ns, nc, r0 = b["layout"]
        rd, res, vm = self.rend, self.res, weight
        Q, d, f, gain, dif, ks = rd.Q, rd.d, rd.f, rd.gain, rd.diffuse, rd.specular
        Ju, Jv = self.photo_slopes()
        dspec, logrv = self._specular_slopes()
        gu = np.sum(res * Ju, 0) * vm                                  # d/du, d/dv of the photo side
        gv = np.sum(res * Jv, 0) * vm
        mres = (self.M.T @ res) * vm                                   # −d/dG
        qg = mres * gain[:, None]                                      # −d/dL
        grad = np.zeros(r0 + len(b["rho"]))
        if nc:
            grad[ns:ns + nc] = -_pull(qg * self.shade(), b["c_basis"])
        for name, n, through, factors in self._photometric(logrv):
            # the cotangent of L is −qg, of G −mres, of I −res·vm
            t = qg if through == "L" else mres if through == "G" else res * vm
            for factor in factors:
                t = t * factor
            at = r0 + RHO[name]
            if n == 3:
                grad[at:at + 3] = -np.sum(t, 1)
            else:
                grad[at] = -np.sum(t)
        lam_on = self.lit * (self.ndl > 0)
        h_lam = np.sum(qg * self.C * dif[:, None], 0) * lam_on        # −d/d(n·d)
        h_rv = np.sum(qg * ks * dif[:, None], 0) * dspec               # −d/dρ_v
        drv_dX, drv_dn, drv_dd = self._highlight_geometry()
        z, du, dv = self.z, self.u - self.cx, self.v - self.cy
        gX = np.empty((3, len(z)))                                     # d/dX: projection and view vector
        gX[0] = gu * f / z
        gX[1] = gv * f / z
        gX[2] = -(gu * du + gv * dv) / z
        gX -= h_rv * drv_dX
        gN = -h_lam * d[:, None] - h_rv * drv_dn
        gD = -np.sum(h_lam * self.N, 1) - np.sum(h_rv * drv_dd, 1)
        dd_daz, dd_del = self._light_tangents()
        grad[r0 + RHO["light_azimuth"]] = gD @ dd_daz
        grad[r0 + RHO["light_elevation"]] = gD @ dd_del
        grad[r0 + RHO["log_focal"]] = np.sum(gu * du + gv * dv)
        grad[r0 + 3:r0 + 6] = gX.sum(1)
        if ns:
            grad[:ns] = _pull(Q.T @ gX, b["s_basis"])
            qn = Q.T @ gN                                              # through the normals: n = Q m/|m|
            g_m = (qn - self.n0 * np.sum(qn * self.n0, 0)) / self.m_len
            grad[:ns] += _pull(g_m, b["n_basis"])
        for j, A in enumerate(b["dR"]):
            grad[r0 + j] = np.sum(gX * (A @ self.S)) + np.sum(gN * (A @ self.n0))
        return grad

    # ---------------------------------------------------------------- forward: the columns
    def colour_rows(self, which=slice(None)) -> np.ndarray:
        """``∂I/∂β`` ``(n, 3, K)`` for the colour coefficients ``which`` (the model's pixel is linear
        in the albedo: the points' shading and colour transform applied to their colour basis rows)."""
        dG = self.bases["c_basis"][which] * (self.rend.gain[:, None] * self.shade())[None]
        return np.einsum("ab,nbk->nak", self.M, dG)

    def jacobian(self, cols: np.ndarray | None = None) -> np.ndarray:
        """``∂r/∂x`` ``(3, K, len(cols))`` over the entries ``cols`` of ``[α, β, ρ]`` (default all)."""
        b = self.bases
        ns, nc, r0 = b["layout"]
        cols = np.arange(r0 + len(b["rho"])) if cols is None else np.asarray(cols, np.int64)
        rd = self.rend
        Q, d, f, gain, dif, ks = rd.Q, rd.d, rd.f, rd.gain, rd.diffuse, rd.specular
        Ju, Jv = self.photo_slopes()
        dspec, logrv = self._specular_slopes()
        Mg = -self.M * gain[None, :]                                   # ∂r/∂L (the same 3 × 3 at every point)
        lam_on = self.lit * (self.ndl > 0)
        h_lam, h_rv = self.C * dif[:, None] * lam_on, ks * dif[:, None] * dspec   # ∂L/∂(n·d), ∂L/∂ρ_v
        drv_dX, drv_dn, drv_dd = self._highlight_geometry()
        z, du, dv = self.z, self.u - self.cx, self.v - self.cy
        zero = np.zeros_like(z)
        dudX = np.stack([f / z, zero, -du / z])
        dvdX = np.stack([zero, f / z, -dv / z])
        # per point: ∂r/∂X, ∂r/∂n, ∂r/∂d (3 channels × 3 coordinates)
        dX = Ju[:, None] * dudX[None] + Jv[:, None] * dvdX[None] + np.einsum("ac,ck,dk->adk", Mg, h_rv, drv_dX)
        dN = np.einsum("ac,ck,dk->adk", Mg, h_lam, np.broadcast_to(d[:, None], self.N.shape)) + np.einsum(
            "ac,ck,dk->adk", Mg, h_rv, drv_dn)
        dd = np.einsum("ac,ck,dk->adk", Mg, h_lam, self.N) + np.einsum("ac,ck,dk->adk", Mg, h_rv, drv_dd)
        J = np.zeros((3, len(z), len(cols)))
        sel = np.flatnonzero(cols < ns)
        if len(sel):            # ∂r_a/∂α_i = Σ_d (∂r_a/∂S_d s_i,d + ∂r_a/∂m_d n_i,d): a product per channel
            dS = np.einsum("adk,de->aek", dX, Q)
            dm = np.einsum("adk,de->aek", dN, Q)
            dm = (dm - np.einsum("aek,ek,fk->afk", dm, self.n0, self.n0)) / self.m_len
            rows = np.concatenate([b["s_basis"][cols[sel]], b["n_basis"][cols[sel]]], 1)     # (i, 6, K)
            J[:, :, sel] = np.matmul(np.concatenate([dS, dm], 1).transpose(0, 2, 1)[:, :, None, :],
                                     rows.transpose(2, 1, 0)[None])[:, :, 0, :]
        sel = np.flatnonzero((cols >= ns) & (cols < ns + nc))
        if len(sel):
            J[:, :, sel] = -self.colour_rows(cols[sel] - ns).transpose(1, 2, 0)
        dd_daz, dd_del = self._light_tangents()
        photometric = {e[0]: e for e in self._photometric(logrv)}
        for jj in np.flatnonzero(cols >= r0):
            name = RHO_NAMES[cols[jj] - r0]
            axis = "xyz".find(name[-1]) if name[:-2] in ("rot", "trans") else -1
            if name.startswith("rot_"):
                A = b["dR"][axis]
                J[:, :, jj] = np.einsum("adk,dk->ak", dX, A @ self.S) + np.einsum("adk,dk->ak", dN, A @ self.n0)
            elif name.startswith("trans_"):
                J[:, :, jj] = dX[:, axis]
            elif name == "log_focal":
                J[:, :, jj] = Ju * du + Jv * dv
            elif name in ("light_azimuth", "light_elevation"):
                J[:, :, jj] = np.einsum("adk,d->ak", dd, dd_daz if name == "light_azimuth" else dd_del)
            else:
                first, n, through, factors = photometric[name if name in photometric else name[:-1] + "r"]
                t = functools.reduce(np.multiply, factors)
                c = "rgb".index(name[-1]) if n == 3 else slice(None)
                lhs = Mg if through == "L" else -self.M if through == "G" else -np.eye(3)
                if n == 3:
                    J[:, :, jj] = lhs[:, c:c + 1] * t[c]
                else:
                    J[:, :, jj] = lhs @ t
        return J


def form(obj, x_full: np.ndarray, points: np.ndarray | None = None) -> Formation:
    """The float64 reference :func:`forward` pass of one full vector ``x_full`` at an objective's
    sample points ``points`` (indices; default all), ready to be differentiated.

    Parameters
    ----------
    obj : Objective
        Its sample points' basis rows, linearised normals, pose, photo and cavity.
    x_full : (D,) array
    points : array of int, optional

    Returns
    -------
    Formation
    """
    x = np.asarray(x_full, np.float64)
    ns, nc, r0 = obj.ns, obj.nc, obj.layout.rho0
    idx = slice(None) if points is None else np.asarray(points)
    sb, cb, nb = obj.s_basis[:, :, idx], obj.c_basis[:, :, idx], obj.n_basis[:, :, idx]
    S = obj.s_mean[:, idx] + _push(x[:ns], sb)
    C = obj.c_mean[:, idx] + _push(x[ns:ns + nc], cb)
    m = obj.n_ref[:, idx] + _push(x[:ns] - obj.alpha_ref, nb)
    rho = x[r0:]
    rend = rendering(rho, obj.R0, obj.T0, obj.f0)
    fm = forward(S, C, m, rend, obj.lit[idx].astype(np.float64), obj._img_planes, obj.width, obj.height,
                 obj.camera0.cx, obj.camera0.cy)
    fm.bases = {"s_basis": sb, "c_basis": cb, "n_basis": nb, "layout": (ns, nc, r0), "rho": rho,
                "dR": [A @ obj.R0 for A in euler_derivatives(rho[0:3])]}
    return fm


def colour_jacobian(obj, x_full: np.ndarray, cols: np.ndarray | None = None):
    """The colour residuals ``r = I_photo − I_model`` of one photo's objective at ``x_full`` and their
    Jacobian: ``(r (3, K), valid (K,), J (3, K, len(cols)))`` over the single-photo vector's entries
    ``cols`` (default all). Both carry the points' robust weights (``√w r``, ``√w J``), as the energy
    has them; an invisible point's rows are 0 (its cost is the constant penalty).
    """
    fm = form(obj, x_full)
    J = fm.jacobian(cols)
    J[:, ~fm.valid] = 0.0
    sw = np.sqrt(obj.point_weights.astype(np.float64))
    return fm.res * sw, fm.valid, J * sw[None, :, None]


class LandmarkProjection(NamedTuple):
    """The model's landmark vertices seen by one vector's camera: object-space positions ``L``
    (3, n) about the pivot, camera-space ``X`` (3, n), pixels ``u, v`` (n,), and the camera
    ``Q``, ``f``, ``cx``, ``cy`` and rotation derivatives ``dR`` (3 of (3, 3))."""

    L: np.ndarray
    X: np.ndarray
    u: np.ndarray
    v: np.ndarray
    Q: np.ndarray
    f: float
    cx: float
    cy: float
    dR: list

    def backward(self, gu: np.ndarray, gv: np.ndarray, lm_basis: np.ndarray, grad: np.ndarray, ns: int,
                 r0: int) -> None:
        """Add ``Σ_j gu_j ∂u_j/∂x + gv_j ∂v_j/∂x`` to the full gradient ``grad`` in place."""
        z, du, dv, f = self.X[2], self.u - self.cx, self.v - self.cy, self.f
        gX = np.stack([gu * f / z, gv * f / z, -(gu * du + gv * dv) / z])
        grad[r0 + RHO["log_focal"]] += np.sum(gu * du + gv * dv)
        grad[r0 + 3:r0 + 6] += gX.sum(1)
        if ns:
            grad[:ns] += _pull(self.Q.T @ gX, lm_basis)
        for j, A in enumerate(self.dR):
            grad[r0 + j] += np.sum(gX * (A @ self.L))


def project_landmarks(obj, x_full: np.ndarray) -> LandmarkProjection:
    """The :class:`LandmarkProjection` of an objective's landmark vertices at ``x_full``."""
    x = np.asarray(x_full, np.float64)
    ns, r0 = obj.ns, obj.layout.rho0
    rho = x[r0:]
    Q = euler_matrices(rho[0:3]) @ obj.R0
    f, cx, cy = obj.f0 * np.exp(rho[RHO["log_focal"]]), obj.camera0.cx, obj.camera0.cy
    L = obj.lm_mean + _push(x[:ns], obj.lm_basis)                                # (3, n)
    X = Q @ L + (obj.T0 + rho[3:6])[:, None]
    u, v = f * X[0] / X[2] + cx, f * X[1] / X[2] + cy
    return LandmarkProjection(L, X, u, v, Q, f, cx, cy, [A @ obj.R0 for A in euler_derivatives(rho[0:3])])


def landmark_jacobian(obj, x_full: np.ndarray, cols: np.ndarray):
    """The landmark residuals (projected landmark vertex − given landmark, px) of one photo's
    objective at ``x_full`` and their Jacobian: ``(d (n, 2), J (n, 2, len(cols)))`` over the
    single-photo vector's entries ``cols``."""
    ns, r0 = obj.ns, obj.layout.rho0
    cols = np.asarray(cols, np.int64)
    p = project_landmarks(obj, x_full)
    z, f = p.X[2], p.f
    d = np.stack([p.u, p.v], 1) - obj.landmarks2d
    zero = np.zeros_like(z)
    dP = np.stack([np.stack([f / z, zero, -(p.u - p.cx) / z], 1), np.stack([zero, f / z, -(p.v - p.cy) / z], 1)], 1)
    J = np.zeros((len(z), 2, len(cols)))
    sel = cols < ns
    if np.any(sel):
        J[:, :, sel] = np.einsum("lad,de,iel->lai", dP, p.Q, obj.lm_basis[cols[sel]])
    for jj in np.flatnonzero(cols >= r0):
        name = RHO_NAMES[cols[jj] - r0]
        if name.startswith("rot_"):
            J[:, :, jj] = np.einsum("lad,dl->la", dP, p.dR["xyz".index(name[-1])] @ p.L)
        elif name.startswith("trans_"):
            J[:, :, jj] = dP[:, :, "xyz".index(name[-1])]
        elif name == "log_focal":
            J[:, :, jj] = np.stack([p.u - p.cx, p.v - p.cy], 1)
    return d, J

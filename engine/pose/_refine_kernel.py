"""The robust Levenberg–Marquardt pose step of :func:`engine.pose._landmark_fit._refine_pose`, compiled.

The MAP start runs the pose step five times at each of 24 focal lengths, about a thousand small
iterations over 68 landmarks; in numpy each iteration is some forty calls on tiny arrays, and
together they were most of the start's time. This is the same algorithm in one compiled loop
(numba): the same robust cost, IRLS weights, damping schedule, acceptance rule and stopping rule,
with the rotation increment as cv2.Rodrigues computes it. It covers independent landmarks (the
default); the equicorrelated likelihood (``landmark_correlation="group"``) keeps the numpy path,
as does a machine without numba (:func:`refine_pose` returns None).
"""

from __future__ import annotations

import numpy as np

from .._numba import BROKEN, CACHE, HAVE_NUMBA, fail

__all__ = ["refine_pose", "preload"]


def refine_pose(R, t, f, cx, cy, pts, lm, inv_s2, nu, iterations):
    """``(R, t)`` after at most ``iterations`` robust LM steps at the fixed focal ``f``, or None
    when the compiled kernel is unavailable (the caller then runs its numpy loop)."""
    if not HAVE_NUMBA or BROKEN:
        return None
    R_out, t_out = np.array(R, np.float64), np.array(t, np.float64)
    try:
        _refine(R_out, t_out, float(f), float(cx), float(cy), np.ascontiguousarray(pts, np.float64),
                np.ascontiguousarray(lm, np.float64), np.ascontiguousarray(inv_s2, np.float64), float(nu),
                int(iterations))
    except Exception as exc:  # pragma: no cover - a numba/LLVM problem on this machine: numpy
        fail(exc)
        return None
    return R_out, t_out


def preload() -> None:
    """Load the cached kernel now (``facefit fit`` does it while its landmarks are detected)."""
    pts = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    refine_pose(np.eye(3), np.array([0.0, 0.0, 10.0]), 100.0, 0.0, 0.0, pts, pts[:, :2] * 10.0,
                np.ones(3), 2.0, 1)


if HAVE_NUMBA:
    from numba import njit

    @njit(cache=CACHE)
    def _cost(R, t, f, cx, cy, pts, lm, inv_s2, nu, Xc, r, q):  # pragma: no cover - compiled
        """The landmark part of the MAP cost at ``(R, t)``; fills the camera points, residuals and
        ``|r|²/σ²``; ``inf`` for a non-finite point or one at or behind the lens."""
        total = 0.0
        for j in range(pts.shape[0]):
            for a in range(3):
                Xc[j, a] = R[a, 0] * pts[j, 0] + R[a, 1] * pts[j, 1] + R[a, 2] * pts[j, 2] + t[a]
            z = Xc[j, 2]
            if not (np.isfinite(Xc[j, 0]) and np.isfinite(Xc[j, 1]) and np.isfinite(z)) or z <= 1e-3:
                return np.inf
            r[j, 0] = f * Xc[j, 0] / z + cx - lm[j, 0]
            r[j, 1] = f * Xc[j, 1] / z + cy - lm[j, 1]
            q[j] = (r[j, 0] * r[j, 0] + r[j, 1] * r[j, 1]) * inv_s2[j]
            total += 0.5 * (nu + 2.0) * np.log1p(q[j] / nu) if nu > 0.0 else 0.5 * q[j]
        return total

    @njit(cache=CACHE)
    def _rodrigues(v, out):  # pragma: no cover - compiled
        """The rotation of the rotation vector ``v``, as cv2.Rodrigues makes it."""
        theta = np.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
        for a in range(3):
            for b in range(3):
                out[a, b] = 1.0 if a == b else 0.0
        if theta < 2.220446049250313e-16:
            return
        c, s = np.cos(theta), np.sin(theta)
        c1 = 1.0 - c
        x, y, z = v[0] / theta, v[1] / theta, v[2] / theta
        out[0, 0], out[0, 1], out[0, 2] = c + c1 * x * x, c1 * x * y - s * z, c1 * x * z + s * y
        out[1, 0], out[1, 1], out[1, 2] = c1 * x * y + s * z, c + c1 * y * y, c1 * y * z - s * x
        out[2, 0], out[2, 1], out[2, 2] = c1 * x * z - s * y, c1 * y * z + s * x, c + c1 * z * z

    @njit(cache=CACHE)
    def _solve_spd(A, g, step):  # pragma: no cover - compiled
        """``step = −A⁻¹ g`` by Cholesky (A 6 × 6, positive definite once damped); False if it is not."""
        n = A.shape[0]
        L = np.zeros((n, n))
        for i in range(n):
            for j in range(i + 1):
                s = A[i, j]
                for k in range(j):
                    s -= L[i, k] * L[j, k]
                if i == j:
                    if not (s > 0.0):
                        return False
                    L[i, i] = np.sqrt(s)
                else:
                    L[i, j] = s / L[j, j]
        y = np.empty(n)
        for i in range(n):
            s = -g[i]
            for k in range(i):
                s -= L[i, k] * y[k]
            y[i] = s / L[i, i]
        for i in range(n - 1, -1, -1):
            s = y[i]
            for k in range(i + 1, n):
                s -= L[k, i] * step[k]
            step[i] = s / L[i, i]
        for i in range(n):
            if not np.isfinite(step[i]):
                return False
        return True

    @njit(cache=CACHE)
    def _refine(R, t, f, cx, cy, pts, lm, inv_s2, nu, iterations):  # pragma: no cover - compiled
        # in place on R, t: left-multiplied rotation increments ω and translation steps δt, each
        # taken only when it does not raise the robust cost; damping ×10 on a refusal, ÷10 on a step
        n = pts.shape[0]
        Xc, r, q = np.empty((n, 3)), np.empty((n, 2)), np.empty(n)
        Xn, rn, qn = np.empty((n, 3)), np.empty((n, 2)), np.empty(n)
        H, A, g, step = np.empty((6, 6)), np.empty((6, 6)), np.empty(6), np.empty(6)
        Ju, Jv = np.empty(6), np.empty(6)
        dR, Rn, tn = np.empty((3, 3)), np.empty((3, 3)), np.empty(3)
        cost = _cost(R, t, f, cx, cy, pts, lm, inv_s2, nu, Xc, r, q)
        damping = 1e-6
        for _ in range(iterations):
            if not np.isfinite(cost):
                break
            H[:] = 0.0
            g[:] = 0.0
            for j in range(n):
                z = Xc[j, 2]
                w = 2.0 * (0.5 * (nu + 2.0) / (nu + q[j]) if nu > 0.0 else 0.5) * inv_s2[j]   # IRLS
                # the point rotated, R p_j; d(R p)/dω = −[R p]×, chained with the projection's rows
                y0 = R[0, 0] * pts[j, 0] + R[0, 1] * pts[j, 1] + R[0, 2] * pts[j, 2]
                y1 = R[1, 0] * pts[j, 0] + R[1, 1] * pts[j, 1] + R[1, 2] * pts[j, 2]
                y2 = R[2, 0] * pts[j, 0] + R[2, 1] * pts[j, 1] + R[2, 2] * pts[j, 2]
                a0, a2 = f / z, -f * Xc[j, 0] / (z * z)
                b1, b2 = f / z, -f * Xc[j, 1] / (z * z)
                Ju[0], Ju[1], Ju[2], Ju[3], Ju[4], Ju[5] = a2 * y1, a0 * y2 - a2 * y0, -a0 * y1, a0, 0.0, a2
                Jv[0], Jv[1], Jv[2], Jv[3], Jv[4], Jv[5] = b2 * y1 - b1 * y2, -b2 * y0, b1 * y0, 0.0, b1, b2
                for a in range(6):
                    g[a] += w * (Ju[a] * r[j, 0] + Jv[a] * r[j, 1])
                    for b in range(6):
                        H[a, b] += w * (Ju[a] * Ju[b] + Jv[a] * Jv[b])
            trace = H[0, 0] + H[1, 1] + H[2, 2] + H[3, 3] + H[4, 4] + H[5, 5]
            accepted = False
            for _try in range(8):
                A[:] = H
                for a in range(6):
                    A[a, a] += damping * (trace / 6.0 + 1e-12)
                if not _solve_spd(A, g, step):
                    damping *= 10.0
                    continue
                _rodrigues(step[:3], dR)
                for a in range(3):
                    tn[a] = t[a] + step[3 + a]
                    for b in range(3):
                        Rn[a, b] = dR[a, 0] * R[0, b] + dR[a, 1] * R[1, b] + dR[a, 2] * R[2, b]
                new = _cost(Rn, tn, f, cx, cy, pts, lm, inv_s2, nu, Xn, rn, qn)
                if new <= cost:
                    R[:] = Rn
                    t[:] = tn
                    Xc[:] = Xn
                    r[:] = rn
                    q[:] = qn
                    cost = new
                    damping = max(damping / 10.0, 1e-9)
                    accepted = True
                    break
                damping *= 10.0
            if not accepted:
                break
            if np.sqrt(np.sum(step * step)) < 1e-7:
                break

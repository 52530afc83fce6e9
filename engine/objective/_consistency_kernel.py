"""The batched photo-consistency energy (:meth:`PhotoConsistency.energy_full`), compiled.

After one GEMM synthesises every member's points, each member's two projections, bilinear lookups,
gain and squared residuals are some sixty flops per point; in numpy they are ~50 passes over
``(P, M)`` temporaries, here one loop. float64 throughout, like the numpy path it replaces (tested
to agree); no ``fastmath`` and no ``parallel``, so the cached code gives the same bits in every
process. Without numba :func:`consistency_energy` returns None and the caller uses numpy.
"""

from __future__ import annotations

import numpy as np

from .._numba import BROKEN, CACHE, HAVE_NUMBA, fail

__all__ = ["consistency_energy", "preload"]


def consistency_energy(S, cams, planes, sizes, penalty):
    """``(P,)`` energies, or None without the compiled kernel.

    ``S`` (P, 3, M) points about the pivot; ``cams`` per photo ``(Q (P, 3, 3), T (P, 3), f (P,), cx, cy)``;
    ``planes`` per photo its three flat colour planes (float32); ``sizes`` per photo ``(width, height)``.
    """
    if not HAVE_NUMBA or BROKEN:
        return None
    (Qa, Ta, fa, cxa, cya), (Qb, Tb, fb, cxb, cyb) = cams
    out = np.empty(S.shape[0])
    try:
        _energy(np.ascontiguousarray(S, np.float64), np.ascontiguousarray(Qa, np.float64),
                np.ascontiguousarray(Ta, np.float64), np.ascontiguousarray(fa, np.float64), float(cxa), float(cya),
                np.ascontiguousarray(Qb, np.float64), np.ascontiguousarray(Tb, np.float64),
                np.ascontiguousarray(fb, np.float64), float(cxb), float(cyb),
                planes[0][0], planes[0][1], planes[0][2], int(sizes[0][0]), int(sizes[0][1]),
                planes[1][0], planes[1][1], planes[1][2], int(sizes[1][0]), int(sizes[1][1]),
                float(penalty), out)
    except Exception as exc:  # pragma: no cover - a numba/LLVM problem on this machine: numpy
        fail(exc)
        return None
    return out


def preload() -> None:
    """Load the cached kernel now (a fit of photos of one moment calls it first in its first generation)."""
    S = np.zeros((1, 3, 1))
    S[0, 2, 0] = 10.0
    eye = np.eye(3)[None]
    plane = np.zeros(4, np.float32)
    cam = (eye, np.zeros((1, 3)), np.ones(1), 0.5, 0.5)
    consistency_energy(S, (cam, cam), ((plane, plane, plane), (plane, plane, plane)), ((2, 2), (2, 2)), 1.0)


if HAVE_NUMBA:
    from numba import njit

    @njit(cache=CACHE, nogil=True)
    def _sample(r, g, b, w, h, u, v, out, k):  # pragma: no cover - compiled
        """Bilinear colour at ``(u, v)`` into ``out[:, k]``; False outside the image."""
        if not (u >= 0.0 and u <= w - 1 and v >= 0.0 and v <= h - 1):
            return False
        uc = min(u, w - 1.001)
        vc = min(v, h - 1.001)
        x0 = int(uc)
        y0 = int(vc)
        fx = uc - x0
        fy = vc - y0
        i = y0 * w + x0
        for c in range(3):
            p = r if c == 0 else (g if c == 1 else b)
            a00 = np.float64(p[i])
            a01 = np.float64(p[i + 1])
            a10 = np.float64(p[i + w])
            a11 = np.float64(p[i + w + 1])
            top = a00 + fx * (a01 - a00)
            bottom = a10 + fx * (a11 - a10)
            out[c, k] = top + fy * (bottom - top)
        return True

    @njit(cache=CACHE, nogil=True)
    def _energy(S, Qa, Ta, fa, cxa, cya, Qb, Tb, fb, cxb, cyb, ra, ga, ba, wa, ha, rb, gb, bb, wb, hb,
                penalty, out):  # pragma: no cover - compiled
        P = S.shape[0]
        M = S.shape[2]
        Ia = np.empty((3, M))
        Ib = np.empty((3, M))
        valid = np.empty(M, np.bool_)
        for p in range(P):
            num = np.zeros(3)
            den = np.zeros(3)
            for k in range(M):
                x, y, z = S[p, 0, k], S[p, 1, k], S[p, 2, k]
                ok = True
                for cam in range(2):
                    Q = Qa if cam == 0 else Qb
                    T = Ta if cam == 0 else Tb
                    X = Q[p, 0, 0] * x + Q[p, 0, 1] * y + Q[p, 0, 2] * z + T[p, 0]
                    Y = Q[p, 1, 0] * x + Q[p, 1, 1] * y + Q[p, 1, 2] * z + T[p, 1]
                    Z = Q[p, 2, 0] * x + Q[p, 2, 1] * y + Q[p, 2, 2] * z + T[p, 2]
                    if not Z > 1e-3:
                        ok = False
                        break
                    if cam == 0:
                        ok = _sample(ra, ga, ba, wa, ha, fa[p] * X / Z + cxa, fa[p] * Y / Z + cya, Ia, k)
                    else:
                        ok = _sample(rb, gb, bb, wb, hb, fb[p] * X / Z + cxb, fb[p] * Y / Z + cyb, Ib, k)
                    if not ok:
                        break
                valid[k] = ok
                if ok:
                    for c in range(3):
                        num[c] += Ia[c, k] * Ib[c, k]
                        den[c] += Ib[c, k] * Ib[c, k]
            gain = np.ones(3)
            for c in range(3):
                if den[c] > 1e-12:
                    gain[c] = num[c] / den[c]
            total = 0.0
            for k in range(M):
                if valid[k]:
                    s = 0.0
                    for c in range(3):
                        d = Ia[c, k] - gain[c] * Ib[c, k]
                        s += d * d
                    total += s
                else:
                    total += penalty
            out[p] = total / M

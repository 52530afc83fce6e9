"""The per-point part of the batched energy, fused into one compiled loop (numba).

After the two GEMMs that synthesise shape and colour at the sample points, everything else —
rigid transform, projection, normal rotation, Phong shading, colour transform, bilinear sampling
of the photo, visibility test and the squared residual — is a few dozen flops per point. In numpy
that is ~100 passes over ``(P, K)`` temporaries (memory bound, ~5x slower than the GEMMs); fused
here it is one pass. :func:`colour_energy` falls back to ``None`` when numba is missing, and the
caller then uses its numpy path (same formulas, tested to agree).
"""

from __future__ import annotations

import os

import numpy as np

try:  # numba is a dependency, but keep the engine importable without it
    from numba import njit, prange
    HAVE_NUMBA = True
except Exception:  # pragma: no cover - exercised only without numba
    HAVE_NUMBA = False


# cache the compiled kernel next to this file when that is writable (or where NUMBA_CACHE_DIR says);
# a read-only install compiles once per process instead of failing
_CACHE = os.access(os.path.dirname(os.path.abspath(__file__)), os.W_OK) or bool(os.environ.get("NUMBA_CACHE_DIR"))
_BROKEN: list[str] = []

_ONE = np.float32(1.0)
_TWO = np.float32(2.0)
_ZERO = np.float32(0.0)
_ZMIN = np.float32(1e-3)
_EDGE = np.float32(1e-3)

if HAVE_NUMBA:
    @njit(parallel=True, fastmath=True, cache=_CACHE)
    def _colour_energy(S, C, Sm, Cm, Q, T, f, d, amb, dif, ks, nu, gain, off, con, normals, img, width,
                       umax, vmax, cx, cy, penalty, lum, out_e, out_vis):  # pragma: no cover - compiled
        # all per-point arithmetic in float32 (the inputs are float32; constants are float32 globals)
        P = S.shape[0]
        K = normals.shape[1]
        for p in prange(P):
            acc = 0.0
            nvis = 0
            q00, q01, q02 = Q[p, 0, 0], Q[p, 0, 1], Q[p, 0, 2]
            q10, q11, q12 = Q[p, 1, 0], Q[p, 1, 1], Q[p, 1, 2]
            q20, q21, q22 = Q[p, 2, 0], Q[p, 2, 1], Q[p, 2, 2]
            t0, t1, t2 = T[p, 0], T[p, 1], T[p, 2]
            dx, dy, dz = d[p, 0], d[p, 1], d[p, 2]
            a0, a1, a2 = amb[p, 0], amb[p, 1], amb[p, 2]
            e0, e1, e2 = dif[p, 0], dif[p, 1], dif[p, 2]
            h0, h1, h2 = gain[p, 0], gain[p, 1], gain[p, 2]
            o0, o1, o2 = off[p, 0], off[p, 1], off[p, 2]
            fp = f[p]
            kp = ks[p]
            nup = nu[p]
            c = con[p]
            use_spec = kp != _ZERO
            # branch-free body (selects instead of `continue`) so that LLVM can vectorise it
            for k in range(K):
                # the means are added here rather than by a separate pass over the GEMM output
                sx, sy, sz = S[p, k] + Sm[k], S[p, K + k] + Sm[K + k], S[p, 2 * K + k] + Sm[2 * K + k]
                Z = q20 * sx + q21 * sy + q22 * sz + t2
                X = q00 * sx + q01 * sy + q02 * sz + t0
                Y = q10 * sx + q11 * sy + q12 * sz + t1
                iz = _ONE / max(Z, _ZMIN)
                u = fp * X * iz + cx
                v = fp * Y * iz + cy
                n0x, n0y, n0z = normals[0, k], normals[1, k], normals[2, k]
                nx = q00 * n0x + q01 * n0y + q02 * n0z
                ny = q10 * n0x + q11 * n0y + q12 * n0z
                nz = q20 * n0x + q21 * n0y + q22 * n0z
                nX = nx * X + ny * Y + nz * Z
                ok = (Z > _ZMIN) & (u >= _ZERO) & (u <= umax) & (v >= _ZERO) & (v <= vmax) & (nX < _ZERO)
                ndl = nx * dx + ny * dy + nz * dz
                lam = max(ndl, _ZERO)
                spec = _ZERO
                if use_spec:
                    il = _ONE / np.sqrt(X * X + Y * Y + Z * Z)
                    rv = max((dx * X + dy * Y + dz * Z - _TWO * ndl * nX) * il, _ZERO)
                    spec = kp * rv ** nup
                uc = min(max(u, _ZERO), umax - _EDGE)
                vc = min(max(v, _ZERO), vmax - _EDGE)
                x0 = int(uc)
                y0 = int(vc)
                fx = uc - np.float32(x0)
                fy = vc - np.float32(y0)
                i00 = y0 * width + x0
                i10 = i00 + width
                w00 = (_ONE - fx) * (_ONE - fy)
                w01 = fx * (_ONE - fy)
                w10 = (_ONE - fx) * fy
                w11 = fx * fy
                g0 = h0 * ((C[p, k] + Cm[k]) * (a0 + e0 * lam) + e0 * spec)
                g1 = h1 * ((C[p, K + k] + Cm[K + k]) * (a1 + e1 * lam) + e1 * spec)
                g2 = h2 * ((C[p, 2 * K + k] + Cm[2 * K + k]) * (a2 + e2 * lam) + e2 * spec)
                if c != _ONE:
                    lg = (_ONE - c) * (lum[0] * g0 + lum[1] * g1 + lum[2] * g2)
                    g0 = c * g0 + lg
                    g1 = c * g1 + lg
                    g2 = c * g2 + lg
                r0 = (w00 * img[i00, 0] + w01 * img[i00 + 1, 0] + w10 * img[i10, 0]
                      + w11 * img[i10 + 1, 0]) - g0 - o0
                r1 = (w00 * img[i00, 1] + w01 * img[i00 + 1, 1] + w10 * img[i10, 1]
                      + w11 * img[i10 + 1, 1]) - g1 - o1
                r2 = (w00 * img[i00, 2] + w01 * img[i00 + 1, 2] + w10 * img[i10, 2]
                      + w11 * img[i10 + 1, 2]) - g2 - o2
                sq = r0 * r0 + r1 * r1 + r2 * r2
                acc += sq if ok else penalty
                nvis += 1 if ok else 0
            out_e[p] = acc / K
            out_vis[p] = nvis / K


def colour_energy(S, C, Sm, Cm, Q, T, f, d, amb, dif, ks, nu, gain, off, con, normals, img, width, height,
                  cx, cy, penalty, lum):
    """Mean colour energy and visible fraction per member, or ``None`` without numba.

    ``S``/``C`` are ``(P, 3K)`` planar float32 (x of all points, then y, then z) *without* their
    means ``Sm``/``Cm`` ``(3K,)``, which the kernel adds; the rest are
    per-member parameters (float32) and the ``(3, K)`` object-space normals.
    """
    if not HAVE_NUMBA or _BROKEN:
        return None
    P = S.shape[0]
    out_e = np.empty(P, np.float64)
    out_vis = np.empty(P, np.float64)
    f32 = np.float32
    try:
        _colour_energy(S, C, Sm, Cm, Q, T, f, d, amb, dif, ks, nu, gain, off, con, normals, img, int(width),
                       f32(width - 1), f32(height - 1), f32(cx), f32(cy), f32(penalty), lum, out_e, out_vis)
    except Exception as exc:  # pragma: no cover - a numba/LLVM problem on this machine: use numpy
        import warnings
        _BROKEN.append(repr(exc))
        warnings.warn(f"numba kernel unavailable ({exc!r}); using the slower numpy path", RuntimeWarning)
        return None
    return out_e, out_vis

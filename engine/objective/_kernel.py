"""The per-point part of the batched energy, fused into one compiled loop (numba).

After the two GEMMs that synthesise shape and colour at the sample points, everything else —
rigid transform, projection, normal rotation, Phong shading, colour transform, bilinear sampling
of the photo, visibility test and the squared residual — is a few dozen flops per point: in numpy
~100 memory-bound passes over ``(P, K)`` temporaries, fused here one pass. :func:`colour_energy`
falls back to ``None`` when numba is missing, and the caller then uses its numpy path (same
formulas, tested to agree). :func:`landmark_energy` does the same for the 68 landmarks (float64,
like the numpy path and the gradient).

Integer-power specular, means folded into the GEMMs, unsigned flat-image indices, a forced vector
shape per instruction set and ``parallel=True`` are each there because they measured faster with
``python -m engine.bench.fit --experiments none --speed`` (figures: ``docs/fitting.md``, "Batched objective speed").
``nogil`` lets two threads run halves of a population at once (``set_population_threads``).

Reproducibility: with ``parallel=True`` numba compiles the loop body twice — once as the parfor's
own library, which the compiling process runs, and once inlined into the cached object, which
every later process runs. Under ``fastmath`` the two copies round differently (seen: a seeded fit
E 0.005631 in the compiling process, 0.005380 after). So when the kernel can be cached and is not
yet, :func:`_load_kernel` builds it in a child process and this process loads it from the cache:
every process runs the same machine code (``tests/test_kernel_determinism.py``).
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
from contextlib import contextmanager

import numpy as np

from .._numba import BROKEN, CACHE, HAVE_NUMBA, fail

_BROKEN = BROKEN          # the one list of failures, under the name this module always had

if HAVE_NUMBA:
    from numba import njit, prange

_CALLED: set = set()            # colour kernels that have been compiled/loaded in this process
_FIRST_CALL_LOCK = threading.Lock()

_ONE = np.float32(1.0)
_TWO = np.float32(2.0)
_ZERO = np.float32(0.0)
_ZMIN = np.float32(1e-3)
_EDGE = np.float32(1e-3)
_MAX_INT_EXPONENT = 64          # 6 bits: r, r², r⁴, …, r³²
_U1, _U2, _U3, _U4, _U5 = (np.uint32(i) for i in range(1, 6))

# LLVM's cost model under-vectorises the kernel's loop (its 64-bit index arithmetic and gathers look
# expensive). Forcing the vector shape that measured fastest for the instruction set (docs/speed.md)
# nearly halves the kernel's time: 16 float32 lanes × 2 interleaved with AVX-512, 8 × 1
# with AVX2 (where 16-lane or interleaved loops spill registers). These are process-wide LLVM
# options, so they are set only around the first call of each colour kernel (which compiles it, or
# loads it from numba's cache — the cached machine code keeps the width) and reset to LLVM's
# defaults ("0" = let the cost model choose) straight after. Other CPUs keep the defaults.
_VECTOR_SHAPES = (("+avx512f", 16, 2), ("+avx2", 8, 1))   # (CPU feature, width, interleave), first match


def _vector_shape() -> tuple[int, int] | None:
    """The forced (width, interleave) for this CPU, or None for LLVM's own choice."""
    try:
        import llvmlite.binding as llvm
        features = set(llvm.get_host_cpu_features().flatten().split(","))
    except Exception:  # pragma: no cover - no llvmlite features query: keep the defaults
        return None
    return next(((w, i) for flag, w, i in _VECTOR_SHAPES if flag in features), None)


@contextmanager
def _wide_vectors():
    shape = _vector_shape()
    if shape is None:
        yield
        return
    import llvmlite.binding as llvm
    llvm.set_option("", f"-force-vector-width={shape[0]}")
    llvm.set_option("", f"-force-vector-interleave={shape[1]}")
    try:
        with _without_llvm_remarks():
            yield
    finally:
        llvm.set_option("", "-force-vector-width=0")
        llvm.set_option("", "-force-vector-interleave=0")


@contextmanager
def _without_llvm_remarks():
    """Drop LLVM's "remark: … loop not vectorized" lines (written to fd 2 for the loops of numba's
    parallel wrapper that cannot take the forced width; harmless) and pass anything else through."""
    import sys
    import tempfile
    try:
        sys.stderr.flush()
        saved = os.dup(2)
        tmp = tempfile.TemporaryFile()
        os.dup2(tmp.fileno(), 2)
    except Exception:  # pragma: no cover - no usable fd 2: nothing to filter
        yield
        return
    try:
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        tmp.seek(0)
        kept = [line for line in tmp.read().splitlines(True) if not line.startswith(b"remark:")]
        tmp.close()
        if kept:
            os.write(2, b"".join(kept))


def _make_colour_kernel(integer_exponent: bool):
    """The fused kernel; ``integer_exponent`` (a compile-time constant of the closure, part of
    numba's cache key) selects the power-by-squaring specular term instead of ``powf``."""

    @njit(parallel=True, fastmath=True, cache=CACHE, nogil=True)
    def kernel(S, C, Q, T, f, d, amb, dif, ks, nu, gain, off, con, normals, wts, lit, img, width,
               umax, vmax, cx, cy, penalty, lum, out_e, out_vis):  # pragma: no cover - compiled
        # all per-point arithmetic in float32 (the inputs are float32; constants are float32 globals)
        P = S.shape[0]
        K = S.shape[1] // 3
        W32 = np.int32(width)
        W3 = np.uint32(3 * width)
        MASK = np.uint32(0x7FFFFFFF)
        for p in prange(P):
            acc = _ZERO
            nvis = np.int32(0)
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
            # bits of an integer exponent (unused by the powf version)
            n_int = int(nup)
            b0, b1, b2 = (n_int & 1) != 0, (n_int & 2) != 0, (n_int & 4) != 0
            b3, b4, b5 = (n_int & 8) != 0, (n_int & 16) != 0, (n_int & 32) != 0
            # branch-free body (selects instead of `continue`) so that LLVM can vectorise it
            for k in range(K):
                sx, sy, sz = S[p, k], S[p, K + k], S[p, 2 * K + k]
                Z = q20 * sx + q21 * sy + q22 * sz + t2
                X = q00 * sx + q01 * sy + q02 * sz + t0
                Y = q10 * sx + q11 * sy + q12 * sz + t1
                iz = _ONE / max(Z, _ZMIN)
                u = fp * X * iz + cx
                v = fp * Y * iz + cy
                # the member's own (unnormalised) object-space normal: shading follows the shape
                m0x, m0y, m0z = normals[p, k], normals[p, K + k], normals[p, 2 * K + k]
                im = _ONE / np.sqrt(max(m0x * m0x + m0y * m0y + m0z * m0z, _ZMIN))
                n0x, n0y, n0z = m0x * im, m0y * im, m0z * im
                nx = q00 * n0x + q01 * n0y + q02 * n0z
                ny = q10 * n0x + q11 * n0y + q12 * n0z
                nz = q20 * n0x + q21 * n0y + q22 * n0z
                nX = nx * X + ny * Y + nz * Z
                ok = (Z > _ZMIN) & (u >= _ZERO) & (u <= umax) & (v >= _ZERO) & (v <= vmax) & (nX < _ZERO)
                ndl = nx * dx + ny * dy + nz * dz
                lk = lit[k]
                lam = lk * max(ndl, _ZERO)
                spec = _ZERO
                if use_spec:
                    il = _ONE / np.sqrt(X * X + Y * Y + Z * Z)
                    rv = max((dx * X + dy * Y + dz * Z - _TWO * ndl * nX) * il, _ZERO)
                    if integer_exponent:
                        r2 = rv * rv
                        r4 = r2 * r2
                        r8 = r4 * r4
                        r16 = r8 * r8
                        r32 = r16 * r16
                        pw = (((rv if b0 else _ONE) * (r2 if b1 else _ONE))
                              * ((r4 if b2 else _ONE) * (r8 if b3 else _ONE))
                              * ((r16 if b4 else _ONE) * (r32 if b5 else _ONE)))
                        spec = lk * kp * pw
                    else:
                        spec = lk * kp * rv ** nup
                uc = min(max(u, _ZERO), umax - _EDGE)
                vc = min(max(v, _ZERO), vmax - _EDGE)
                x0 = np.int32(uc)
                y0 = np.int32(vc)
                fx = uc - np.float32(x0)
                fy = vc - np.float32(y0)
                # img is the (H·W·3,) interleaved photo: pixel (x, y) channel ch at 3 (y W + x) + ch.
                # Unsigned indices skip numba's negative-index wrap-around, and the mask tells LLVM
                # they fit in 31 bits: base + 32-bit-index gathers instead of 64-bit pointers.
                i00 = np.uint32(np.int32(3) * (y0 * W32 + x0)) & MASK
                i10 = (i00 + W3) & MASK
                w00 = (_ONE - fx) * (_ONE - fy)
                w01 = fx * (_ONE - fy)
                w10 = (_ONE - fx) * fy
                w11 = fx * fy
                g0 = h0 * (C[p, k] * (a0 + e0 * lam) + e0 * spec)
                g1 = h1 * (C[p, K + k] * (a1 + e1 * lam) + e1 * spec)
                g2 = h2 * (C[p, 2 * K + k] * (a2 + e2 * lam) + e2 * spec)
                if c != _ONE:
                    lg = (_ONE - c) * (lum[0] * g0 + lum[1] * g1 + lum[2] * g2)
                    g0 = c * g0 + lg
                    g1 = c * g1 + lg
                    g2 = c * g2 + lg
                r0 = (w00 * img[i00] + w01 * img[i00 + _U3] + w10 * img[i10]
                      + w11 * img[i10 + _U3]) - g0 - o0
                r1 = (w00 * img[i00 + _U1] + w01 * img[i00 + _U4] + w10 * img[i10 + _U1]
                      + w11 * img[i10 + _U4]) - g1 - o1
                r2_ = (w00 * img[i00 + _U2] + w01 * img[i00 + _U5] + w10 * img[i10 + _U2]
                       + w11 * img[i10 + _U5]) - g2 - o2
                sq = wts[k] * (r0 * r0 + r1 * r1 + r2_ * r2_)
                acc += sq if ok else _ZERO
                nvis += np.int32(1) if ok else np.int32(0)
            # the hidden points' penalty once, not summed point by point in float32
            out_e[p] = (acc + penalty * np.float32(K - nvis)) / K
            out_vis[p] = nvis / K

    return kernel


if HAVE_NUMBA:
    _colour_kernel_powf = _make_colour_kernel(False)
    _colour_kernel_int = _make_colour_kernel(True)

    @njit(cache=CACHE)
    def _landmark_kernel(L, Q, T, f, cx, cy, target, inv_s2, nu, out):  # pragma: no cover - compiled
        # L: (P, 3·68) planar landmark positions (pivot-centred, object space), float64
        P = L.shape[0]
        n = target.shape[0]
        for p in range(P):
            acc = 0.0
            for j in range(n):
                lx, ly, lz = L[p, j], L[p, n + j], L[p, 2 * n + j]
                X = Q[p, 0, 0] * lx + Q[p, 0, 1] * ly + Q[p, 0, 2] * lz + T[p, 0]
                Y = Q[p, 1, 0] * lx + Q[p, 1, 1] * ly + Q[p, 1, 2] * lz + T[p, 1]
                Z = Q[p, 2, 0] * lx + Q[p, 2, 1] * ly + Q[p, 2, 2] * lz + T[p, 2]
                z = max(Z, 1e-3)
                du = f[p] * X / z + cx - target[j, 0]
                dv = f[p] * Y / z + cy - target[j, 1]
                q = (du * du + dv * dv) * inv_s2[j]
                if nu > 0.0:
                    acc += 0.5 * (nu + 2.0) * np.log1p(q / nu)
                else:
                    acc += 0.5 * q
            out[p] = acc


def colour_energy(S, C, Q, T, f, d, amb, dif, ks, nu, gain, off, con, normals, wts, lit, img, width, height,
                  cx, cy, penalty, lum, threads: int | None = None):
    """Mean colour energy and visible fraction per member, or ``None`` without numba.

    ``S``/``C`` are ``(P, 3K)`` planar float32 (x of all points, then y, then z) shape (pivot-
    centred) and albedo *including* their means; ``img`` is the ``(H·W, 3)`` float32 photo; the rest
    are per-member parameters (float32) and ``normals`` the ``(P, 3K)`` planar object-space normals
    of every member (unnormalised; the kernel normalises them); ``wts`` the ``(K,)`` weights of the
    points' squared residuals (the robust photo likelihood's, ones for a Gaussian); ``lit`` the
    ``(K,)`` share of the light source each point receives (0 in the mouth's cavity, else 1). ``threads``: numba threads for this
    call (members are split between them; each member's loop is the same), default the caller's.
    """
    if not HAVE_NUMBA or BROKEN:
        return None
    P = S.shape[0]
    out_e = np.empty(P, np.float64)
    out_vis = np.empty(P, np.float64)
    f32 = np.float32
    integer = bool(np.all((nu == np.floor(nu)) & (nu >= 0) & (nu < _MAX_INT_EXPONENT)))
    kernel = _colour_kernel_int if integer else _colour_kernel_powf
    # the one compiled signature (see _SIGNATURE): C-contiguous, writable float32 inputs
    arrays = [_c32(a) for a in (S, C, Q, T, f, d, amb, dif, ks, nu, gain, off, con, normals, wts, lit,
                                img.reshape(-1))]
    args = (*arrays, int(width), f32(width - 1), f32(height - 1), f32(cx), f32(cy), f32(penalty),
            _c32(lum), out_e, out_vis)
    try:
        if kernel not in _CALLED:   # (a set lookup: `kernel.signatures` costs ~60 µs)
            _load_kernel(integer)
        with _numba_threads(threads):
            kernel(*args)
    except Exception as exc:  # pragma: no cover
        fail(exc)
        return None
    return out_e, out_vis


@contextmanager
def _numba_threads(n: int | None):
    """numba's thread count of this thread set to ``n`` for a call (capped by its pool), then restored."""
    if n is None:
        yield
        return
    import numba
    before = numba.get_num_threads()
    want = max(1, min(int(n), numba.config.NUMBA_NUM_THREADS))
    if want == before:
        yield
        return
    numba.set_num_threads(want)
    try:
        yield
    finally:
        numba.set_num_threads(before)


def concurrent_kernels() -> bool:
    """Whether two threads may run the colour kernel at once: numba's threading layer is loaded and
    is not ``workqueue`` (which aborts on concurrent use); the kernel releases the interpreter lock."""
    if not HAVE_NUMBA or BROKEN:
        return False
    try:
        import numba
        return numba.threading_layer() != "workqueue"
    except ValueError:   # no parallel kernel has run yet: the layer is chosen at the first one
        return False


def _c32(a):
    """``a`` as a C-contiguous, writable float32 array (a copy only when it is not one already)."""
    a = np.ascontiguousarray(a, np.float32)
    return a if a.flags.writeable else a.copy()


def _signature():
    """The colour kernel's argument types, the only ones it is compiled for (one cache entry)."""
    from numba import types
    a1, a2, a3 = (types.Array(types.float32, n, "C") for n in (1, 2, 3))
    d1 = types.Array(types.float64, 1, "C")
    #      S   C   Q   T   f   d   amb dif ks  nu  gain off con normals wts lit img
    return (a2, a2, a3, a2, a1, a2, a2, a2, a1, a1, a2, a2, a1, a2, a1, a1, a1, types.int64,
            # umax, vmax, cx, cy, penalty, lum, out_e, out_vis
            *(types.float32,) * 5, a1, d1, d1)


def _in_cache(kernel, sig) -> bool:
    """True when numba's on-disk cache holds ``kernel`` for ``sig`` (its index; nothing is loaded)."""
    try:
        cache = kernel._cache
        key = cache._index_key(sig, kernel.targetctx.codegen())
        return key in cache._cache_file._load_index()
    except Exception:  # pragma: no cover - other numba internals: compile here, as before
        return True


def _build_in_child(integer: bool) -> None:
    """Compile one colour kernel into the cache in a fresh interpreter (``python -c``), so that
    this process loads the cached copy instead of running the in-process parfor copy."""
    package_root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (package_root, env.get("PYTHONPATH")) if p)
    code = f"from engine.objective._kernel import _compile_here; _compile_here({bool(integer)})"
    # subprocess.run kills the child if this process is interrupted (e.g. by a job timeout)
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    if done.returncode != 0:  # pragma: no cover - then this process compiles it itself
        import warnings
        tail = (done.stderr or "").strip().splitlines()[-1:] or ["no message"]
        warnings.warn(f"could not build the numba kernel in a child process ({tail[0]}); compiling it "
                      "here, so this process's energies may differ in the last bits from later runs",
                      RuntimeWarning)


def _compile_here(integer: bool):
    """Compile (or load from the cache) one colour kernel in this process, with wide vectors."""
    kernel = _colour_kernel_int if integer else _colour_kernel_powf
    with _wide_vectors():
        kernel.compile(_signature())
    return kernel


def _load_kernel(integer: bool) -> None:
    """Make one colour kernel callable in this process: loaded from the cache, built there first
    by a child process when it is missing (see the module docstring), compiled here only when it
    cannot be cached. The lock keeps two threads from interleaving the process-wide LLVM options
    and the fd-2 redirection."""
    kernel = _colour_kernel_int if integer else _colour_kernel_powf
    with _FIRST_CALL_LOCK:
        if kernel in _CALLED:
            return
        if CACHE and not _in_cache(kernel, _signature()):
            _build_in_child(integer)
        _compile_here(integer)
        kernel.disable_compile()    # any other argument types would compile a second, in-process copy
        _CALLED.add(kernel)


def preload() -> None:
    """Load the colour kernel a fit calls first (integer specular exponent) and the landmark
    kernel now, and load numba's threading layer, instead of in the fit's first evaluation (≈ 0.2-0.4 s:
    numba's type registries, the cached machine code). A caller with other work in flight
    (``facefit fit`` while its landmarks are detected) overlaps them; nothing changes in what
    the kernels compute: the same cached code is loaded either way."""
    if not HAVE_NUMBA or BROKEN:
        return
    f32, f64 = np.float32, np.float64
    one = np.ones((1, 3), f32)
    try:
        _load_kernel(True)
        with _numba_threads(1):   # a fit runs the kernel on one thread per caller: no idle team spinning
            _colour_kernel_int(one, one, np.eye(3, dtype=f32)[None], one, np.ones(1, f32), one, one, one,
                               np.zeros(1, f32), np.ones(1, f32), one, one, np.ones(1, f32), one,
                               np.ones(1, f32), np.ones(1, f32), np.zeros(12, f32), 2, f32(1), f32(1), f32(0), f32(0), f32(0), np.ones(3, f32),
                               np.empty(1, f64), np.empty(1, f64))
        landmark_energy(np.zeros((1, 3)), np.eye(3)[None], np.ones((1, 3)), np.ones(1), 0.0, 0.0,
                        np.zeros((1, 2)), np.ones(1), 0.0)
    except Exception as exc:  # pragma: no cover - a numba/LLVM problem: the numpy path, as on first use
        fail(exc)


def landmark_energy(L, Q, T, f, cx, cy, target, inv_s2, nu):
    """``Σ_j ρ(‖π(Q L_j + T) − target_j‖² / σ_j²)`` per member (float64), or ``None`` without numba.

    ``ρ(q) = q/2`` when ``nu`` is 0 (Gaussian), else the Student-t ``(ν+2)/2 · log(1 + q/ν)``.
    ``L`` ``(P, 3·68)`` planar landmark positions, ``Q`` ``(P, 3, 3)``, ``T`` ``(P, 3)``, ``f``
    ``(P,)``, ``target`` ``(68, 2)`` px, ``inv_s2`` ``(68,)`` = ``1/σ_j²``.
    """
    if not HAVE_NUMBA or BROKEN:
        return None
    out = np.empty(L.shape[0], np.float64)
    try:
        _landmark_kernel(L, Q, T, f, float(cx), float(cy), target, np.ascontiguousarray(inv_s2, np.float64),
                         float(nu), out)
    except Exception as exc:  # pragma: no cover
        fail(exc)
        return None
    return out

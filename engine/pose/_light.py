"""The initial light: per-channel least squares of ambient/diffuse over a grid of light directions."""

from __future__ import annotations

import numpy as np

from ..objective import RHO, light_direction

__all__ = ["initial_light"]


def initial_light(obj, x: np.ndarray) -> np.ndarray:
    """Least-squares ambient/diffuse per channel for each light direction of a small grid; the best.

    Uses the model colour at the objective's current sample points and the photo values there: for
    a fixed direction ``I_c ≈ C_c·a_c + C_c·max(0, n·d)·d_c`` is linear in ``(a_c, d_c)``.

    Parameters
    ----------
    obj : engine.objective.Objective
        The fit's objective (its photo, sample points, normals and layout).
    x : (D,) ndarray
        Full parameter vector; its pose and shape are used.

    Returns
    -------
    (D,) ndarray
        ``x`` with ambient, diffuse and light direction replaced (``x`` itself when fewer than 20
        sample points fall inside the photo).
    """
    lay = obj.layout
    r0 = lay.rho0
    ns, nc = obj.ns, obj.nc
    cam = obj.camera_for(x)
    S = obj.s_mean + np.tensordot(x[:ns], obj.s_basis, 1)
    C = obj.c_mean + np.tensordot(x[ns:ns + nc], obj.c_basis, 1)            # (3, K)
    Xc = cam.R @ (S + obj.pivot[:, None]) + cam.t[:, None]
    u = cam.focal * Xc[0] / Xc[2] + cam.cx
    v = cam.focal * Xc[1] / Xc[2] + cam.cy
    ok = (u >= 0) & (u <= obj.width - 1) & (v >= 0) & (v <= obj.height - 1)
    if ok.sum() < 20:
        return x
    ui = np.clip(np.round(u[ok]).astype(int), 0, obj.width - 1)
    vi = np.clip(np.round(v[ok]).astype(int), 0, obj.height - 1)
    J = obj.photo[vi, ui].astype(np.float64).T                                # (3, k)
    N = cam.R @ obj.normals[:, ok]
    Cc = C[:, ok]
    best = (np.inf, None)
    for az in np.linspace(-0.8, 0.8, 9):
        for el in np.linspace(-0.8, 0.8, 9):
            d = light_direction(az, el)
            lam = np.maximum(d @ N, 0)
            err, sol = 0.0, []
            for c in range(3):
                A = np.stack([Cc[c], Cc[c] * lam], 1)
                coef, *_ = np.linalg.lstsq(A, J[c], rcond=None)
                coef = np.clip(coef, 0.0, 1.5)
                err += float(np.sum((A @ coef - J[c]) ** 2))
                sol.append(coef)
            if err < best[0]:
                best = (err, (az, el, np.array(sol)))
    az, el, sol = best[1]
    x = x.copy()
    x[r0 + RHO["ambient_r"]:r0 + RHO["ambient_r"] + 3] = sol[:, 0]
    x[r0 + RHO["diffuse_r"]:r0 + RHO["diffuse_r"] + 3] = sol[:, 1]
    x[r0 + RHO["light_azimuth"]] = az
    x[r0 + RHO["light_elevation"]] = el
    return x

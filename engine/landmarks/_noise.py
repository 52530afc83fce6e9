"""The landmark noise model: how far a 2D landmark lies from where the face's point projects.

A landmark's error ``r`` (2D, px) is modelled as an isotropic bivariate Student-t with scale
``σ_j = s_j · d`` and ``ν`` degrees of freedom, where ``d`` is the face's size in the photo (the
outer-eye-corner distance, iBUG 37–46) and ``s_j`` the landmark's group scale::

    −log p(r) = (ν + 2)/2 · log(1 + |r|² / (ν σ²)) + 2 log σ + const

so one misplaced point costs only logarithmically and cannot bend the face. The group scales of
*detected* landmarks are measured, not chosen: ``python -m engine.bench.landmarks --noise`` fits
``(s, ν)`` per group by maximum likelihood to the detector's errors on the annotated real photos
and the ``xpop`` renders (``docs/landmarks.md``). Landmarks given by a user get one smaller scale
(:data:`GIVEN_SCALE`, a setting of the fit).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: iBUG 68 landmark groups (0-based index ranges).
GROUPS = {"jaw": range(0, 17), "brows": range(17, 27), "nose": range(27, 36), "eyes": range(36, 48),
          "mouth": range(48, 68)}

#: Detected landmarks: per-group Student-t scale (fraction of the outer-eye-corner distance) and
#: ν, fitted by ``python -m engine.bench.landmarks --noise`` (figures and data in docs/landmarks.md).
DETECTED_SCALE = {"jaw": 0.038, "brows": 0.045, "nose": 0.022, "eyes": 0.020, "mouth": 0.023}
DETECTED_NU = 2.0

#: Landmarks given by the user (a careful annotation, or exact projections): one scale for all.
GIVEN_SCALE = 0.01
GIVEN_NU = 2.0

OUTER_EYE_CORNERS = (36, 45)


@dataclass(frozen=True)
class LandmarkNoise:
    """Per-landmark Student-t scales (fraction of the face size) and the degrees of freedom."""

    scale: np.ndarray          # (68,)
    nu: float

    @classmethod
    def detected(cls) -> "LandmarkNoise":
        return cls(group_scales(DETECTED_SCALE), DETECTED_NU)

    @classmethod
    def given(cls, scale: float = GIVEN_SCALE, nu: float = GIVEN_NU) -> "LandmarkNoise":
        return cls(np.full(68, float(scale)), float(nu))

    def sigma_px(self, landmarks2d: np.ndarray) -> np.ndarray:
        """``σ_j`` in pixels for these landmarks (scaled by their own eye-corner distance)."""
        return self.scale * face_size(landmarks2d)


def group_scales(table: dict[str, float]) -> np.ndarray:
    """A (68,) array from a per-group table."""
    out = np.empty(68)
    for name, idx in GROUPS.items():
        out[list(idx)] = table[name]
    return out


def face_size(landmarks2d: np.ndarray) -> float:
    """The outer-eye-corner distance (px) of 68 landmarks."""
    lm = np.asarray(landmarks2d, np.float64)
    return float(np.linalg.norm(lm[OUTER_EYE_CORNERS[0]] - lm[OUTER_EYE_CORNERS[1]]))


def student_t_cost(r2: np.ndarray, sigma2: np.ndarray, nu: float) -> np.ndarray:
    """``(ν + 2)/2 · log(1 + r² / (ν σ²))`` (the σ-dependent constant left out), elementwise."""
    return 0.5 * (nu + 2.0) * np.log1p(r2 / (nu * sigma2))


def student_t_weight(r2: np.ndarray, sigma2: np.ndarray, nu: float) -> np.ndarray:
    """``d cost / d r²``: the IRLS weight ``(ν + 2) / (2 (ν σ² + r²))``."""
    return 0.5 * (nu + 2.0) / (nu * sigma2 + r2)


def fit_student_t(errors: np.ndarray) -> tuple[float, float]:
    """Maximum-likelihood ``(σ, ν)`` of an isotropic 2D Student-t to ``(n, 2)`` error vectors."""
    from scipy.optimize import minimize
    from scipy.special import gammaln

    r2 = np.sum(np.asarray(errors, np.float64) ** 2, axis=1)

    def nll(p):
        log_s, log_nu = p
        s2, nu = np.exp(2 * log_s), np.exp(log_nu)
        # 2D Student-t density: Γ((ν+2)/2) / (Γ(ν/2) ν π σ²) · (1 + r²/(νσ²))^{-(ν+2)/2}
        const = gammaln(nu / 2) - gammaln((nu + 2) / 2) + np.log(nu * np.pi * s2)
        return float(np.sum(const + 0.5 * (nu + 2) * np.log1p(r2 / (nu * s2))))

    s0 = np.sqrt(np.median(r2) / 2) + 1e-9
    res = minimize(nll, [np.log(s0), np.log(4.0)], method="Nelder-Mead",
                   options={"xatol": 1e-6, "fatol": 1e-9, "maxiter": 2000})
    log_s, log_nu = res.x
    return float(np.exp(log_s)), float(np.clip(np.exp(log_nu), 0.1, 1e3))

"""The landmark noise model: how far a 2D landmark lies from where the face's point projects.

A landmark's error ``r`` (2D, px) is modelled as an isotropic bivariate Student-t with scale
``σ_j = s_j · d`` and ``ν`` degrees of freedom, where ``d`` is the face's size in the photo (the
outer-eye-corner distance, iBUG 37–46) and ``s_j`` the landmark's group scale::

    −log p(r) = (ν + 2)/2 · log(1 + |r|² / (ν σ²)) + 2 log σ + const

so one misplaced point costs only logarithmically and cannot bend the face. Two measured parts
make up a landmark's error against the model vertex it is tied to (``python -m
engine.bench.landmarks --noise``, maximum likelihood per group, ``docs/landmarks.md``):

* **definition**: even on the best-fitting face (each ground truth projected onto the model in 3D)
  the model's landmark vertices are not where another data set's annotation puts the landmarks
  (``xpop`` and james pooled: the conventions other than the scans' own, which ``dev`` shares) — the
  whole error of exact *given* landmarks;
* **detection**: the detector against the annotation (the annotated real photos and ``xpop``).

Detected landmarks get both (their variances add), given ones the definition part alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: iBUG 68 landmark groups (0-based index ranges).
GROUPS = {"jaw": range(0, 17), "brows": range(17, 27), "nose": range(27, 36), "eyes": range(36, 48),
          "mouth": range(48, 68)}

#: Per-group Student-t scales (fraction of the outer-eye-corner distance) and ν, fitted by
#: ``python -m engine.bench.landmarks --noise`` (figures and data in docs/landmarks.md):
#: the detector against annotations, and annotations against the model's landmark vertices —
#: those of conventions other than the scans' own (``xpop``, james), since neither a detector nor
#: a user annotates in the scans' convention.
DETECTION_SCALE = {"jaw": 0.038, "brows": 0.045, "nose": 0.022, "eyes": 0.020, "mouth": 0.023}
DEFINITION_SCALE = {"jaw": 0.075, "brows": 0.045, "nose": 0.028, "eyes": 0.032, "mouth": 0.034}
DETECTED_NU = 2.0
#: Heavier-tailed than the two measured conventions (near-Gaussian), so that one slipped point of a
#: user's annotation cannot bend the face.
GIVEN_NU = 5.0

OUTER_EYE_CORNERS = (36, 45)


@dataclass(frozen=True)
class LandmarkNoise:
    """Per-landmark Student-t scales (fraction of the face size) and the degrees of freedom."""

    scale: np.ndarray          # (68,)
    nu: float

    @classmethod
    def detected(cls) -> "LandmarkNoise":
        """Detection and definition errors together (independent, so their variances add)."""
        det2, dfn2 = group_scales(DETECTION_SCALE) ** 2, group_scales(DEFINITION_SCALE) ** 2
        return cls(np.sqrt(det2 + dfn2), DETECTED_NU)

    @classmethod
    def given(cls) -> "LandmarkNoise":
        """Exact landmarks of another convention than the scans': the measured definition error."""
        return cls(group_scales(DEFINITION_SCALE), GIVEN_NU)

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

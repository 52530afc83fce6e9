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

Detected landmarks get both (their variances add), given ones the definition part alone — or one
scale for all when the user says how good their annotation is (``FitOptions.given_landmark_scale``).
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

#: The share of each group's error variance that is a shift of the whole group (the rest is each
#: point's own), measured the same way (``group_shift_share`` in ``engine/bench/landmarks.py``).
DETECTION_SHIFT_SHARE = {"jaw": 0.35, "brows": 0.80, "nose": 0.71, "eyes": 0.71, "mouth": 0.57}
DEFINITION_SHIFT_SHARE = {"jaw": 0.39, "brows": 0.45, "nose": 0.27, "eyes": 0.40, "mouth": 0.38}

OUTER_EYE_CORNERS = (36, 45)


@dataclass(frozen=True)
class LandmarkNoise:
    """Per-landmark Student-t scales (fraction of the face size) and the degrees of freedom."""

    scale: np.ndarray          # (68,)
    nu: float
    shift_share: np.ndarray | None = None   # (68,) ρ of the point's group; None: independent points

    @classmethod
    def detected(cls, shifts: bool = False) -> "LandmarkNoise":
        """Detection and definition errors together (independent: variances add, and so do the
        group-shift parts of the two)."""
        det2, dfn2 = group_scales(DETECTION_SCALE) ** 2, group_scales(DEFINITION_SCALE) ** 2
        share = ((group_scales(DETECTION_SHIFT_SHARE) * det2 + group_scales(DEFINITION_SHIFT_SHARE) * dfn2)
                 / (det2 + dfn2)) if shifts else None
        return cls(np.sqrt(det2 + dfn2), DETECTED_NU, share)

    @classmethod
    def given(cls, scale: float | None = None, nu: float = GIVEN_NU, shifts: bool = False) -> "LandmarkNoise":
        """Exact landmarks of another convention (``scale=None``: the measured definition error), or
        an annotation the user trusts to ``scale`` of the eye-corner distance."""
        share = group_scales(DEFINITION_SHIFT_SHARE) if shifts else None
        if scale is None:
            return cls(group_scales(DEFINITION_SCALE), float(nu), share)
        return cls(np.full(68, float(scale)), float(nu), share)

    def sigma_px(self, landmarks2d: np.ndarray) -> np.ndarray:
        """``σ_j`` in pixels for these landmarks (scaled by their own eye-corner distance)."""
        return self.scale * face_size(landmarks2d)


class GroupShift:
    """The equicorrelated landmark likelihood: each group's error is a shared shift plus the points'
    own errors, ``r_i = c_g + u_i`` with ``c_g ~ N(0, ρ_g σ_g²)`` and ``u_i`` of scale ``(1 − ρ_g) σ_i²``.

    The shift is profiled out in closed form, ``c_g = Σ_i p_i r_i / (Σ_i p_i + 1/(ρ_g σ_g²))`` (its
    Gaussian MAP; ``p_i`` the points' own precision), a fixed linear map of the residuals, so the
    cost ``Σ_i ρ(p_i |r_i − c_g|²) + ½ Σ_g |c_g|² / (ρ_g σ_g²)`` is a smooth function of them. For
    a Gaussian ρ it is exactly the equicorrelated likelihood ``½ rᵀ Σ⁻¹ r``: a shift of a whole
    group costs ~1/n of what the independent model charges, the group's inner shape more.

    Parameters
    ----------
    inv_s2 : (68,) array
        Each point's total precision ``1/σ_i²`` (px⁻²; 0 leaves a point out).
    share : (68,) array
        ``ρ`` of the point's group (0: independent points).
    """

    def __init__(self, inv_s2: np.ndarray, share: np.ndarray):
        inv_s2 = np.asarray(inv_s2, np.float64)
        share = np.clip(np.asarray(share, np.float64), 0.0, 0.99)
        self.group = np.empty(len(inv_s2), np.int64)
        for g, idx in enumerate(GROUPS.values()):
            self.group[list(idx)] = g
        n_groups = len(GROUPS)
        self.member = (self.group[None, :] == np.arange(n_groups)[:, None]).astype(np.float64)   # (G, 68)
        self.own_inv_s2 = inv_s2 / (1.0 - share)
        self.C = np.zeros((n_groups, len(inv_s2)))            # c = C r: the profiled shift
        self.shift_prec = np.zeros(n_groups)
        for g in range(n_groups):
            idx = np.flatnonzero((self.group == g) & (inv_s2 > 0))
            rho = share[idx].mean() if len(idx) else 0.0
            if rho <= 0:
                continue
            sigma2 = np.mean(1.0 / inv_s2[idx])                # the group's total variance (px²)
            self.shift_prec[g] = 1.0 / (rho * sigma2)
            self.C[g, idx] = self.own_inv_s2[idx] / (self.own_inv_s2[idx].sum() + self.shift_prec[g])

    def split(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Residuals ``(..., 68)`` (one coordinate) → (own part ``(..., 68)``, shifts ``(..., G)``)."""
        c = r @ self.C.T
        return r - c[..., self.group], c

    def shift_cost(self, cu: np.ndarray, cv: np.ndarray) -> np.ndarray:
        """``½ Σ_g |c_g|² / (ρ_g σ_g²)`` per row."""
        return 0.5 * (cu * cu + cv * cv) @ self.shift_prec

    def backward(self, g_own: np.ndarray, c: np.ndarray) -> np.ndarray:
        """The gradient wrt the residuals ``(..., 68)`` of one coordinate, from the gradient wrt its
        own part and the shifts ``c`` (the shift prior's gradient ``c/(ρσ²)`` is added here)."""
        by_group = g_own @ self.member.T
        return g_own + (c * self.shift_prec - by_group) @ self.C

    def project_rows(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Linear residual rows ``(68, m)`` (one coordinate) → their own parts ``(68, m)`` and
        the shifts' rows ``(G, m)`` (for Gauss–Newton and linear least squares)."""
        c = self.C @ rows
        return rows - c[self.group], c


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

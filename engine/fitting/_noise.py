"""The photo term's noise, per photo: measured on its own residuals, re-measured as the fit improves (EM).

Every term of the energy but the photo's is a negative log-likelihood or log-prior in the unit
``λ``; dividing the total by the colour term's factor leaves ``E_I + λ (…)`` with ``λ`` the colour
term's noise scale. It is measured from the information equality (:func:`measure`: the colour term's
score variance across blocks of the face over its Gauss–Newton curvature, along the shape), so a
photo the model explains badly — a real photo's lighting and skin — counts for less, by its own
measure. The photo's likelihood is robust over blocks of the face (a Huber M-estimator,
:func:`engine.fitting._robust.block_photo_weights`): a region the colour model cannot explain (a
beard, make-up, a cast shadow) pulls no harder than one at Huber's bound; its weights are the E-step at
the current best, found on every stage's points, and the noise is the weighted residuals'.

The start's residuals hold the initial estimate's misfit besides the photo's noise, so ``λ`` is
measured again at the current best before every later stage (the M-step of EM for a variance).
A photo-only fit keeps the prior's unit: without landmarks there is no start worth measuring at.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from ..objective import Objective
from ..objective import score_noise
from ._robust import block_photo_weights

__all__ = ["NoiseEstimate", "PhotoNoise", "measure", "photo_noise", "update_photo_noise"]


@dataclass
class NoiseEstimate:
    """One measurement of a photo's noise at a fit.

    Attributes
    ----------
    lam : float
        ``λ``, the colour term's noise scale: the energy per nat of every other term.
    sigma2, length_px, n_eff : float
        The residuals' per-channel variance, correlation length (px) and independent observations.
    channels : float
        The independent channels a point's residual amounts to (participation ratio of their 3 × 3
        covariance: 1 when they move as one, 3 when independent).
    estimator : {"score", "correlation"}
        ``"score"``: from the information equality; ``"correlation"``: ``2σ²/(N_eff · c/3)``, the
        fallback when the face holds too few blocks for a score variance.
    lambda_correlation : float
        The correlation-area value, kept beside the score's (the identity check is calibrated on it).
    blocks, block_px : int, float
        The score estimator's blocks and their side.
    after : str or None
        The step the measurement followed (``"initial colour"``; None: a stage's start).
    robust : dict or None
        The block M-estimator's weights found on the same points (their report).
    """

    lam: float
    sigma2: float
    length_px: float
    n_eff: float
    channels: float = float("nan")
    estimator: str = "score"
    lambda_correlation: float = float("nan")
    blocks: int = 0
    block_px: float = float("nan")
    after: str | None = None
    robust: dict | None = None

    def to_dict(self) -> dict:
        out = asdict(self)
        out["lambda"] = out.pop("lam")
        return out


@dataclass
class PhotoNoise:
    """A photo's noise state through a fit: the unit its objective is in, and every measurement.

    ``lam`` is the current ``λ`` (the prior's unit ``2w`` until measured); ``start`` the measurement at
    the start, ``updates`` the later ones in order (``current`` the last); ``blur`` the stage blur they
    are measured at (the finest stage's); ``robust`` the latest E-step's report.
    """

    lam: float
    measured: bool = False
    blur: float = 0.0
    start: NoiseEstimate | None = None
    updates: list = field(default_factory=list)
    robust: dict | None = None

    @property
    def current(self) -> NoiseEstimate | None:
        return self.updates[-1] if self.updates else self.start

    @property
    def length_px(self) -> float:
        cur = self.current
        return float(cur.length_px) if cur is not None else float("nan")

    @property
    def lambda_correlation(self) -> float | None:
        cur = self.current
        return None if cur is None or not np.isfinite(cur.lambda_correlation) else float(cur.lambda_correlation)

    def to_dict(self) -> dict:
        """The report's ``noise`` section: the current figures, the start's ``λ`` and every update."""
        out = {"lambda": self.lam, "measured": self.measured, "blur": self.blur}
        if self.current is not None:
            out.update({k: v for k, v in self.current.to_dict().items() if k not in ("after", "robust")})
        if self.start is not None:
            out["lambda_start"] = self.start.lam
        out["updates"] = [u.to_dict() for u in self.updates]
        out["robust"] = self.robust
        return out


def measure(objective: Objective, x_full: np.ndarray, blur: float) -> NoiseEstimate | None:
    """The photo residual's noise at ``x_full`` on the photo blurred by ``blur`` px, or None when the
    face shows too few points to measure it.

    ``λ = tr B / tr H``, the noise scale at which the colour term's score variance across blocks of
    the face equals its curvature along the shape coefficients (the information equality,
    :func:`engine.objective._information.score_noise`); the correlation-area value
    ``λ = 2σ² / (N_eff · c / 3)`` is kept beside it and used where the face holds too few blocks.
    """
    before = objective.blur_sigma
    objective.set_blur(blur)
    try:
        stats = objective.residual_noise(x_full)
        _, _, res, valid = objective.energy_and_gradient(x_full, _residuals=True)
        r = res[:, valid]
        if r.shape[1] < 50 or not np.isfinite(stats["sigma2"]) or stats["sigma2"] <= 0:
            return None
        cov = np.cov(r)
        channels = float(np.trace(cov) ** 2 / max(np.trace(cov @ cov), 1e-300))
        lam_corr = 2.0 * stats["sigma2"] / (stats["n_eff"] * channels / 3.0)
        score = score_noise(objective, x_full, stats["length_px"])
        est = NoiseEstimate(lam_corr, float(stats["sigma2"]), float(stats["length_px"]), float(stats["n_eff"]),
                            channels, "correlation", lam_corr, int(score["blocks"]), float(score["block_px"]))
        if score["lambda"] is not None:
            est.lam, est.estimator = float(score["lambda"]), "score"
        return est
    finally:
        objective.set_blur(before)


def photo_noise(objective: Objective, x_full: np.ndarray, unit: float, blur: float, photo_only: bool) -> PhotoNoise:
    """A photo's noise at the start: the block weights' E-step, then ``λ`` on the weighted residuals
    (the objective's priors rescaled from ``unit`` to it). Photo only: ``unit`` is kept."""
    noise = PhotoNoise(unit, blur=float(blur))
    if photo_only:
        return noise
    noise.robust = block_photo_weights(objective, x_full)
    est = measure(objective, x_full, noise.blur)
    if est is None:
        return noise
    objective.rescale_priors(est.lam / unit)
    noise.lam, noise.measured, noise.start = est.lam, True, est
    return noise


def update_photo_noise(objective: Objective, x_full: np.ndarray, noise: PhotoNoise, after: str | None = None) -> None:
    """Re-measure ``noise`` at the current best ``x_full`` (the weights' E-step on the objective's
    current points first) and rescale the objective's priors to it; ``noise`` is updated in place."""
    if noise.robust is None:                # photo only: no robust likelihood, the prior's unit
        return
    robust = block_photo_weights(objective, x_full)
    noise.robust = robust
    if not noise.measured:                   # too few points at the start: the weights, not the noise
        return
    est = measure(objective, x_full, noise.blur)
    if est is None:
        return
    est.after, est.robust = after, robust
    objective.rescale_priors(est.lam / noise.lam)
    noise.lam = est.lam
    noise.updates.append(est)

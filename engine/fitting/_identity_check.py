"""Several photos: is every photo of the same person? The leave-one-out identity check.

After the joint fit each photo's local quadratic model over the shared coefficients tells how much
worse the identity fitted to the OTHER photos explains it than an identity of its own
(:func:`identity_check`). Each photo's decision (:func:`identity_decisions`): the same person, doubtful
(more than the model expects of the same person on average: kept, with a warning) or, beyond strong
evidence, left out and the fit run again without it, then its own pose, light and expression fitted
for the shared identity (:func:`fit_own_parameters`); :func:`identity_record` is each photo's
account of it for the report, :func:`identity_warning` its warning.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.special import chdtri      # χ²'s inverse survival function (scipy.stats costs 0.3 s to import)

from ..objective import MultiPhotoObjective
from ._options import FitOptions
from ._stages import SGDRunner

__all__ = ["identity_check", "identity_cut", "identity_decisions", "identity_record", "identity_warning",
           "check_scales", "identity_parts", "fit_own_parameters", "IDENTITY_ALPHA", "DECISIONS"]


#: The identity check's tail probability: Wilks' cuts (χ² with one degree of freedom per shared
#: coefficient; for one coefficient, the smallest excess the check acts on) at 1 − IDENTITY_ALPHA.
IDENTITY_ALPHA = 1e-3

#: Each photo's decision (``report.json`` ``photos[].identity.decision``): below the cut, between the cut
#: and the strong-evidence threshold (kept, with a warning), beyond it (left out), or no check made.
DECISIONS = ("same", "doubtful", "left_out", "not_checked")


def identity_cut(weights, alpha: float = IDENTITY_ALPHA) -> float:
    """The 1 − ``alpha`` quantile of ``½ Σ w_i Z_i²`` (Z_i independent N(0, 1)) per coefficient, in
    nats; an int ``k`` is k weights of 1, i.e. ``χ²_k(1 − alpha) / (2k)`` (Wilks). Pearson's
    approximation: the shifted, scaled χ² with the same first three cumulants (exact for equal
    weights; within 1.5 % of Imhof's inversion at 10⁻³ on the identity check's weights)."""
    w = np.ones(int(weights)) if np.ndim(weights) == 0 else np.asarray(weights, np.float64)
    k = len(w)
    if k == 0 or not np.any(w > 0):
        return math.inf
    k1, k2, k3 = float(np.sum(w)), 2.0 * float(np.sum(w ** 2)), 8.0 * float(np.sum(w ** 3))
    dof, scale = 8.0 * k2 ** 3 / k3 ** 2, k3 / (4.0 * k2)
    return (k1 - scale * dof + scale * float(chdtri(dof, alpha))) / (2.0 * k)


class _PhotoModel:
    """Photo ``p``'s local quadratic model about the joint fit (:meth:`MultiPhotoObjective.photo_quadratic`)
    over the shared coefficients ``shared``, its own pose, light and expression minimised out (Schur
    complement): ``Ht``, ``gt``. An own entry at a bound that its gradient pushes against stays
    there (as a bounded fit keeps it); one the photo does not constrain (no specular highlight)
    adds nothing (pseudo-inverse)."""

    def __init__(self, multi: MultiPhotoObjective, x_full: np.ndarray, p: int, shared: np.ndarray,
                 colour_scale: float = 1.0) -> None:
        index, g, H = multi.photo_quadratic(x_full, p, colour_scale)
        lay = multi.layout
        theta = np.isin(index, shared)
        x = x_full[index]
        pinned = ((x <= lay.lower[index]) & (g > 0)) | ((x >= lay.upper[index]) & (g < 0))
        own = ~theta & ~pinned
        pos = np.searchsorted(shared, index[theta])
        k = len(shared)
        Hx, Ho = H[np.ix_(theta, own)], H[np.ix_(own, own)]
        sol = np.linalg.lstsq(Ho, np.c_[Hx.T, g[own]], rcond=1e-12)[0]
        Ht, self.gt = np.zeros((k, k)), np.zeros(k)
        Ht[np.ix_(pos, pos)] = H[np.ix_(theta, theta)] - Hx @ sol[:, :-1]
        self.gt[pos] = g[theta] - Hx @ sol[:, -1]
        self.Ht = 0.5 * (Ht + Ht.T)


def identity_check(multi: MultiPhotoObjective, x_full: np.ndarray, photos: list[int], opts: FitOptions | None = None,
                   rng=None, alpha: float = IDENTITY_ALPHA, colour_scales=None) -> dict:
    """Leave-one-out in the joint fit's local quadratic models: for each photo ``p`` of ``photos``,
    how many nats worse the identity and colour fitted to the OTHER photos explain it than an
    identity of its own does, its own pose, light and expression refitted in both —
    ``D_p = F_p(θ₋ₚ) − F_p(θ_p)``, ``F_p`` photo ``p``'s negative log-posterior over the shared
    coefficients θ (:class:`_PhotoModel`: Gauss–Newton about the joint fit, the own entries
    profiled out, the shared priors once), ``θ_p`` its minimum and ``θ₋ₚ`` the minimum of the
    other photos'. Laplace's approximation of SGD minimisations of each photo's energy (Rao's score test in
    place of the likelihood ratio: the same statistic to second order, from the joint fit's gradients
    alone), at the cost of one Jacobian per photo; where the energy's kinks
    (bilinear sampling, visibility) stop a minimisation at the joint fit, the gradients still differ.

    The same person's distribution in the quadratic model (every photo's likelihood calibrated,
    one θ drawn from the prior): ``Δ = θ₋ₚ − θ_p`` is Gaussian with covariance
    ``A_p⁻¹ + A₋ₚ⁻¹ − A_p⁻¹PA₋ₚ⁻¹ − A₋ₚ⁻¹PA_p⁻¹`` (``A`` the posterior precisions, ``P`` the
    prior's), so ``2D_p = ΔᵀA_pΔ`` is a weighted sum of χ²₁: its mean ``E₀`` (``expected``) and its
    ``1 − alpha`` quantile (``null_cut``). The photo noise λ those precisions come from is measured
    on the residuals at the fit, which hold the model's misfit as well as the photo's noise, so it
    overstates the noise, the precisions are too small and ``E₀`` too large: measured, the same
    person's ``D_p / E₀`` is 0.1–0.6 on every set (dev, xpop, james, synthetic renders; up to 1.07
    beside a stranger), a stranger's 0.85–1.7 (real; 10 of 12 above 1) and 4–6 (synthetic;
    docs/fitting.md). The decision statistic is
    therefore ``ratio = D_p / E₀``, cut at 1 — more disagreement than the model expects of the same
    person on average — and at least Wilks' one-coefficient excess ``½ χ²₁(1 − alpha)`` nats
    (``ratio_cut``), so that a photo that says almost nothing about the identity is not doubted
    for a ratio of two small numbers. Wilks' cut for all k coefficients (:func:`identity_cut`),
    which the same person passes far below, is reported beside it (``cut``).

    That cut rests on the measured overstatement of λ; it is no false-alarm rate. Strong evidence
    (``ratio_strong``) is the null's own ``1 − alpha`` quantile in the ratio's units,
    ``null_cut · k / E₀`` (at least ``ratio_cut``): an overstated λ only shrinks the same person's
    distribution below that null, so a photo beyond it is a false alarm at most ``alpha`` of the
    time without leaning on the measurement. Between the two a photo is doubtful, kept
    (:func:`identity_decisions`).

    Returns ``{"photos", "nats" (D_p), "per_coefficient" (D_p / k), "cut" (Wilks, nats per
    coefficient), "expected" (E₀, nats), "null_cut" (per photo, nats per coefficient), "ratio",
    "ratio_cut", "ratio_strong", "k"}``.
    """
    lay = multi.layout
    shared = _identity_entries(lay)
    k = len(shared)
    P = multi.prior_precision()[shared]
    b0 = P * x_full[shared]                       # the priors' gradient at the joint fit
    scales = np.ones(multi.n_photos) if colour_scales is None else np.asarray(colour_scales, np.float64)
    models = {p: _PhotoModel(multi, x_full, p, shared, float(scales[p])) for p in photos}
    nats, cuts, expected = [], [], []
    for p in photos:
        others = [q for q in photos if q != p]
        Ap = models[p].Ht + np.diag(P)
        Ao = sum(models[q].Ht for q in others) + np.diag(P)
        Ap_inv, Ao_inv = np.linalg.inv(Ap), np.linalg.inv(Ao)
        delta = Ao_inv @ (sum(models[q].gt for q in others) + b0) - Ap_inv @ (models[p].gt + b0)   # θ_p − θ₋ₚ
        nats.append(0.5 * float(delta @ Ap @ delta))
        cross = Ap_inv @ (P[:, None] * Ao_inv)
        cov = Ap_inv + Ao_inv - cross - cross.T
        L = np.linalg.cholesky(0.5 * (Ap + Ap.T))
        w = np.clip(np.linalg.eigvalsh(L.T @ cov @ L), 0.0, None)     # 2D_p = Σ w_i Z_i² for the same person
        cuts.append(identity_cut(w, alpha))
        expected.append(0.5 * float(w.sum()))
    nats, expected = np.array(nats), np.array(expected)
    floor = identity_cut(1, alpha)                      # nats: ½ χ²₁(1 − alpha)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(expected > 0, nats / expected, np.where(nats > 0, np.inf, 0.0))
        ratio_cut = np.maximum(1.0, np.where(expected > 0, floor / expected, np.inf))
        # the null's own 1 − alpha quantile: an overstated λ only shrinks the same person's below it
        ratio_strong = np.maximum(ratio_cut, np.where(expected > 0, np.array(cuts) * k / expected, np.inf))
    return {"photos": list(photos), "nats": nats, "per_coefficient": nats / max(k, 1), "cut": identity_cut(k),
            "null_cut": np.array(cuts), "expected": expected, "ratio": ratio, "ratio_cut": ratio_cut,
            "ratio_strong": ratio_strong, "k": k}


def check_scales(noises) -> np.ndarray:
    """Per photo ``λ_p / λ'_p``: the identity check's colour terms at the correlation-area noise ``λ'_p``
    (its decision rule, ``D_p / E₀`` cut at 1, was measured at that calibration on four kinds of photos,
    docs/fitting.md), whatever noise estimate the fit itself used."""
    return np.array([nz.lam / nz.lambda_correlation if nz.lambda_correlation else 1.0 for nz in noises])


def _identity_entries(lay) -> np.ndarray:
    """The free shared entries the identity check compares: identity and colour. A shared expression
    (photos of one moment) is profiled out per photo, as each photo's own is: the check asks whether
    a photo shows the same person, not the same expression (a detector's mouth on one photo would
    otherwise read as somebody else)."""
    head = lay.n_shape + lay.n_colour
    mask = lay.free[:head].copy()
    mask[lay.n_identity:lay.n_shape] = False
    return np.flatnonzero(mask)


def fit_own_parameters(multi: MultiPhotoObjective, photos: list[int], x_full: np.ndarray, opts: FitOptions, rng,
              shared: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """SGD from ``x_full`` on the photos ``photos`` alone, ``opts.iterations`` iterations (a
    single-photo SGD fit's budget; L-BFGS-B stops at the energy's kinks — bilinear sampling,
    visibility — and fewer SGD iterations stop short); with ``shared`` the identity and colour
    are fixed to it. Returns (the subset's x, its energy in nats)."""
    sub, index = multi.subset(photos)
    lay = sub.layout
    x0 = x_full[index].copy()
    head = lay.n_shape + lay.n_colour
    if shared is not None:
        x0[:head] = shared
        fixed = np.zeros(lay.size, bool)
        fixed[:head] = True
        fixed[lay.n_identity:lay.n_shape] = False     # a shared expression stays the photo's to fit
        lay.free[fixed] = False
    lay.x_init = x0
    runner = SGDRunner(sub, opts, {}, rng)
    res = runner.run(_CheckStage(opts.iterations), lay.to_free(x0), None, None)
    x = lay.to_full(res.x)
    return x, float(sub.nats(sub.energy_full(x[None])[0]))


@dataclass(frozen=True)
class _CheckStage:
    units: int
    index: int = -1


def identity_decisions(check: dict) -> tuple[list[str], int | None]:
    """Each photo's decision of :func:`identity_check` and the photo left out (or None).

    A photo is ``"same"`` at a ``ratio`` up to its ``ratio_cut``, ``"doubtful"`` above it (kept,
    with a warning) and beyond its ``ratio_strong`` the one furthest beyond (relative to it) is
    ``"left_out"``; the others beyond it stay doubtful, for the fit re-run without that photo
    checks them again. Of two photos that disagree neither can be told apart as the stranger: the
    first (the one the mesh shows) is the reference, the other is left out.

    Parameters
    ----------
    check : dict
        :func:`identity_check`'s figures (``photos``, ``ratio``, ``ratio_cut``, ``ratio_strong``).

    Returns
    -------
    decisions : list of str
        One of :data:`DECISIONS` per photo of ``check["photos"]``, in their order.
    left_out : int or None
        The photo left out (an entry of ``check["photos"]``).
    """
    ratio = np.asarray(check["ratio"], np.float64)
    cut, strong = np.asarray(check["ratio_cut"], np.float64), np.asarray(check["ratio_strong"], np.float64)
    decisions = ["doubtful" if r > c else "same" for r, c in zip(ratio, cut)]
    if not np.any(ratio > strong):
        return decisions, None
    odd = 1 if len(ratio) == 2 else int(np.argmax(ratio / strong))
    decisions[odd] = "left_out"
    return decisions, check["photos"][odd]


def identity_record(check: dict, i: int, decision: str, names: list[str]) -> dict:
    """The ``i``-th photo of ``check``'s account of the identity check (``report.json``
    ``photos[].identity``): its ``decision``, the statistic ``ratio`` (D / E₀), its ``cut`` and
    ``strong`` threshold, ``nats`` (D), ``expected_nats`` (E₀) and the names of the photos it was
    compared with (``names``: every photo's name, by index)."""
    return {"decision": decision, "ratio": float(check["ratio"][i]), "cut": float(check["ratio_cut"][i]),
            "strong": float(check["ratio_strong"][i]), "nats": float(check["nats"][i]),
            "expected_nats": float(check["expected"][i]),
            "compared_with": [names[q] for q in check["photos"] if q != check["photos"][i]]}


def identity_warning(name: str, record: dict) -> str | None:
    """The warning for photo ``name`` with the account ``record`` (:func:`identity_record`): what the
    evidence was and what was done; None for a photo of the same person or not checked."""
    if record["decision"] not in ("doubtful", "left_out"):
        return None
    evidence = (f"the identity of {', '.join(record['compared_with'])} explains it {record['nats']:.1f} nats "
                f"worse than its own, {record['ratio']:.2f} × what the model expects of a photo of the same "
                f"person (cut {record['cut']:.2f}, strong evidence beyond {record['strong']:.2f})")
    if record["decision"] == "doubtful":
        return f"{name} may show somebody else, on weak evidence: {evidence}; it was kept in the shared identity"
    return (f"{name} may show somebody else: {evidence}; it was left out of the shared identity and colour "
            "(to keep it, fit again keeping all photos: the identity check off)")


def identity_parts(check: dict, i: int) -> dict:
    """The ``i``-th photo's figures of the identity check for its ``energy_parts`` (nats)."""
    return {"identity_nats": float(check["nats"][i]), "identity_expected_nats": float(check["expected"][i]),
            "identity_null_cut_nats": float(check["null_cut"][i] * check["k"]),
            "identity_ratio": float(check["ratio"][i]), "identity_ratio_cut": float(check["ratio_cut"][i]),
            "identity_ratio_strong": float(check["ratio_strong"][i])}

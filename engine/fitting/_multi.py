"""Several photos of one person, one fit (issue 8): :func:`fit_multi`, behind ``engine.fit([...])``.

::

    photos ─► find_landmarks (each: detected, given or none) ─► initial_pose (each, its own landmarks)
           ─► joint_landmark_shape (one linear MAP identity from all photos' landmarks, an expression
              per photo; poses refined) ─► model_resolution (each photo's blur at the model's resolution)
           ─► build_objective + initial_light + photo_noise (each) ─► MultiPhotoObjective (shared α, β;
              ρ, e per photo; each colour term divided by its own noise factor, the priors once)
           ─► multi_initial_colour (the shared colour's MAP, each photo's light again, their noise again)
           ─► run_stages (the same GA / SGD runners on the combined vector; before every later stage
              each photo's noise re-measured at the current best, the weights with it)
           ─► identity_check (leave-one-out in the photos' local quadratic models, nats)
              ─► a photo of somebody else: the fit re-run without it
           ─► one FitResult: the shared coefficients, FitResult.photos (camera, light, expression,
              landmarks, residuals per photo), FitResult.warnings (a photo of somebody else)

The model is the fit's view of it (identity + expression, ``engine.fitting._expression``) as for one
photo: the identity is shared, every photo has its own expression. Photos beyond
``FitOptions.multi_pixels`` in all are fitted at one smaller scale, the result given in each photo's
own pixels.

The GA's genome is the combined free vector (shared block, then one block per photo) with the
paper's operators unchanged; SGD draws ``sgd_points`` sample points in every photo per iteration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from ..objective._multi import MultiLayout, MultiPhotoObjective
from ._options import METHODS, FitError, FitOptions
from ._result import FitProgress, FitResult, PhotoFit
from ._stages import STAGE_RUNNERS, StagesOutcome, _SGDRunner, plan_stages, run_stages

__all__ = ["fit_multi", "joint_landmark_shape", "identity_check", "sgd_identity_check", "odd_photo",
           "check_landmark_order", "identity_cut", "IDENTITY_ALPHA"]


def _photo_name(names, p: int) -> str:
    return names[p] if names is not None else f"photo {p + 1}"


# --------------------------------------------------------------------------- input checks
def check_landmark_order(points: np.ndarray, name: str) -> None:
    """Refuse landmarks that are not in iBUG order: the subject's right eye (37–42) must be on the
    image's left of the left eye (43–48) as seen from the brows above the mouth — a mirrored or
    other-convention file, or the landmarks of another photo, fails this or the pose."""
    lm = np.asarray(points, np.float64)
    right = lm[45] - lm[36]                                  # outer eye corners, across the face
    up = lm[17:27].mean(0) - lm[48:68].mean(0)               # mouth → brows
    cross = right[0] * up[1] - right[1] * up[0]
    if not (cross < 0):
        raise FitError(f"{name}: the landmarks are not in iBUG 68 order (left and right are swapped, or the "
                       "face is upside down): landmark 37 must be the outer corner of the eye on the image's left")


def _landmark_list(landmarks, n: int) -> list:
    if landmarks is None or isinstance(landmarks, str):
        return [landmarks] * n
    if isinstance(landmarks, np.ndarray) and landmarks.ndim == 3:
        landmarks = list(landmarks)
    if not isinstance(landmarks, (list, tuple)):
        raise FitError("with several photos, landmarks must be 'detect', None, or a list with one entry per "
                       "photo (a (68, 2) array, 'detect' or None)")
    if len(landmarks) != n:
        raise FitError(f"{len(landmarks)} landmark entries for {n} photos: give one per photo, in the photos' "
                       "order (None for a photo without landmarks, 'detect' to detect them)")
    return list(landmarks)


# --------------------------------------------------------------------------- the entry point
def fit_multi(images, model, *, method: str = "ga", landmarks="detect", options: FitOptions | dict | None = None,
              rng=None, callback: Callable[[FitProgress], bool | None] | None = None,
              names: list[str] | None = None) -> FitResult:
    """Fit one identity and colour to several photos of one person (``engine.fit`` with a list).

    Parameters
    ----------
    images : list of (H, W, 3) uint8
        The photos; one photo gives the same fit as ``engine.fit(image)`` up to randomness.
    landmarks : "detect", None, or a list with one entry per photo ((68, 2) array, "detect", None)
    names : list of str, optional
        How warnings and errors name the photos (default "photo 1", "photo 2", …).

    Other parameters as :func:`engine.fit`.

    Returns
    -------
    FitResult
        The shared ``alpha``/``beta``; every single-photo field (camera, light, landmarks, …) is the
        first photo's; ``photos`` one :class:`PhotoFit` per photo; ``warnings`` names a photo whose
        identity the other photos' explains far worse than its own (:func:`identity_check`).
    """
    from ._pipeline import _check_image, _StepTimer, _thread_limits

    opts = FitOptions.from_dict(options) if not isinstance(options, FitOptions) else options
    opts.validate()
    if method not in METHODS:
        raise FitError(f"method must be one of {METHODS}, got {method!r}")
    images = list(images)
    if not images:
        raise FitError("no photo to fit")
    if names is not None and len(names) != len(images):
        raise FitError(f"{len(names)} names for {len(images)} photos")
    photos = []
    for p, img in enumerate(images):
        try:
            photos.append(_check_image(img))
        except FitError as exc:
            raise FitError(f"{_photo_name(names, p)}: {exc}") from None
    marks_in = _landmark_list(landmarks, len(photos))
    with _thread_limits(opts.threads):
        names = names if names is not None else [f"photo {p + 1}" for p in range(len(photos))]
        scales = working_scales([ph.shape for ph in photos], opts.multi_pixels)
        work = [_downscale(ph, s) for ph, s in zip(photos, scales)]
        marks_work = [m if s == 1.0 or m is None or isinstance(m, str) else _to_work(m, s)
                      for m, s in zip(marks_in, scales)]
        result = _run(work, model, method, marks_work, opts, rng, callback, names, _StepTimer())
        return _in_photo_pixels(result, scales, [ph.shape for ph in photos])


# --------------------------------------------------------------------------- the working resolution
def working_scales(shapes, max_pixels: int) -> list[float]:
    """Per photo the factor its width and height are fitted at: 1 when all photos together have at
    most ``max_pixels``, else one common factor (rounded to whole pixels per photo) that brings
    them there — the colour term samples the same K points in each photo, its resolution beyond
    that only costs memory."""
    total = sum(int(h) * int(w) for h, w, *_ in shapes)
    if total <= max_pixels:
        return [1.0] * len(shapes)
    s = math.sqrt(max_pixels / total)
    return [max(16, round(w * s)) / w for h, w, *_ in shapes]


def _downscale(photo: np.ndarray, s: float) -> np.ndarray:
    if s == 1.0:
        return photo
    import cv2

    h, w = photo.shape[:2]
    size = (int(round(w * s)), max(16, int(round(h * s))))
    return cv2.resize(photo, size, interpolation=cv2.INTER_AREA)


def _to_work(points, s: float) -> np.ndarray:
    """Pixel positions (0-based, integer = pixel centre) in a photo scaled by ``s``."""
    return (np.asarray(points, np.float64) + 0.5) * s - 0.5


def _in_photo_pixels(result: FitResult, scales, shapes) -> FitResult:
    """The fit at the working resolution given in each photo's own pixels (camera, landmarks)."""
    if all(s == 1.0 for s in scales):
        return result

    def back(view: FitResult, s: float, shape) -> FitResult:
        if s == 1.0:
            return view
        cam = view.camera
        camera = replace(cam, focal=cam.focal / s, cx=(cam.cx + 0.5) / s - 0.5, cy=(cam.cy + 0.5) / s - 0.5,
                         width=int(shape[1]), height=int(shape[0]))
        px = lambda a: None if a is None else (np.asarray(a, np.float64) + 0.5) / s - 0.5  # noqa: E731
        res = view.landmark_residuals_px
        return replace(view, camera=camera, landmarks2d_input=px(view.landmarks2d_input),
                       landmarks2d_fitted=px(view.landmarks2d_fitted),
                       landmark_residuals_px=None if res is None else np.asarray(res) / s,
                       noise={**(view.noise or {}), "fitted_at_scale": s})
    photos = [replace(pf, result=back(pf.result, scales[pf.index], shapes[pf.index])) for pf in result.photos]
    first = back(result, scales[0], shapes[0])
    return replace(first, photos=photos)


def _run(photos, model, method, marks_in, opts, rng, callback, names, timer, found=None) -> FitResult:
    """The fit of ``photos``; ``found``: their landmark step's output, when already done."""
    from ._expression import fit_view
    from ..pose._colour import multi_initial_colour
    from ._pipeline import (build_objective, find_landmarks, initial_light, initial_pose, model_resolution,
                            photo_noise, update_photo_noise)

    n = len(photos)
    n_identity = _identity_count(model, opts)
    # the model as the fit sees it: the identity, and per photo its expression (as one photo's fit)
    view = fit_view(model, n_identity, opts.expressions, opts.expression_prior, opts.expression_scale)
    root = np.random.default_rng(opts.seed if rng is None else rng)
    optimiser_rng, *photo_rngs = root.spawn(1 + n)
    marks, starts = [], []
    with timer("landmarks"):
        for p, (photo, given) in enumerate(zip(photos, marks_in)):
            marks.append(found[p] if found is not None else
                         _find(find_landmarks, given, photo, opts, _photo_name(names, p)))
    with timer("pose"):
        for p, photo in enumerate(photos):
            streams = _PhotoStreams(photo_rngs[p])
            try:
                starts.append(initial_pose(photo, view, marks[p], opts, streams))
            except ValueError as exc:
                raise FitError(f"{_photo_name(names, p)}: {exc}") from None
        ne = starts[0].alpha.shape[0] - n_identity
        shared = bool(opts.shared_expression and ne > 0)
        if opts.shape_from_landmarks and any(m.points is not None for m in marks) and n_identity > 0:
            starts = joint_landmark_shape(view, marks, starts, n_identity, ne, shared_expression=shared)
    # each photo compared at the model's resolution in it (its own blur per stage, as one photo's fit)
    photo_opts = [model_resolution(view, s, opts) for s in starts]
    with timer("objective"):
        objectives = []
        for p, photo in enumerate(photos):
            obj = build_objective(view, photo, marks[p], starts[p], photo_opts[p], photo_rngs[p].spawn(1)[0])
            objectives.append(obj)
    with timer("light"):
        for obj in objectives:
            obj.layout.x_init = obj.layout.clip(initial_light(obj, obj.layout.x_init))
        layout = MultiLayout.from_layouts([o.layout for o in objectives], n_identity, shared_expression=shared)
    with timer("noise"):
        noises = [photo_noise(obj, obj.layout.x_init, o, photo_only=m.points is None)
                  for obj, m, o in zip(objectives, marks, photo_opts)]
        lams = np.array([nz["lambda"] for nz in noises])
        unit = len(lams) / float(np.sum(1.0 / lams))         # harmonic mean: the weights c_p average 1
        multi = MultiPhotoObjective(objectives, layout, photo_weights=unit / lams, unit=unit)
        one_moment = bool(opts.shared_expression and n > 1 and opts.photo_consistency)
        if one_moment:                                  # one moment: one surface, one light
            add_consistency(multi, layout.x_init, noises, opts, photo_rngs)
            if opts.shared_albedo:
                apply_shared_albedo(multi, layout.x_init, noises)
    if opts.initial_colour or (opts.initial_colour is None and not one_moment):
        with timer("colour"):
            # the shared colour under every weight the photos' points carry (a shared misfit such as a
            # beard weighed down), then each photo's noise, and what depends on it, measured there
            layout.x_init = multi_initial_colour(multi, layout.x_init, opts.colour_rounds)
            for p, obj in enumerate(objectives):
                update_photo_noise(obj, layout.photo_vector(layout.x_init, p), noises[p], after="initial colour")
            multi.set_noise([nz["lambda"] for nz in noises])
            if one_moment:
                if opts.shared_albedo:
                    apply_shared_albedo(multi, layout.x_init, noises)
                measure_consistency(multi, layout.x_init, noises)
    with timer("optimise"):
        with_marks = any(m.points is not None for m in marks)
        ga_settings = opts.ga_settings(with_marks)
        stages = plan_stages(method, opts, opts.total_units(method, with_marks), ga_settings)
        runners = {**STAGE_RUNNERS, "sgd": _MultiSGDRunner}
        refresh = _multi_refresh(view, marks, noises, photo_opts)
        outcome = run_stages(method, multi, stages, opts, ga_settings, optimiser_rng, callback=callback,
                             fit_start=timer.start, refresh=refresh, runners=runners)
    if n > 1 and opts.identity_check:
        with timer("identity check"):
            check = identity_check(multi, layout.to_full(outcome.x_free), list(range(n)), opts,
                                   optimiser_rng.spawn(1)[0], colour_scales=check_scales(noises))
            odd = odd_photo(check)
        if odd is not None:
            # the fit again without the odd photo (the same seed: the fit the photos would get without
            # it), so that its photo and landmarks do not pull α, β; then its own pose for that identity
            keep = [p for p in range(n) if p != odd]
            for p in keep:          # the re-run builds its own: drop these (a 12 MP photo's planes are 150 MB)
                multi.objectives[p] = None
            inner = _run([photos[p] for p in keep], model, method, [marks_in[p] for p in keep], opts, rng,
                         callback, [names[p] for p in keep], timer, found=[marks[p] for p in keep])
            return _with_left_out(inner, keep, odd, method, model, multi, marks, starts, noises, photo_opts, opts,
                                  timer, names, check, optimiser_rng.spawn(1)[0])
        return _make_result(method, model, multi, marks, starts, outcome, photo_opts, timer, names, noises, check)
    return _make_result(method, model, multi, marks, starts, outcome, photo_opts, timer, names, noises, None)


# --------------------------------------------------------------------------- a photo of somebody else
#: The identity check's tail probability: Wilks' cuts (χ² with one degree of freedom per shared
#: coefficient; for one coefficient, the smallest excess the check acts on) at 1 − IDENTITY_ALPHA.
IDENTITY_ALPHA = 1e-3


def identity_cut(weights, alpha: float = IDENTITY_ALPHA) -> float:
    """The 1 − ``alpha`` quantile of ``½ Σ w_i Z_i²`` (Z_i independent N(0, 1)) per coefficient, in
    nats; an int ``k`` is k weights of 1, i.e. ``χ²_k(1 − alpha) / (2k)`` (Wilks). Pearson's
    approximation: the shifted, scaled χ² with the same first three cumulants (exact for equal
    weights; within 1.5 % of Imhof's inversion at 10⁻³ on the identity check's weights)."""
    from scipy.special import chdtri      # χ²'s inverse survival function (scipy.stats costs 0.3 s to import)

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
    other photos'. Laplace's approximation of the SGD minimisations of :func:`sgd_identity_check`
    (Rao's score test in place of the likelihood ratio: the same statistic to second order, from the
    joint fit's gradients alone), at the cost of one Jacobian per photo; where the energy's kinks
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
    (``ratio_cut``), so that a photo that says almost nothing about the identity is not left out
    for a ratio of two small numbers. Wilks' cut for all k coefficients (:func:`identity_cut`),
    which the same person passes far below, is reported beside it (``cut``).

    Returns ``{"photos", "nats" (D_p), "per_coefficient" (D_p / k), "cut" (Wilks, nats per
    coefficient), "expected" (E₀, nats), "null_cut" (per photo, nats per coefficient), "ratio",
    "ratio_cut", "k"}``.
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
    return {"photos": list(photos), "nats": nats, "per_coefficient": nats / max(k, 1), "cut": identity_cut(k),
            "null_cut": np.array(cuts), "expected": expected, "ratio": ratio, "ratio_cut": ratio_cut, "k": k}


def check_scales(noises) -> np.ndarray:
    """Per photo ``λ_p / λ'_p``: the identity check's colour terms at the correlation-area noise ``λ'_p``
    (its decision rule, ``D_p / E₀`` cut at 1, was measured at that calibration on four kinds of photos,
    docs/fitting.md), whatever noise estimate the fit itself used."""
    return np.array([nz["lambda"] / nz["lambda_correlation"] if nz.get("lambda_correlation") else 1.0
                     for nz in noises])


def _identity_entries(lay) -> np.ndarray:
    """The free shared entries the identity check compares: identity and colour. A shared expression
    (photos of one moment) is profiled out per photo, as each photo's own is: the check asks whether
    a photo shows the same person, not the same expression (a detector's mouth on one photo would
    otherwise read as somebody else)."""
    head = lay.n_shape + lay.n_colour
    mask = lay.free[:head].copy()
    mask[lay.n_identity:lay.n_shape] = False
    return np.flatnonzero(mask)


def sgd_identity_check(multi: MultiPhotoObjective, x_full: np.ndarray, photos: list[int], opts: FitOptions,
                       rng) -> dict:
    """The identity check by minimisation (the reference :func:`identity_check` approximates): for
    each photo, ``D_p`` from SGD minimisations from the joint fit (:func:`_continue`) of photo
    ``p``'s negative log-posterior with its own identity and with the other photos', and of the
    other photos'. Returns ``{"photos", "nats", "per_coefficient"}``; four single-photo fits' time
    for two photos."""
    lay = multi.layout
    head = lay.n_shape + lay.n_colour
    k = len(_identity_entries(lay))
    cache: dict[tuple, tuple] = {}

    def fitted(group):
        if group not in cache:
            cache[group] = _continue(multi, list(group), x_full, opts, rng)
        return cache[group]

    nats = []
    for p in photos:
        _, own = fitted((p,))
        x_others, _ = fitted(tuple(q for q in photos if q != p))
        _, held = _continue(multi, [p], x_full, opts, rng, shared=x_others[:head])
        nats.append(held - own)
    nats = np.array(nats)
    return {"photos": list(photos), "nats": nats, "per_coefficient": nats / max(k, 1)}


def _continue(multi: MultiPhotoObjective, photos: list[int], x_full: np.ndarray, opts: FitOptions, rng,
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
    runner = _MultiSGDRunner(sub, opts, {}, rng)
    res = runner.run(_CheckStage(opts.iterations), lay.to_free(x0), None, None)
    x = lay.to_full(res.x)
    return x, float(sub.nats(sub.energy_full(x[None])[0]))


@dataclass(frozen=True)
class _CheckStage:
    units: int
    index: int = -1


def odd_photo(check: dict) -> int | None:
    """The photo the identity check leaves out, or None: of the photos whose statistic is above
    their cut (``ratio`` against ``ratio_cut`` from :func:`identity_check`; ``per_coefficient``
    against Wilks' ``cut`` from :func:`sgd_identity_check`), the one furthest above it (relative to
    its cut). Of two photos that disagree neither can be told apart as the stranger: the first
    photo (the one the mesh shows) is the reference, the other is left out."""
    if "ratio" in check:
        per, cut = np.asarray(check["ratio"]), np.asarray(check["ratio_cut"])
    else:
        per, cut = np.asarray(check["per_coefficient"]), np.asarray(check["cut"])
    if not np.any(per > cut):
        return None
    photos = check["photos"]
    if len(photos) == 2:
        return photos[1]
    return photos[int(np.argmax(per / cut))]


def _identity_parts(check: dict, i: int) -> dict:
    """The ``i``-th photo's figures of the identity check for its ``energy_parts`` (nats)."""
    return {"identity_nats": float(check["nats"][i]), "identity_expected_nats": float(check["expected"][i]),
            "identity_null_cut_nats": float(check["null_cut"][i] * check["k"]),
            "identity_ratio": float(check["ratio"][i]), "identity_ratio_cut": float(check["ratio_cut"][i])}


def _with_left_out(inner: FitResult, keep: list[int], odd: int, method, model, multi, marks, starts, noises,
                   photo_opts, opts, timer, names, check: dict, rng) -> FitResult:
    """The fit of the photos ``keep`` (``inner``) with photo ``odd`` added back: its camera, light
    and expression fitted for the shared identity and colour, which it no longer moves; the
    photos in their order, each with its score of ``check``; a warning naming it."""
    layout = multi.layout
    head = layout.n_shape + layout.n_colour
    x = layout.x_init.copy()
    x[:layout.n_identity], x[layout.n_shape:head] = inner.alpha, inner.beta
    if layout.shared_expression:     # photos of one moment: the others' expression is this photo's too
        x[layout.n_identity:layout.n_shape] = _fitted_expression(multi.objectives[odd].model,
                                                                 inner.photos[0].expression)
    xp, _ = _continue(multi, [odd], x, opts, rng, shared=x[:head])
    _, index = multi.subset([odd])
    x[index] = xp
    left = _photo_fit(method, model, multi, x, odd, marks, starts, noises, photo_opts[odd], timer, names)
    fits = list(inner.photos)
    fits.insert(odd, left)
    score = dict(zip(check["photos"], np.asarray(check["per_coefficient"], np.float64)))
    where = {p: i for i, p in enumerate(check["photos"])}
    fits = [replace(pf, index=p, name=names[p], score=float(score.get(p, np.nan)), outlier=pf.outlier or p == odd,
                    energy_parts={**pf.energy_parts, **(_identity_parts(check, where[p]) if p in where else {})})
            for p, pf in enumerate(fits)]
    others = ", ".join(names[p] for p in keep)
    i = where[odd]
    warning = (f"{names[odd]} may show somebody else: the identity of {others} explains it "
               f"{check['nats'][i]:.1f} nats worse than its own, {check['ratio'][i]:.2f} × what the model expects of "
               f"a photo of the same person (cut {check['ratio_cut'][i]:.2f}); it was left out of the shared "
               "identity and colour")
    first = fits[0].result
    timings = timer.finish()
    single = {k: getattr(first, k) for k in ("camera", "light", "landmarks2d_input", "landmarks2d_fitted",
                                             "landmark_residuals_px", "parameters", "landmarks_source",
                                             "landmark_convention", "landmark_vertices", "focal_source", "noise",
                                             "vertices")}
    return replace(inner, **single, photos=fits, warnings=[warning] + list(inner.warnings),
                   evaluations=int(inner.evaluations + multi.nfev), seconds=timings["total"], timings=timings)


def _find(find_landmarks, given, photo, opts, name):
    from ..landmarks import NoFaceError

    if given is not None and not isinstance(given, str):
        from ..landmarks import validate_landmarks

        try:
            points = validate_landmarks(given, photo.shape)
        except ValueError as exc:
            raise FitError(f"{name}: {exc}") from None
        check_landmark_order(points, name)
    try:
        marks = find_landmarks(given, photo, opts)
    except NoFaceError as exc:
        raise NoFaceError(f"{name}: {exc}") from None
    except FitError as exc:
        raise FitError(f"{name}: {exc}") from None
    if marks.source == "detected":
        check_landmark_order(marks.points, name)
    return marks


def _identity_count(model, opts) -> int:
    return model.n_shape if opts.n_shape is None else min(opts.n_shape, model.n_shape)


def _model_expression(view, own: np.ndarray | None) -> np.ndarray | None:
    """A photo's fitted expression block in the model's coefficients (the view's centre and scale)."""
    if not hasattr(view, "model_expression"):
        return own
    return view.model_expression(np.zeros(0) if own is None else own)


def _fitted_expression(view, expression: np.ndarray) -> np.ndarray:
    """The inverse of :func:`_model_expression`."""
    if not hasattr(view, "fitted_expression"):
        return np.asarray(expression, np.float64)
    return view.fitted_expression(expression)


class _PhotoStreams:
    """The single-photo pipeline's stream interface (``points()``) over one photo's generator."""

    def __init__(self, rng: np.random.Generator) -> None:
        self._rng = rng

    def points(self) -> np.random.Generator:
        return self._rng.spawn(1)[0]


# --------------------------------------------------------------------------- the shared shape
def _expression_rows(model, ids, ne: int):
    if ne == 0:
        return None
    return (model.expression_basis[:ne, ids, :] * model.expression_std[:ne, None, None]).astype(np.float64)


def joint_landmark_shape(model, marks: list, starts: list, n_identity: int, n_expression: int = 0,
                         rounds: int = 3, shared_expression: bool = False) -> list:
    """One linear MAP identity from every photo's landmarks (and each photo's expression), the
    photos' poses refined for it; returns the starts with the shared shape block ``[α, e_p]``.

    For each photo's fixed camera the perspective constraints ``f·X_c − (u − c_x)·Z_c = 0`` are
    linear in the coefficients (:func:`engine.pose.fit_shape_to_landmarks`); the photos' rows are
    stacked over the unknowns ``[α, e₁, …, e_n]``, each row weighted by its landmark's IRLS weight
    under that photo's noise model (Student-t: a misplaced point weighs little), with the N(0, 1)
    prior of every coefficient. Then each photo's pose is refined for the new shape (robust
    Gauss–Newton, its own focal kept) and the jaw contour re-found; ``rounds`` times.
    ``shared_expression``: one expression for all photos (taken at one moment): unknowns ``[α, e]``.
    """
    from ..pose._contour import ContourRows
    from ..landmarks._noise import GroupShift
    from ..pose._landmark_fit import _initial_pose, _own_q, _refine_pose, _rho_slope

    k, ne, n = n_identity, n_expression, len(starts)
    with_marks = [p for p, m in enumerate(marks) if m.points is not None]
    if not with_marks:
        return starts
    id_basis = (model.shape_basis[:k] * model.shape_std[:k, None, None])
    ex_basis = None if ne == 0 else model.expression_basis[:ne] * model.expression_std[:ne, None, None]
    contour = ContourRows.from_model(model) if any(m.convention == "2d" for m in marks) else None
    alpha = np.zeros(k)
    expr = [np.zeros(ne) for _ in range(n)]
    cams = [s.camera for s in starts]
    ids = [np.asarray(s.vertex_ids if s.vertex_ids is not None else model.landmarks, np.int64).copy()
           for s in starts]
    inv_s2 = {}
    for p in with_marks:
        m = marks[p]
        w = np.ones(len(m.points)) if m.weights is None else m.weights
        inv_s2[p] = np.where(w > 0, w / np.maximum(m.sigma, 1e-9) ** 2, 0.0)
    shifts = {}                                          # landmark_correlation="group"
    for p in with_marks:
        if marks[p].shift_share is not None:
            shifts[p] = GroupShift(inv_s2[p], marks[p].shift_share)
            inv_s2[p] = shifts[p].own_inv_s2

    def positions(p, vids):
        pts = model.shape_mean[vids].astype(np.float64) + np.tensordot(alpha, id_basis[:, vids], 1)
        if ne:
            pts = pts + np.tensordot(expr[p], ex_basis[:, vids], 1)
        return pts

    # start from the mean of the photos' own landmark shapes
    own = [starts[p].alpha[:k] for p in with_marks if np.all(np.isfinite(starts[p].alpha[:k]))]
    alpha = np.mean(own, 0) if own else np.zeros(k)      # a failed per-photo shape (NaN) is left out
    for _ in range(rounds):
        rows, rhs = [], []
        width = k + ne * (1 if shared_expression else n)
        for p in with_marks:
            lm, cam, vids = marks[p].points, cams[p], ids[p]
            sh = shifts.get(p)
            q = _own_q(cam, positions(p, vids), lm, inv_s2[p], marks[p].nu or 0.0, sh)
            weight = 2.0 * _rho_slope(q, marks[p].nu or 0.0) * inv_s2[p]
            if sh is None:
                A_id, A_ex, b = _linear_rows(model, cam, lm, vids, id_basis, ex_basis, weight)
            else:
                A_id, A_ex, b = _shifted(_linear_rows(model, cam, lm, vids, id_basis, ex_basis,
                                                      np.ones(len(lm))), sh, weight)
            A = np.zeros((len(b), width))
            A[:, :k] = A_id
            if ne:
                at = k if shared_expression else k + p * ne
                A[:, at:at + ne] = A_ex
            rows.append(A)
            rhs.append(b)
        A, b = np.concatenate(rows), np.concatenate(rhs)
        # Σ w e² is twice the IRLS negative log-likelihood; the prior ½|u|² → the identity below
        ok = np.all(np.isfinite(A), 1) & np.isfinite(b)       # a photo's degenerate rows are left out
        u = np.linalg.solve(A[ok].T @ A[ok] + np.eye(width), -A[ok].T @ b[ok])
        u = np.clip(np.nan_to_num(u), -3.0, 3.0)
        alpha = u[:k]
        for p in with_marks:
            if ne:
                at = k if shared_expression else k + p * ne
                expr[p] = u[at:at + ne]
            pts, nu, sh = positions(p, ids[p]), marks[p].nu or 0.0, shifts.get(p)
            if not math.isfinite(_robust_cost(cams[p], pts, marks[p].points, inv_s2[p], nu, sh)):
                c = cams[p]   # the photo's own estimate failed: solvePnP again with the shared shape
                cams[p] = _initial_pose(pts, marks[p].points, c.focal, c.cx, c.cy, c.width, c.height, inv_s2[p] > 0)
            refined = _refine_pose(cams[p], pts, marks[p].points, inv_s2[p], nu, shift=sh)
            # keep a refined pose only when it is finite and explains the landmarks better
            if _robust_cost(refined, pts, marks[p].points, inv_s2[p], nu, sh) < _robust_cost(
                    cams[p], pts, marks[p].points, inv_s2[p], nu, sh):
                cams[p] = refined
            if contour is not None and marks[p].convention == "2d":
                ids[p][:17] = contour.select_from(positions(p, contour.vertices), cams[p])
    out = []
    for p, s in enumerate(starts):
        block = np.concatenate([alpha, expr[p]]) if ne else alpha.copy()
        if p in inv_s2:
            out.append(replace(s, camera=cams[p], alpha=block, vertex_ids=ids[p] if s.vertex_ids is not None
                               else s.vertex_ids))
        else:
            out.append(replace(s, alpha=block))
    return out


def _robust_cost(cam, pts, lm, inv_s2, nu, shift=None) -> float:
    from ..pose._landmark_fit import _rho

    if not (np.all(np.isfinite(cam.R)) and np.all(np.isfinite(cam.t))):
        return math.inf
    xc = cam.to_camera(pts)
    if np.any(xc[:, 2] <= 1e-3):
        return math.inf
    r = cam.project(pts) - lm
    extra = 0.0
    if shift is not None:
        (ru, cu), (rv, cv) = shift.split(r[:, 0]), shift.split(r[:, 1])
        r, extra = np.stack([ru, rv], 1), float(shift.shift_cost(cu, cv))
    q = np.sum(r ** 2, 1) * inv_s2
    cost = float(np.sum(_rho(q, nu))) + extra
    return cost if math.isfinite(cost) else math.inf


def _shifted(rows, shift, weight):
    """:func:`_linear_rows` (unweighted) under the equicorrelated likelihood: each coordinate's rows
    split into the points' own parts (``√weight`` applied) and the groups' shifts (their prior)."""
    A_id, A_ex, b = rows
    n = len(b) // 2
    parts = [A_id, b[:, None]] + ([] if A_ex is None else [A_ex])
    Ab = np.concatenate(parts, 1)
    blocks = []
    for half in (Ab[:n], Ab[n:]):
        own, shifts = shift.project_rows(half)
        blocks += [own * np.sqrt(np.maximum(weight, 0.0))[:, None], shifts * np.sqrt(shift.shift_prec)[:, None]]
    out = np.concatenate(blocks)
    k = A_id.shape[1]
    return out[:, :k], (None if A_ex is None else out[:, k + 1:]), out[:, k]


def _linear_rows(model, cam, lm, vids, id_basis, ex_basis, weight):
    """Rows ``A_id α + A_ex e + b ≈ 0`` (px-like units, √weight applied) of one photo's landmarks."""
    mean = model.shape_mean[vids].astype(np.float64)
    R, t, f = cam.R, cam.t, cam.focal
    du, dv = lm[:, 0] - cam.cx, lm[:, 1] - cam.cy
    z = mean @ R[2] + t[2]
    a_u = f * R[0][None, :] - du[:, None] * R[2][None, :]
    a_v = f * R[1][None, :] - dv[:, None] * R[2][None, :]
    sw = np.sqrt(np.maximum(weight, 0.0)) / z

    def project(basis):
        bl = basis[:, vids, :].astype(np.float64)
        return np.concatenate([np.einsum("lc,klc->lk", a_u, bl) * sw[:, None],
                               np.einsum("lc,klc->lk", a_v, bl) * sw[:, None]])

    b = np.concatenate([(np.sum(a_u * mean, 1) + f * t[0] - du * t[2]) * sw,
                        (np.sum(a_v * mean, 1) + f * t[1] - dv * t[2]) * sw])
    return project(id_basis), (None if ex_basis is None else project(ex_basis)), b


# --------------------------------------------------------------------------- photos of one moment
def add_consistency(multi: MultiPhotoObjective, x_full: np.ndarray, noises, opts: FitOptions, rngs) -> None:
    """Compare every later photo with the first (:class:`engine.objective._consistency.PhotoConsistency`):
    points of the first seen by both cameras at ``x_full``, each comparison weighted by its noise."""
    from ..objective._consistency import PhotoConsistency

    for p in range(1, multi.n_photos):
        term = PhotoConsistency(multi.objectives[0], multi.objectives[p], opts.consistency_points,
                                rng=rngs[p].spawn(1)[0])
        multi.add_consistency(term, (0, p), None)
    multi.resample_consistency(x_full)
    measure_consistency(multi, x_full, noises)


def apply_shared_albedo(multi: MultiPhotoObjective, x_full: np.ndarray, noises) -> list[dict]:
    """Weigh down the colour terms where the photos of one moment share a residual the colour model
    cannot explain (:func:`engine.fitting._robust.shared_albedo_weights`); kept for the report. The
    photos' noise scales stay as measured on their own robust likelihoods: the weights say where the
    colour model is wrong, not that the rest of the photo is less noisy."""
    from ._robust import shared_albedo_weights

    multi.shared_albedo = True
    found = shared_albedo_weights(multi, x_full, float(noises[0].get("length_px") or np.nan))
    multi.shared_albedo_report = found
    return found


def measure_consistency(multi: MultiPhotoObjective, x_full: np.ndarray, noises) -> list[dict]:
    """Each comparison's noise scale ``λ_ab`` at ``x_full`` from the information equality, as a photo's
    colour term's (blocks two of photo ``a``'s correlation lengths wide); stored in the objective and
    returned for the report. Too few points or blocks: the comparison is left out (weight 0)."""
    from ..objective._information import BLOCK_LENGTHS, block_scale

    out = []
    for entry in multi.consistency:
        term, (a, b), _ = entry
        xa, xb = multi.layout.photo_vector(x_full, a), multi.layout.photo_vector(x_full, b)
        length = float(noises[a].get("length_px") or np.nan)
        stats = {"lambda": None, "blocks": 0}
        if term.M and np.isfinite(length):
            u, v, r, valid, J = term.residuals_and_jacobian(xa, xb)
            stats = block_scale(u[valid], v[valid], r[:, valid], J[:, valid], term.M,
                                max(BLOCK_LENGTHS * length, 2.0))
        entry[2] = stats["lambda"]
        out.append({"photos": [a + 1, b + 1], "points": int(term.M), "lambda": stats["lambda"],
                    "blocks": int(stats["blocks"]), "energy": float(term.energy_full(xa[None], xb[None])[0])})
    multi.consistency_report = out
    return out


# --------------------------------------------------------------------------- the stages
def _multi_refresh(model, marks, noises, photo_opts):
    """Each photo's own stage refresh (its blur at the model's resolution, points on its visible
    surface, its photo noise re-measured at the current best, its jaw contour), then the photo
    weights and the unit for the photos' new noise (:meth:`MultiPhotoObjective.set_noise`)."""
    from ._pipeline import stage_refresh

    hooks = [stage_refresh(model, m, nz) for m, nz in zip(marks, noises)]

    def refresh(multi: MultiPhotoObjective, stage, x_full: np.ndarray) -> None:
        for p, (obj, hook) in enumerate(zip(multi.objectives, hooks)):
            hook(obj, replace(stage, blur=photo_opts[p].blur[stage.index]), multi.layout.photo_vector(x_full, p))
            _drop_other_blurs(obj)
        multi.set_noise([nz["lambda"] for nz in noises])
        if multi.consistency:        # their points among the stage's new ones, their noise at the current best
            multi.resample_consistency(x_full)
            if multi.shared_albedo:
                apply_shared_albedo(multi, x_full, noises)
            measure_consistency(multi, x_full, noises)
    return refresh


def _drop_other_blurs(obj) -> None:
    """Forget a photo's blurred copies but the current stage's: the stages run coarse to fine and
    never go back, and with several photos each copy is a float32 photo (24 MB per 2 MP)."""
    cache = getattr(obj, "_blurred", None)
    if isinstance(cache, dict):
        for sigma in [s for s in cache if s != obj.blur_sigma]:
            del cache[sigma]


class _MultiSGDRunner(_SGDRunner):
    """Blanz & Vetter's SGD on the combined vector: per iteration ``sgd_points`` random sample
    points in every photo (each photo's colour term estimated as in a single-photo fit)."""

    def __init__(self, objective: MultiPhotoObjective, opts: FitOptions, ga_settings: dict, rng):
        self.objective, self.opts, self.rng = objective, opts, rng
        self.layout = objective.layout
        self.lower, self.upper = self.layout.free_bounds()
        self.groups = self.layout.sgd_groups()

    def sample_points(self, r):
        """``sgd_points`` random sample points in every photo (one index array per photo)."""
        return [r.choice(o.K, size=min(self.opts.sgd_points, o.K), replace=False) for o in self.objective.objectives]


# --------------------------------------------------------------------------- the result
def _photo_fit(method, model, multi: MultiPhotoObjective, x: np.ndarray, p: int, marks, starts, noises, opts,
               timer, names) -> PhotoFit:
    """Photo ``p``'s :class:`PhotoFit` at the combined vector ``x`` (its view as a single-photo fit)."""
    from ._pipeline import make_result

    layout, obj = multi.layout, multi.objectives[p]
    xp = layout.photo_vector(x, p)
    sub = StagesOutcome(obj.layout.to_free(xp))
    # the objective's model is the fit's view (identity + expression); the result's vertices the model's own
    view = make_result(method, obj.model, obj, marks[p], sub, opts, timer, starts[p], noises[p],
                       output_model=model)   # finest blur
    _, terms = obj.energy_full(xp[None], parts=True)
    parts = {"colour": float(terms["colour"][0]), "landmarks": float(terms["landmarks"][0]),
             "visible_fraction": float(np.asarray(terms["visible_fraction"])[0]),
             "photo_weight": float(multi.photo_weights[p])}
    # in the model's coefficients (the fit's are relative to its prior's centre, as one photo's are)
    own = layout.photo_expression(x, p)
    expression = _model_expression(obj.model, own)
    return PhotoFit(p, names[p], view, expression, parts)


def _make_result(method, model, multi: MultiPhotoObjective, marks, starts, outcome: StagesOutcome, photo_opts,
                 timer, names, noises, check: dict | None) -> FitResult:
    layout = multi.layout
    x = layout.to_full(outcome.x_free)
    fits = [_photo_fit(method, model, multi, x, p, marks, starts, noises, photo_opts[p], timer, names)
            for p in range(layout.n_photos)]
    total = float(multi.energy_full(x[None])[0])
    if check is not None:       # each photo's excess (nats per shared coefficient) for the report
        fits = [replace(pf, score=float(d), energy_parts={**pf.energy_parts, **_identity_parts(check, i)})
                for i, (pf, d) in enumerate(zip(fits, check["per_coefficient"]))]
    # the single-photo fields are the first photo's; its energy history is the optimiser's
    first = replace(fits[0].result, energy_history=outcome.energy_history(), history=outcome.history(),
                    stopped=outcome.stopped, optimizer_result=outcome.results[-1] if outcome.results
                    else fits[0].result.optimizer_result)
    if multi.consistency:        # photos of one moment compared with each other: at the fit
        first = replace(first, noise={**first.noise, "consistency": [
            {**rep, "energy_at_fit": float(term.energy_full(layout.photo_vector(x, a)[None],
                                                             layout.photo_vector(x, b)[None])[0])}
            for rep, (term, (a, b), _) in zip(multi.consistency_report, multi.consistency)]})
        if multi.shared_albedo_report is not None:
            first = replace(first, noise={**first.noise, "shared_albedo": multi.shared_albedo_report})
    ns, nc = layout.n_shape, layout.n_colour
    timings = timer.finish()
    return replace(first, alpha=x[:layout.n_identity].copy(), beta=x[ns:ns + nc].copy(), energy=total,
                   evaluations=int(multi.nfev), seconds=timings["total"], timings=timings, photos=fits,
                   warnings=[])

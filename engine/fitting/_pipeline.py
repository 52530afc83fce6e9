"""The fitting pipeline behind :func:`engine.fit`, one named step per stage of the data flow::

    photo ─► find_landmarks ─► initial_pose (pose + linear landmark shape, or photo-only search)
          ─► build_objective ─► initial_light ─► photo_noise ─► initial_colour (the colour's MAP, the
             light again, the noise again) ─► run_stages (GA | SGD, coarse to fine)
          ─► make_result (coefficients, camera, light, mesh, energy history, timings)

Both engines share the initialisation policy (:attr:`FitOptions.init`): ``"estimate"`` starts from
the landmark/pose/light estimate (the GA's population is drawn around it, SGD starts at it);
``"random"`` is the paper's setting (the GA's population uniform in the bounds, SGD from one
uniform random point). The stages are planned and run by ``engine.fitting._stages``.
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np
from scipy.optimize import OptimizeResult

from ..objective import RHO, Objective, ParameterLayout, light_direction
from ..render import Camera, Light, mouth_cavity
from ._options import METHODS, FitError, FitOptions
from ._result import FitProgress, FitResult
from ._stages import StagesOutcome, plan_stages, run_stages

__all__ = ["fit"]


# --------------------------------------------------------------------------- the public entry point
def fit(image: np.ndarray, model, *, method: str = "ga", landmarks="detect",
        options: FitOptions | dict | None = None, rng=None,
        callback: Callable[[FitProgress], bool | None] | None = None) -> FitResult:
    """Fit the morphable model to one photo.

    Parameters
    ----------
    image : (H, W, 3) uint8, or a list of them
        RGB photo; a list is several photos of one person, one fit (:func:`engine.fitting.fit_multi`;
        ``landmarks`` then takes one entry per photo or a single ``"detect"``/None).
    model : MorphableModel
    method : {"ga", "sgd"}
        The paper's improved GA or Blanz & Vetter's stochastic gradient descent.
    landmarks : (68, 2) array, "detect" or None
        Given 0-based iBUG landmarks; ``"detect"`` runs :func:`engine.landmarks.detect_landmarks`;
        None is the paper's photo-only setting (no landmark term, default frontal start).
    options : FitOptions, dict or None
    rng : None, int or numpy.random.Generator
        Randomness (defaults to ``options.seed``); the fit is deterministic given it.
    callback : callable, optional
        ``callback(FitProgress)``; returning True stops the fit (``FitResult.stopped``).

    Returns
    -------
    FitResult

    Raises
    ------
    FitError
        Input the fit cannot use (image, landmarks, method); checked before any work is done.
    ValueError
        Bad options (:meth:`FitOptions.from_dict`).
    """
    if isinstance(image, (list, tuple)):   # several photos of one person (issue 8): engine.fitting._multi
        from ._multi import fit_multi
        return fit_multi(image, model, method=method, landmarks=landmarks, options=options, rng=rng,
                         callback=callback)
    opts = FitOptions.from_dict(options) if not isinstance(options, FitOptions) else options
    opts.validate()
    if method not in METHODS:
        raise FitError(f"method must be one of {METHODS}, got {method!r}")
    photo = _check_image(image)
    with _thread_limits(opts.threads):
        return _run(photo, model, method, landmarks, opts, rng, callback)


def _run(photo, model, method, landmarks, opts, rng, callback) -> FitResult:
    """The steps in order, each timed (the timings do not overlap)."""
    from ._expression import fit_view

    timer = _StepTimer()
    output_model = model
    model = fit_view(model, _n_components(model, opts)[0], opts.expressions,  # identity (+ expression)
                     opts.expression_prior, opts.expression_scale)
    streams = _RandomStreams(opts.seed if rng is None else rng)
    with timer("landmarks"):
        marks = find_landmarks(landmarks, photo, opts)
    with timer("pose"):
        start = initial_pose(photo, model, marks, opts, streams)
    opts = model_resolution(model, start, opts)
    with timer("objective"):
        objective = build_objective(model, photo, marks, start, opts, streams.points())
    with timer("light"):
        layout = objective.layout
        layout.x_init = layout.clip(initial_light(objective, layout.x_init))
    with timer("noise"):
        noise = photo_noise(objective, layout.x_init, opts, photo_only=marks.points is None)
    if opts.initial_colour is not False:
        with timer("colour"):
            layout.x_init = initial_colour(objective, layout.x_init, opts.colour_rounds)
            update_photo_noise(objective, layout.x_init, noise, after="initial colour")
    with timer("optimise"):
        ga_settings = opts.ga_settings(marks.points is not None)
        stages = plan_stages(method, opts, opts.total_units(method, marks.points is not None), ga_settings)
        outcome = run_stages(method, objective, stages, opts, ga_settings, streams.optimiser,
                             callback=callback, fit_start=timer.start, refresh=stage_refresh(model, marks, noise))
    return make_result(method, model, objective, marks, outcome, opts, timer, start, noise, output_model)


# --------------------------------------------------------------------------- step 1: landmarks
@dataclass
class Landmarks2D:
    """The landmark step's output: the 2D landmarks and how much the landmark term trusts each.

    Attributes
    ----------
    points : (68, 2) ndarray or None
        0-based pixel positions; None for a photo-only fit.
    source : {"given", "detected"} or None
    weights : (68,) ndarray or None
        Relative weight of each landmark in the pose, the linear shape fit and the landmark term
        (``FitOptions.jaw_weight`` on the 17 jaw-contour points, 1 elsewhere).
    sigma : (68,) ndarray or None
        Noise scale of each landmark (px) from the noise model (``landmark_noise="measured"``).
    nu : float or None
        Student-t degrees of freedom of that noise.
    convention : {"2d", "3d"} or None
        Whether the jaw points follow the outline in the photo (2d) or fixed 3D points (3d).
    shift_share : (68,) ndarray or None
        The share of each landmark's variance its group shares (``landmark_correlation="group"``).
    """

    points: np.ndarray | None
    source: str | None
    weights: np.ndarray | None
    sigma: np.ndarray | None = None
    nu: float | None = None
    convention: str | None = None
    shift_share: np.ndarray | None = None


def find_landmarks(landmarks, photo: np.ndarray, opts: FitOptions) -> Landmarks2D:
    """Given landmarks validated, ``"detect"`` detected, None (photo only) passed on."""
    if landmarks is None:
        return Landmarks2D(None, None, None)
    if isinstance(landmarks, str):
        if landmarks != "detect":
            raise FitError(f"landmarks must be a (68, 2) array, 'detect' or None, got {landmarks!r}")
        try:
            from ..landmarks import detect_landmarks
            points, source = np.asarray(detect_landmarks(photo), np.float64), "detected"
        except ImportError as exc:  # pragma: no cover - depends on the installation
            raise FitError(f"automatic landmark detection is not available ({exc}); pass landmarks "
                           "explicitly (e.g. from a .pts file) or landmarks=None") from None
    else:
        from ..landmarks import validate_landmarks
        points, source = np.asarray(validate_landmarks(landmarks, photo.shape), np.float64), "given"
    weights = np.ones(len(points))
    weights[:17] = opts.jaw_weight
    from ..landmarks._noise import LandmarkNoise

    shifts = opts.landmark_correlation == "group"
    noise = (LandmarkNoise.detected(shifts) if source == "detected"
             else LandmarkNoise.given(opts.given_landmark_scale, shifts=shifts))
    convention = opts.landmark_convention or ("2d" if source == "detected" else "3d")
    return Landmarks2D(points, source, weights, noise.sigma_px(points), noise.nu, convention, noise.shift_share)


# --------------------------------------------------------------------------- step 2: initial pose
@dataclass
class InitialPose:
    """Where the optimiser starts: the camera, the shape, and the pose box around them.

    Attributes
    ----------
    camera : Camera
        The start pose (the objective's ρ pose entries are offsets from it).
    alpha : (n_shape,) ndarray
        Start shape coefficients (σ units).
    rotation_bound, translation_bound, depth_bound : float
        Half-widths of the pose box around ``camera``: rad, mm (x, y), mm (z).
    vertex_ids : (68,) int ndarray or None
        The model vertex of each landmark (the jaw's on the contour for 2D landmarks; None: the
        model's own landmark vertices).
    focal_source : str
        ``"given"``/``"exif:…"`` (known), ``"prior"`` (estimated under the focal prior) or
        ``"search"`` (the legacy free search), ``"default"`` (photo only).
    """

    camera: Camera
    alpha: np.ndarray
    rotation_bound: float
    translation_bound: float
    depth_bound: float
    vertex_ids: np.ndarray | None = None
    focal_source: str = "search"


def _n_components(model, opts: FitOptions) -> tuple[int, int]:
    from ._expression import ShapeWithExpression

    if isinstance(model, ShapeWithExpression):      # identity already cut to n_shape, + expression
        ns = model.n_shape
    else:
        ns = model.n_shape if opts.n_shape is None else min(opts.n_shape, model.n_shape)
    nc = model.n_colour if opts.n_colour is None else min(opts.n_colour, model.n_colour)
    return ns, nc


def initial_pose(photo: np.ndarray, model, marks: Landmarks2D, opts: FitOptions, streams) -> InitialPose:
    """The start pose and shape: from the landmarks (solvePnP + linear shape fit in a focal search),
    or, photo only, a batched grid search from a frontal default camera (:mod:`engine.pose`)."""
    from ..pose import default_camera, estimate_pose, estimate_pose_and_shape
    from ..pose._search import search_pose

    h, w = photo.shape[:2]
    ns, _ = _n_components(model, opts)
    if marks.points is not None and opts.landmark_noise == "measured":
        return _map_landmark_pose(model, marks, (h, w), ns, opts)
    if marks.points is not None:
        if opts.shape_from_landmarks and ns > 0:
            camera, alpha = estimate_pose_and_shape(marks.points, model, (h, w), n_shape=ns,
                                                    sigma_px=opts.landmark_sigma_px, weights=marks.weights)
        else:
            camera, alpha = estimate_pose(marks.points, model, (h, w), weights=marks.weights), np.zeros(ns)
        return InitialPose(camera, alpha, opts.rotation_bound or 0.15, opts.translation_bound or 10.0,
                           opts.depth_bound or 40.0)
    wide = InitialPose(default_camera(model, (h, w)), np.zeros(ns), opts.rotation_bound or 0.4,
                       opts.translation_bound or 40.0, opts.depth_bound or 200.0)
    search = build_objective(model, photo, marks, wide, opts, streams.points())
    found = search_pose(search, max(opts.blur[0], 4.0))
    # the fit's pose box is centred on the face the search found
    return InitialPose(search.camera_for(found), wide.alpha, 0.25, 20.0, 80.0, focal_source="default")


def _map_landmark_pose(model, marks: Landmarks2D, size, ns: int, opts: FitOptions) -> InitialPose:
    """The MAP estimate of pose, focal and shape from the landmarks and their noise model."""
    from ..pose._contour import ContourRows
    from ..pose._landmark_fit import fit_landmarks, focal_prior

    sigma = np.where(marks.weights > 0, marks.sigma / np.sqrt(np.maximum(marks.weights, 1e-12)), np.inf)
    contour = ContourRows.from_model(model) if marks.convention == "2d" else None
    est = fit_landmarks(marks.points, model, size, sigma_px=sigma, nu=marks.nu, contour=contour,
                        focal=opts.focal, prior=_focal_prior(opts, size), n_shape=ns,
                        shape=opts.shape_from_landmarks and ns > 0, shift_share=marks.shift_share)
    source = (opts.focal_source or "given") if opts.focal is not None else "prior"
    return InitialPose(est.camera, est.alpha, opts.rotation_bound or 0.15, opts.translation_bound or 10.0,
                       opts.depth_bound or 40.0, vertex_ids=est.vertex_ids, focal_source=source)


def _focal_prior(opts: FitOptions, size):
    """``(μ, s)`` of the log-focal prior, or None when the focal is known."""
    from ..pose._landmark_fit import focal_prior

    return None if opts.focal is not None else focal_prior(size, opts.focal_prior_mm, opts.focal_prior_sd)


# --------------------------------------------------------------------------- step 3: the objective
def parameter_layout(ns: int, nc: int, start: InitialPose, opts: FitOptions) -> ParameterLayout:
    """Names, start values, bounds and the free mask of the parameter vector ``[α, β, ρ]``."""
    layout = ParameterLayout(ns, nc)
    layout.x_init[:ns] = start.alpha[:ns]
    for name in ("rot_x", "rot_y", "rot_z"):
        layout.set(name, 0.0, lower=-start.rotation_bound, upper=start.rotation_bound)
    for name in ("trans_x", "trans_y"):
        layout.set(name, 0.0, lower=-start.translation_bound, upper=start.translation_bound)
    layout.set("trans_z", 0.0, lower=-start.depth_bound, upper=start.depth_bound)
    if not opts.free_focal or opts.focal is not None:
        layout.fix(["log_focal"])
    if not opts.free_specular:
        layout.fix(["specular"])
    if opts.free_colour_transform:
        for name in ("gain_r", "gain_g", "gain_b", "offset_r", "offset_g", "offset_b", "contrast"):
            layout.free[layout.index(name)] = True
    return layout


def model_resolution(model, start: InitialPose, opts: FitOptions) -> FitOptions:
    """The options with every stage's blur widened to the model's resolution in this photo.

    The model's colour is a per-vertex signal, so its image holds no detail finer than the
    projected vertex spacing ``h`` (px); the photo is compared at that resolution, not at its
    own (skin pores, hair and sensor noise of a large photo would steer the fit). The
    anti-aliasing filter for a ``h``-fold downscale is a Gaussian of σ = (h − 1)/2 (the rule of
    ``skimage.transform.rescale``), combined with each stage's own blur in quadrature.
    """
    if not opts.antialias:
        return opts
    v = start.camera.project(model.shape_mean.astype(np.float64))
    t = np.asarray(model.triangles)
    edges = np.concatenate([np.linalg.norm(v[t[:, i]] - v[t[:, (i + 1) % 3]], axis=1) for i in range(3)])
    h = float(np.median(edges[np.isfinite(edges)])) if len(edges) else 1.0
    sigma = max(h - 1.0, 0.0) / 2.0
    return replace(opts, blur=tuple(float(np.hypot(b, sigma)) for b in opts.blur))


def build_objective(model, photo: np.ndarray, marks: Landmarks2D, start: InitialPose, opts: FitOptions,
                    rng: np.random.Generator) -> Objective:
    """The batched energy at ``start`` (sample points drawn on the surface visible there, photo
    blurred as the first stage wants); the one place an :class:`Objective` is made."""
    layout = parameter_layout(*_n_components(model, opts), start, opts)
    cavity = mouth_cavity(model) if opts.mouth_cavity else None
    if marks.points is None or opts.landmark_noise == "legacy":
        return Objective(model, photo, layout, start.camera, marks.points, n_points=opts.n_points,
                         shape_prior=opts.shape_prior, colour_prior=opts.colour_prior,
                         landmark_weight=opts.landmark_weight if marks.points is not None else 0.0,
                         landmark_weights=marks.weights, penalty=opts.penalty, blur_sigma=opts.blur[0], rng=rng,
                         cavity=cavity, sampling=opts.point_sampling)
    # MAP: the priors are w·|α|² with w = λ/2, so λ = 2w is the unit of every negative log-likelihood
    unit = 2.0 * opts.shape_prior
    prior = _focal_prior(opts, photo.shape[:2])
    objective = Objective(model, photo, layout, start.camera, marks.points, n_points=opts.n_points,
                          shape_prior=opts.shape_prior, colour_prior=opts.colour_prior, landmark_weight=unit,
                          landmark_weights=marks.weights, landmark_sigma=marks.sigma, landmark_nu=marks.nu,
                          landmark_shift_share=marks.shift_share,
                          focal_prior=None if prior is None else (*prior, unit), penalty=opts.penalty,
                          blur_sigma=opts.blur[0], rng=rng, cavity=cavity, sampling=opts.point_sampling)
    if start.vertex_ids is not None:
        objective.set_landmark_vertices(start.vertex_ids)
    return objective


def measure_photo_noise(objective: Objective, x_full: np.ndarray, blur: float, estimator: str = "score") -> dict:
    """The photo residual's noise at ``x_full`` on the photo blurred by ``blur`` px, and its λ.

    ``σ²``, the correlation length and ``N_eff`` come from :meth:`Objective.residual_noise`.
    ``estimator="score"`` (the default): ``λ = tr B / tr H``, the noise scale at which the colour
    term's score variance across blocks of the face equals its curvature along the shape
    coefficients (the information equality, :func:`engine.objective._information.score_noise`);
    the correlation-area value is kept beside it (``lambda_correlation``) and used where the face
    holds too few blocks. ``estimator="correlation"``: ``λ = 2σ² / (N_eff · c / 3)``: the colour term
    sums three channels per point as if independent, but a misfit of shading or albedo moves them
    together (residual correlations 0.7–0.97), so a point's evidence is that of
    ``c = (tr Σ)² / tr(Σ²)`` independent channels (the participation ratio of the residuals' 3 × 3
    covariance Σ; 1 when they move as one, 3 when independent), and the K points count as ``N_eff``.
    """
    before = objective.blur_sigma
    objective.set_blur(blur)
    try:
        stats = objective.residual_noise(x_full)
        _, _, res, valid = objective.energy_and_gradient(x_full, _residuals=True)
        r = res[:, valid]
        if r.shape[1] < 50 or not np.isfinite(stats["sigma2"]) or stats["sigma2"] <= 0:
            return {k: float(v) for k, v in stats.items()}
        cov = np.cov(r)
        channels = float(np.trace(cov) ** 2 / max(np.trace(cov @ cov), 1e-300))
        lam = 2.0 * stats["sigma2"] / (stats["n_eff"] * channels / 3.0)
        out = {**{k: float(v) for k, v in stats.items()}, "channels": channels, "lambda": lam,
               "estimator": estimator}
        if estimator == "score":
            from ..objective._information import score_noise

            score = score_noise(objective, x_full, stats["length_px"])
            out.update(lambda_correlation=lam, blocks=score["blocks"], block_px=score["block_px"])
            if score["lambda"] is not None:
                out["lambda"] = float(score["lambda"])
            else:
                out["estimator"] = "correlation"     # too few blocks to measure a score variance
        return out
    finally:
        objective.set_blur(before)


def photo_noise(objective: Objective, x_full: np.ndarray, opts: FitOptions, photo_only: bool = False) -> dict:
    """Step 4b: the photo term's weight from its own residuals at the start (MAP).

    Every other term is a negative log-likelihood or log-prior; dividing the total by the colour
    term's factor leaves ``E_I + λ (…)`` with ``λ`` the colour term's noise scale
    (:func:`measure_photo_noise`: by default from the information equality, the score variance of
    the colour term along the shape over its curvature; or ``2σ² / N_eff`` from the residuals'
    correlation area). A photo the model explains badly (a real photo's lighting and skin) thus
    counts for less, by its own measure. The noise is measured on the photo at the finest stage's
    blur. ``photo_noise="fixed"`` keeps ``λ = 2 · shape_prior``
    (the earlier constant).
    """
    unit = 2.0 * opts.shape_prior
    out = {"mode": opts.photo_noise, "lambda": unit}
    if opts.photo_noise == "fixed" or photo_only:
        return out
    out["blur"] = float(opts.blur[-1])
    out["likelihood"] = opts.photo_likelihood
    if opts.photo_likelihood == "blocks":      # the E-step at the start: the noise is the weighted residuals'
        out["robust"] = photo_weights_estep(objective, x_full, out)
    stats = measure_photo_noise(objective, x_full, out["blur"], opts.photo_noise_estimator)
    if "lambda" not in stats:
        return {**out, **stats}
    objective.rescale_priors(stats["lambda"] / unit)
    if opts.photo_noise == "start":
        return {**out, **stats}
    return {**out, **stats, "lambda_start": stats["lambda"], "updates": [], "requested": opts.photo_noise_estimator}


def photo_weights_estep(objective: Objective, x_full: np.ndarray, noise: dict) -> dict | None:
    """The robust photo likelihood's E-step at ``x_full`` on the objective's current points (the
    point weights; :mod:`engine.fitting._robust`), or None for the Gaussian likelihood."""
    from ._robust import block_photo_weights, robust_photo_weights

    likelihood = noise.get("likelihood")
    if likelihood == "blocks":
        return block_photo_weights(objective, x_full)
    if likelihood == "student":
        return robust_photo_weights(objective, x_full)
    return None


def update_photo_noise(objective: Objective, x_full: np.ndarray, noise: dict, after: str | None = None) -> None:
    """Re-measure the photo noise at the current best fit and rescale the priors to it (EM).

    The start's residuals hold the initial estimate's misfit (mean colour, landmark-only shape)
    besides the photo's noise, so its ``σ²`` and correlation area overstate the noise at the
    optimum; the noise is a parameter of the posterior, re-estimated at the current fit before
    every stage (the M-step of EM for a variance). With a robust photo likelihood the points'
    weights are its E-step at the same fit, on the stage's new points (:mod:`engine.fitting._robust`:
    the block M-estimator's or the Student-t's), and the noise is the weighted residuals'; a noise
    measured at the start only keeps its value, but the weights are still found. ``noise`` is
    updated in place; ``after`` names the step the update follows in the report (default: a stage's
    refresh).
    """
    robust = photo_weights_estep(objective, x_full, noise)   # the robust likelihood's E-step on these points
    if "lambda_start" not in noise:          # fixed noise, measured at the start only, or a photo-only fit
        if robust is not None:
            noise["robust"] = robust
        return
    stats = measure_photo_noise(objective, x_full, noise.get("blur", 0.0), noise.get("requested", "correlation"))
    if robust is not None:
        stats["robust"] = robust
    if "lambda" not in stats:
        return
    if after is not None:
        stats["after"] = after
    objective.rescale_priors(stats["lambda"] / noise["lambda"])
    noise["updates"].append(stats)
    noise.update(stats)


def initial_colour(objective: Objective, x_full: np.ndarray, rounds: int) -> np.ndarray:
    """Step 4c: the colour coefficients' MAP at the start, alternated with the light
    (:func:`engine.pose._colour.initial_colour`)."""
    from ..pose._colour import initial_colour as colour_map_start

    return colour_map_start(objective, x_full, rounds)


def initial_light(objective: Objective, x_full: np.ndarray) -> np.ndarray:
    """Step 4: least-squares light at the start pose (:func:`engine.pose._light.initial_light`)."""
    from ..pose._light import initial_light as least_squares_light

    return least_squares_light(objective, x_full)


# --------------------------------------------------------------------------- step 5: the stages
def stage_refresh(model, marks: Landmarks2D, noise: dict | None = None):
    """The hook run before every stage: blur and sample points (:func:`refresh_stage`), the photo
    noise re-measured at the current best (:func:`update_photo_noise`, from the second stage on),
    and for 2D-convention landmarks the jaw's contour vertices re-found at the current best pose."""
    from ._stages import refresh_stage

    def common(objective: Objective, stage, x_full: np.ndarray) -> None:
        refresh_stage(objective, stage, x_full)
        if noise is None:
            return
        if stage.index > 0:
            update_photo_noise(objective, x_full, noise)
        elif noise.get("likelihood") == "blocks":   # the first stage's new points (weights 1) get theirs too
            noise["robust"] = photo_weights_estep(objective, x_full, noise)

    if marks.points is None or marks.convention != "2d" or marks.sigma is None:
        return common
    from ..pose._contour import ContourRows

    rows = ContourRows.from_model(model)

    def refresh(objective: Objective, stage, x_full: np.ndarray) -> None:
        common(objective, stage, x_full)
        ns = objective.ns
        cand = model.shape_mean[rows.vertices].astype(np.float64) + np.tensordot(
            x_full[:ns], objective._shape_basis[:, rows.vertices], 1)
        ids = objective.lm_ids.copy()
        ids[:17] = rows.select_from(cand, objective.camera_for(x_full))
        objective.set_landmark_vertices(ids)
    return refresh


# --------------------------------------------------------------------------- step 6: the result
def light_from(x: np.ndarray, r0: int) -> Light:
    """The :class:`Light` of full parameter vector ``x`` (ρ starts at ``r0``)."""
    rho = x[r0:]
    g = lambda name, n=1: rho[RHO[name]:RHO[name] + n]  # noqa: E731
    return Light(direction=light_direction(rho[RHO["light_azimuth"]], rho[RHO["light_elevation"]]),
                 ambient=g("ambient_r", 3), diffuse=g("diffuse_r", 3), specular=float(rho[RHO["specular"]]),
                 shininess=float(rho[RHO["shininess"]]), gain=g("gain_r", 3), offset=g("offset_r", 3),
                 contrast=float(rho[RHO["contrast"]]))


def make_result(method: str, model, objective: Objective, marks: Landmarks2D, outcome: StagesOutcome,
                opts: FitOptions, timer: "_StepTimer", start: InitialPose | None = None,
                noise: dict | None = None, output_model=None) -> FitResult:
    """The :class:`FitResult`; its energy is on the finest stage's photo, whichever stage a time
    limit ended in."""
    layout, lm = objective.layout, marks.points
    ns, nc, r0 = layout.n_shape, layout.n_colour, layout.rho0
    x = layout.to_full(outcome.x_free)
    if objective.blur_sigma != opts.blur[-1]:
        objective.set_blur(opts.blur[-1])
        objective.resample(x)
    final_e = float(objective.energy_full(x[None])[0])
    beta = x[ns:ns + nc].copy()
    if hasattr(model, "split"):                      # identity + expression fitted together
        alpha, expression = model.split(x[:ns])
    else:
        alpha, expression = x[:ns].copy(), np.zeros(0)
    model = output_model if output_model is not None else model
    cam = objective.camera_for(x)
    vertices = model.shape(alpha, expression if len(expression) else None).astype(np.float64)
    colours = np.clip(model.colour(beta), 0, 1).astype(np.float64)
    fitted = cam.project(vertices[objective.lm_ids])
    residuals = np.linalg.norm(fitted - lm, axis=1) if lm is not None else np.full(len(fitted), np.nan)
    last = outcome.results[-1] if outcome.results else OptimizeResult(
        x=outcome.x_free, fun=final_e, nit=0, nfev=0, status=0, message="no optimisation", success=True)
    timings = timer.finish()
    return FitResult(
        method=method, alpha=alpha, beta=beta, camera=cam, light=light_from(x, r0),
        vertices=vertices, colours=colours, energy=final_e, energy_history=outcome.energy_history(),
        history=outcome.history(), evaluations=int(objective.nfev), seconds=timings["total"], timings=timings,
        landmarks2d_input=lm, landmarks2d_fitted=fitted, landmark_residuals_px=residuals,
        options=opts.to_dict(), stopped=outcome.stopped, optimizer_result=last,
        parameters={name: float(x[r0 + i]) for name, i in RHO.items()}, landmarks_source=marks.source,
        landmark_convention=marks.convention, landmark_vertices=objective.lm_ids.copy(),
        focal_source=start.focal_source if start is not None else None, noise=noise or {},
        expression=expression, expression_names=tuple(getattr(model, "expression_names", ())[:len(expression)]))


# --------------------------------------------------------------------------- plumbing
class _RandomStreams:
    """Independent streams spawned from the fit's rng: the optimiser's, and one per Objective built
    (point sampling) -- the pose search's first when there is one (the order keeps seeded fits
    reproducible across versions)."""

    def __init__(self, rng) -> None:
        self._root = np.random.default_rng(rng)
        first_points, self.optimiser, second_points = self._root.spawn(3)
        self._points = [first_points, second_points]

    def points(self) -> np.random.Generator:
        return self._points.pop(0) if self._points else self._root.spawn(1)[0]


class _StepTimer:
    """Wall time per pipeline step (``with timer("pose"): ...``), plus the totals."""

    def __init__(self) -> None:
        self.start = time.perf_counter()
        self._cpu_start = time.process_time()
        self.timings: dict[str, float] = {}

    @contextmanager
    def __call__(self, step: str):
        t = time.perf_counter()
        try:
            yield
        finally:
            self.timings[step] = self.timings.get(step, 0.0) + time.perf_counter() - t

    def finish(self) -> dict[str, float]:
        out = dict(self.timings)
        out["total"] = time.perf_counter() - self.start
        out["cpu_total"] = time.process_time() - self._cpu_start   # ≈ wall time on an idle core (1 thread)
        return out


def _check_image(image) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] not in (3, 4) or img.shape[0] < 16 or img.shape[1] < 16:
        raise FitError(f"image must be an (H, W, 3) RGB array of at least 16x16 pixels, got shape {img.shape}")
    if img.dtype != np.uint8:
        raise FitError(f"image must be uint8 RGB (use engine.io.load_image), got dtype {img.dtype}")
    return img[..., :3]


class _thread_limits:
    """Limit BLAS (threadpoolctl) and numba threads for the duration of a fit."""

    def __init__(self, n: int) -> None:
        self.n = int(n)

    def __enter__(self):
        self._blas = None
        self._numba = None
        try:
            from threadpoolctl import threadpool_limits
            self._blas = threadpool_limits(limits=self.n)
        except Exception:  # pragma: no cover - threadpoolctl missing
            pass
        try:
            import numba
            self._numba = numba.get_num_threads()
            numba.set_num_threads(max(1, min(self.n, numba.config.NUMBA_NUM_THREADS)))
        except Exception:  # pragma: no cover - numba missing
            pass
        return self

    def __exit__(self, *exc):
        if self._blas is not None:
            self._blas.restore_original_limits()
        if self._numba is not None:
            import numba
            numba.set_num_threads(self._numba)
        return False

"""The fit behind :func:`engine.fit`: one photo or several, one pipeline (one photo is the list of one).

::

    photos ─► find_landmarks (each: given, detected or none)            _landmarks
           ─► initial_pose (each: the landmarks' MAP pose, focal, shape) _start
           ─► fit_landmarks_jointly (several: one identity from all)     engine.pose
           ─► build_objective + initial_light + photo_noise (each)       _start, _noise
           ─► MultiPhotoObjective (shared α, β; ρ, e per photo)          engine.objective
           ─► photos of one moment: compared with each other             _one_moment
           ─► initial_colour (the shared colour's MAP, the noise again)  engine.pose
           ─► run_stages (GA | SGD, coarse to fine)                      _stages
           ─► identity_check (several: a photo of somebody else?)        _identity_check
           ─► FitResult: the shared face, one PhotoFit per photo         _result

Photos beyond ``FitOptions.max_pixels`` in all are fitted at one smaller scale, the result given in
each photo's own pixels (:mod:`engine.fitting._resolution`).
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import replace
from typing import Callable

import numpy as np
from scipy.optimize import OptimizeResult

from ..objective import RHO, MultiLayout, MultiPhotoObjective, light_direction
from ..pose import ContourRows, PhotoLandmarks, fit_landmarks_jointly, initial_colour, initial_light
from ..render import Light
from ._expression import fit_view
from ._identity_check import (check_scales, fit_own_parameters, identity_check, identity_decisions, identity_parts,
                              identity_record, identity_warning)
from ._landmarks import Landmarks2D, faces_warning, find_landmarks, landmark_entries
from ._noise import PhotoNoise, photo_noise, update_photo_noise
from ._one_moment import add_consistency, apply_shared_albedo, measure_consistency
from ._options import METHODS, FitError, FitOptions
from ._resolution import downscale, in_photo_pixels, to_work, working_scales
from ._robust import block_photo_weights
from ._result import FitProgress, FitResult, PhotoFit
from ._stages import StagesOutcome, plan_stages, refresh_stage, run_stages
from ._start import PRIOR_WEIGHT, InitialPose, build_objective, initial_pose, model_resolution
from .._threads import thread_limits

__all__ = ["fit"]


# --------------------------------------------------------------------------- the public entry point
def fit(photos, model, *, method: str = "ga", landmarks="detect", options: FitOptions | dict | None = None,
        rng=None, callback: Callable[[FitProgress], bool | None] | None = None,
        names: list[str] | None = None) -> FitResult:
    """Fit the morphable model to one photo, or to several photos of one person.

    Parameters
    ----------
    photos : (H, W, 3) uint8, or a list of them
        RGB photo(s); several photos are one person (one identity and colour, a pose, light and
        expression per photo). ``fit(photo)`` and ``fit([photo])`` are the same fit.
    model : MorphableModel
    method : {"ga", "sgd"}
        The paper's improved GA or Blanz & Vetter's stochastic gradient descent.
    landmarks : "detect", None, a (68, 2) array, or a list with one entry per photo
        Given 0-based iBUG landmarks; ``"detect"`` runs :func:`engine.landmarks.detect_landmarks`;
        None is the paper's photo-only setting (no landmark term, default frontal start).
    options : FitOptions, dict or None
    rng : None, int or numpy.random.Generator
        Randomness (defaults to ``options.seed``); the fit is deterministic given it.
    callback : callable, optional
        ``callback(FitProgress)``; returning True stops the fit (``FitResult.stopped``).
    names : list of str, optional
        How warnings and errors name the photos (default "photo 1", "photo 2", …).

    Returns
    -------
    FitResult
        Its ``warnings`` name first every photo where the detector found several faces (the largest is
        fitted; ``PhotoFit.faces`` has their boxes), then a photo that may show somebody else.

    Raises
    ------
    FitError
        Input the fit cannot use (photos, landmarks, method); checked before any work is done.
    ValueError
        Bad options (:meth:`FitOptions.from_dict`).
    """
    opts = FitOptions.from_dict(options) if not isinstance(options, FitOptions) else options
    opts.validate()
    if method not in METHODS:
        raise FitError(f"method must be one of {METHODS}, got {method!r}")
    images = list(photos) if isinstance(photos, (list, tuple)) else [photos]
    if not images:
        raise FitError("no photo to fit")
    if names is not None and len(names) != len(images):
        raise FitError(f"{len(names)} names for {len(images)} photos")
    names = list(names) if names is not None else [f"photo {p + 1}" for p in range(len(images))]
    checked = []
    for name, img in zip(names, images):
        try:
            checked.append(_check_image(img))
        except FitError as exc:
            raise FitError(f"{name}: {exc}") from None
    entries = landmark_entries(landmarks, len(checked))
    with thread_limits(opts.threads):
        scales = working_scales([ph.shape for ph in checked], opts.max_pixels)
        work = [downscale(ph, s) for ph, s in zip(checked, scales)]
        entries = [m if s == 1.0 or m is None or isinstance(m, str) else to_work(m, s)
                   for m, s in zip(entries, scales)]
        result = _run(work, model, method, entries, opts, rng, callback, names, _StepTimer())
        result = in_photo_pixels(result, scales, [ph.shape for ph in checked])
    # after in_photo_pixels: the warnings give the boxes in the photos' own pixels
    several = [w for v in result.views if (w := faces_warning(v.index, v.name, v.faces)) is not None]
    return replace(result, warnings=several + list(result.warnings)) if several else result


# --------------------------------------------------------------------------- the steps
def _run(photos, model, method, entries, opts, rng, callback, names, timer, found=None) -> FitResult:
    """The fit of ``photos``, step by step (each timed; the timings do not overlap); ``found``: their
    landmark step's output, when already done (the re-run without a photo of somebody else)."""
    n = len(photos)
    view = fit_view(model, opts.n_shape, opts.expressions)     # identity (+ expression), as the fit sees it
    root = np.random.default_rng(opts.seed if rng is None else rng)
    optimiser_rng, *photo_rngs = root.spawn(1 + n)
    with timer("landmarks"):
        marks = found if found is not None else [find_landmarks(m, ph, opts, name)
                                                 for m, ph, name in zip(entries, photos, names)]
    with timer("pose"):
        starts = []
        for photo, m, r, name in zip(photos, marks, photo_rngs, names):
            try:
                starts.append(initial_pose(photo, view, m, opts, r))
            except ValueError as exc:
                raise FitError(f"{name}: {exc}") from None
        same_moment = bool(opts.same_moment and n > 1)
        if n > 1:
            starts = joint_start(view, marks, starts, same_moment)
    photo_opts = [model_resolution(view, s, opts) for s in starts]   # each photo at the model's resolution in it
    with timer("objective"):
        objectives = [build_objective(view, ph, m, s, o, r.spawn(1)[0])
                      for ph, m, s, o, r in zip(photos, marks, starts, photo_opts, photo_rngs)]
    with timer("light"):
        for obj in objectives:
            obj.layout.x_init = obj.layout.clip(initial_light(obj, obj.layout.x_init))
        layout = MultiLayout.from_layouts([o.layout for o in objectives], view.n_identity,
                                          shared_expression=same_moment)
    with timer("noise"):
        noises = [photo_noise(obj, obj.layout.x_init, 2.0 * PRIOR_WEIGHT, o.blur[-1], m.points is None)
                  for obj, m, o in zip(objectives, marks, photo_opts)]
        multi = MultiPhotoObjective(objectives, layout)
        multi.set_noise([nz.lam for nz in noises])
        if same_moment:                                  # one moment: one surface, one light
            add_consistency(multi, layout.x_init, noises, photo_rngs)
            apply_shared_albedo(multi, layout.x_init, noises)
    if not same_moment:
        # the photos' comparison carries the shape where the colour model fails, and a solved colour's
        # sharper colour term would outweigh it: photos of one moment start from the mean colour
        with timer("colour"):
            layout.x_init = initial_colour(multi, layout.x_init)
            for p, obj in enumerate(objectives):
                update_photo_noise(obj, layout.photo_vector(layout.x_init, p), noises[p], after="initial colour")
            multi.set_noise([nz.lam for nz in noises])
    with timer("optimise"):
        with_marks = any(m.points is not None for m in marks)
        ga_settings = opts.ga_settings(with_marks)
        stages = plan_stages(method, opts, opts.total_units(method, with_marks), ga_settings)
        outcome = run_stages(method, multi, stages, opts, ga_settings, optimiser_rng, callback=callback,
                             fit_start=timer.start, refresh=stage_refresh(view, marks, noises, photo_opts))
    check, decisions = None, None
    if n > 1 and opts.identity_check:
        with timer("identity check"):
            check = identity_check(multi, layout.to_full(outcome.x_free), list(range(n)), opts,
                                   colour_scales=check_scales(noises))
            decisions, odd = identity_decisions(check)
        if odd is not None:
            # the fit again without the odd photo (the same seed: the fit the photos would get without it),
            # so that its photo and landmarks do not pull α, β; then its own pose for that identity
            keep = [p for p in range(n) if p != odd]
            for p in keep:          # the re-run builds its own: drop these (a 12 MP photo's planes are 150 MB)
                multi.objectives[p] = None
            inner = _run([photos[p] for p in keep], model, method, [entries[p] for p in keep], opts, rng,
                         callback, [names[p] for p in keep], timer, found=[marks[p] for p in keep])
            return _with_left_out(inner, keep, odd, method, model, multi, marks, starts, noises, photo_opts, opts, timer,
                                  names, check, decisions, optimiser_rng.spawn(1)[0])
    return make_result(method, model, multi, marks, starts, outcome, photo_opts, opts, timer, names, noises, check,
                       decisions)


def joint_start(view, marks: list[Landmarks2D], starts: list[InitialPose], same_moment: bool) -> list[InitialPose]:
    """Several photos: one identity from every photo's landmarks (each photo's expression its own, or
    one for photos of one moment), from the mean of the photos' own landmark shapes."""
    with_marks = [p for p, m in enumerate(marks) if m.points is not None]
    if not with_marks:
        return starts
    k = view.n_identity
    own = [starts[p].alpha[:k] for p in with_marks if np.all(np.isfinite(starts[p].alpha[:k]))]
    contour = ContourRows.from_model(view) if any(marks[p].convention == "2d" for p in with_marks) else None
    photos = [PhotoLandmarks(marks[p].points, marks[p].sigma, marks[p].nu or 0.0, starts[p].camera,
                             starts[p].vertex_ids if starts[p].vertex_ids is not None else view.landmarks,
                             marks[p].convention == "2d") for p in with_marks]
    found = fit_landmarks_jointly(view, photos, k, view.n_expression_fitted,
                                  start=np.mean(own, 0) if own else None, shared_expression=same_moment,
                                  contour=contour)
    out = list(starts)
    for p, (camera, block, ids) in zip(with_marks, found):
        out[p] = replace(starts[p], camera=camera, alpha=block,
                         vertex_ids=ids if starts[p].vertex_ids is not None else None)
    for p, s in enumerate(starts):          # a photo without landmarks takes the shared identity
        if p not in with_marks:
            alpha = np.zeros_like(s.alpha)
            alpha[:k] = found[0][1][:k]
            out[p] = replace(s, alpha=alpha)
    return out


def stage_refresh(view, marks: list[Landmarks2D], noises: list[PhotoNoise], photo_opts: list[FitOptions]):
    """The hook run before every stage, per photo: its blur at the model's resolution and sample points
    on its visible surface (:func:`refresh_stage`), its noise re-measured at the current best from the
    second stage on (the first stage's new points get their robust weights), its jaw contour re-found
    for 2D-convention landmarks; then the photos' weights for their new noise, and for photos of one
    moment their comparison's points and noise."""
    contour = ContourRows.from_model(view) if any(m.convention == "2d" for m in marks) else None

    def refresh(multi: MultiPhotoObjective, stage, x_full: np.ndarray) -> None:
        for p, obj in enumerate(multi.objectives):
            xp = multi.layout.photo_vector(x_full, p)
            refresh_stage(obj, replace(stage, blur=photo_opts[p].blur[stage.index]), xp)
            _drop_other_blurs(obj)
            if stage.index > 0:
                update_photo_noise(obj, xp, noises[p])
            elif noises[p].robust is not None:
                noises[p].robust = block_photo_weights(obj, xp)   # the first stage's new points
            if contour is not None and marks[p].convention == "2d":
                cand = view.shape_mean[contour.vertices].astype(np.float64) + np.tensordot(
                    xp[:obj.ns], obj._shape_basis[:, contour.vertices], 1)
                ids = obj.lm_ids.copy()
                ids[:17] = contour.select_from(cand, obj.camera_for(xp))
                obj.set_landmark_vertices(ids)
        multi.set_noise([nz.lam for nz in noises])
        if multi.consistency:        # their points among the stage's new ones, their noise at the current best
            multi.resample_consistency(x_full)
            apply_shared_albedo(multi, x_full, noises)
            measure_consistency(multi, x_full, noises)
    return refresh


def _drop_other_blurs(obj) -> None:
    """Forget a photo's blurred copies but the current stage's: the stages run coarse to fine and never
    go back, and each copy is a float32 photo (24 MB per 2 MP)."""
    cache = getattr(obj, "_blurred", None)
    if isinstance(cache, dict):
        for sigma in [s for s in cache if s != obj.blur_sigma]:
            del cache[sigma]


# --------------------------------------------------------------------------- the result
def light_from(x: np.ndarray, r0: int) -> Light:
    """The :class:`Light` of a photo's vector ``x`` (ρ starts at ``r0``)."""
    rho = x[r0:]
    g = lambda name, n=1: rho[RHO[name]:RHO[name] + n]  # noqa: E731
    return Light(direction=light_direction(rho[RHO["light_azimuth"]], rho[RHO["light_elevation"]]),
                 ambient=g("ambient_r", 3), diffuse=g("diffuse_r", 3), specular=float(rho[RHO["specular"]]),
                 shininess=float(rho[RHO["shininess"]]), gain=g("gain_r", 3), offset=g("offset_r", 3),
                 contrast=float(rho[RHO["contrast"]]))


def photo_fit(model, multi: MultiPhotoObjective, x: np.ndarray, p: int, marks: Landmarks2D, start: InitialPose,
              noise: PhotoNoise, opts: FitOptions, name: str) -> PhotoFit:
    """Photo ``p``'s view of the fit at the combined vector ``x``; its energy on its finest stage's photo."""
    obj = multi.objectives[p]
    view = obj.model
    xp = multi.layout.photo_vector(x, p)
    if obj.blur_sigma != opts.blur[-1]:              # a time limit may have ended in an earlier stage
        obj.set_blur(opts.blur[-1])
        obj.resample(xp)
    energy, terms = obj.energy_full(xp[None], parts=True)
    ns, nc, r0 = obj.layout.n_shape, obj.layout.n_colour, obj.layout.rho0
    alpha, expression = view.split(xp[:ns])
    cam = obj.camera_for(xp)
    vertices = model.shape(alpha, expression if len(expression) else None).astype(np.float64)
    colours = np.clip(model.colour(xp[ns:ns + nc]), 0, 1).astype(np.float64)
    fitted = cam.project(vertices[obj.lm_ids])
    lm = marks.points
    residuals = np.linalg.norm(fitted - lm, axis=1) if lm is not None else np.full(len(fitted), np.nan)
    parts = {"colour": float(terms["colour"][0]), "landmarks": float(terms["landmarks"][0]),
             "visible_fraction": float(np.asarray(terms["visible_fraction"])[0]),
             "photo_weight": float(multi.photo_weights[p])}
    return PhotoFit(index=p, name=name, camera=cam, light=light_from(xp, r0), vertices=vertices,
                    expression=expression, parameters={k: float(xp[r0 + i]) for k, i in RHO.items()},
                    landmarks2d_input=lm, landmarks2d_fitted=fitted, landmark_residuals_px=residuals,
                    landmarks_source=marks.source, landmark_convention=marks.convention,
                    landmark_vertices=obj.lm_ids.copy(), focal_source=start.focal_source, noise=noise.to_dict(),
                    energy=float(energy[0]), energy_parts=parts, colours=colours, faces=marks.faces)


def make_result(method, model, multi: MultiPhotoObjective, marks, starts, outcome: StagesOutcome, photo_opts,
                opts: FitOptions, timer: "_StepTimer", names, noises, check: dict | None,
                decisions: list[str] | None) -> FitResult:
    """The :class:`FitResult` at the optimiser's best: the shared face, one :class:`PhotoFit` per photo
    (each at its own finest stage, ``photo_opts``), with the identity check's ``decisions`` on them."""
    layout = multi.layout
    x = layout.to_full(outcome.x_free)
    views = [photo_fit(model, multi, x, p, marks[p], starts[p], noises[p], photo_opts[p], names[p])
             for p in range(layout.n_photos)]
    if check is not None:       # each photo's excess (nats per shared coefficient) and decision for the report
        views = [replace(v, score=float(d), energy_parts={**v.energy_parts, **identity_parts(check, i)},
                         identity=identity_record(check, i, decisions[i], names))
                 for i, (v, d) in enumerate(zip(views, check["per_coefficient"]))]
    consistency = {}
    if multi.consistency:        # photos of one moment compared with each other: at the fit
        consistency["consistency"] = [
            {**rep, "energy_at_fit": float(term.energy_full(layout.photo_vector(x, a)[None],
                                                             layout.photo_vector(x, b)[None])[0])}
            for rep, (term, (a, b), _) in zip(multi.consistency_report, multi.consistency)]
        if multi.shared_albedo_report is not None:
            consistency["shared_albedo"] = multi.shared_albedo_report
    final_e = float(multi.energy_full(x[None])[0])
    last = outcome.results[-1] if outcome.results else OptimizeResult(
        x=outcome.x_free, fun=final_e, nit=0, nfev=0, status=0, message="no optimisation", success=True)
    ns, nc = layout.n_shape, layout.n_colour
    timings = timer.finish()
    return FitResult(method=method, alpha=x[:layout.n_identity].copy(), beta=x[ns:ns + nc].copy(),
                     colours=views[0].colours, energy=final_e, energy_history=outcome.energy_history(),
                     history=outcome.history(), evaluations=int(multi.nfev), seconds=timings["total"],
                     timings=timings, options=opts.to_dict(), stopped=outcome.stopped, optimizer_result=last,
                     views=views, expression_names=tuple(getattr(model, "expression_names", ())
                                                         [:len(views[0].expression)]),
                     consistency=consistency, warnings=identity_warnings(views))


def _with_left_out(inner: FitResult, keep: list[int], odd: int, method, model, multi, marks, starts, noises,
                   photo_opts, opts, timer, names, check: dict, decisions: list[str], rng) -> FitResult:
    """The fit of the photos ``keep`` (``inner``) with photo ``odd`` added back: its camera, light and
    expression fitted for the shared identity and colour, which it no longer moves; the photos in their
    order, each with the figures and decision of the last check that looked at it (``check`` and its
    ``decisions``, or the re-run's own on three or more photos); the warnings of those decisions."""
    layout = multi.layout
    head = layout.n_shape + layout.n_colour
    x = layout.x_init.copy()
    x[:layout.n_identity], x[layout.n_shape:head] = inner.alpha, inner.beta
    view = multi.objectives[odd].model
    if layout.shared_expression:     # photos of one moment: the others' expression is this photo's too
        x[layout.n_identity:layout.n_shape] = view.fitted_expression(inner.views[0].expression)
    xp, _ = fit_own_parameters(multi, [odd], x, opts, rng, shared=x[:head])
    _, index = multi.subset([odd])
    x[index] = xp
    left = photo_fit(model, multi, x, odd, marks[odd], starts[odd], noises[odd], photo_opts[odd], names[odd])
    views = list(inner.views)
    views.insert(odd, left)
    where = {p: i for i, p in enumerate(check["photos"])}

    def account(p: int, v: PhotoFit) -> PhotoFit:
        if p != odd and v.identity["decision"] != "not_checked":     # the re-run checked it again
            return replace(v, index=p, name=names[p])
        i = where[p]
        return replace(v, index=p, name=names[p], score=float(check["per_coefficient"][i]), outlier=p == odd,
                       energy_parts={**v.energy_parts, **identity_parts(check, i)},
                       identity=identity_record(check, i, decisions[i], names))

    views = [account(p, v) for p, v in enumerate(views)]
    timings = timer.finish()
    return replace(inner, views=views, warnings=identity_warnings(views),
                   evaluations=int(inner.evaluations + multi.nfev), seconds=timings["total"], timings=timings)


def identity_warnings(views: list[PhotoFit]) -> list[str]:
    """The identity check's warnings (:func:`identity_warning`): the photos left out first, then the
    doubtful ones, each in the photos' order."""
    ordered = sorted(views, key=lambda v: v.identity["decision"] != "left_out")
    return [w for v in ordered if (w := identity_warning(v.name, v.identity)) is not None]


# --------------------------------------------------------------------------- plumbing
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

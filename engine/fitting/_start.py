"""Steps 2–3 of a fit, per photo: the initial pose (and landmark shape), and the photo's energy term.

With landmarks the start is the MAP estimate of pose, focal and shape under the landmarks' measured
noise (:func:`engine.pose._landmark_fit.fit_landmarks`); photo only, a batched grid search from a
frontal default camera (:func:`engine.pose._search.search_pose`). The photo's :class:`Objective` is
then built at that start, compared with the photo at the model's resolution in it.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..objective import Objective, ParameterLayout
from ..pose import ContourRows, default_camera, fit_landmarks, focal_prior, search_pose
from ..render import Camera, mouth_cavity
from ._landmarks import Landmarks2D
from ._options import FitOptions

__all__ = ["InitialPose", "initial_pose", "build_objective", "model_resolution", "PRIOR_WEIGHT"]

#: ``w`` of the N(0, 1) priors, ``w·|α|²``: the energy's unit is ``λ = 2w`` until the photo's own noise
#: is measured (a photo-only fit keeps it: without landmarks there is no start to measure it at).
PRIOR_WEIGHT = 5e-5

#: Colour cost of a sample point the model does not show (summed-channel squared error; about the
#: expected residual of a point the model explains badly, so hiding the face does not pay).
PENALTY = 0.3

#: Pose box around a landmark start (rad, mm in x/y, mm in depth): a few times the start's error.
POSE_BOX = (0.15, 10.0, 40.0)
#: Photo only: the box of the grid search around the default camera, and the fit's around what it found.
SEARCH_BOX = (0.4, 40.0, 200.0)
FOUND_BOX = (0.25, 20.0, 80.0)


@dataclass
class InitialPose:
    """Where the optimiser starts for one photo: the camera, the shape, and the pose box around them.

    Attributes
    ----------
    camera : Camera
        The start pose (the objective's ρ pose entries are offsets from it).
    alpha : (n_shape,) ndarray
        Start shape block, identity then expression (σ units).
    box : (3,) tuple of float
        Half-widths of the pose box around ``camera``: rad, mm (x, y), mm (z).
    vertex_ids : (68,) int ndarray or None
        The model vertex of each landmark (the jaw's on the contour for 2D landmarks); None: the
        model's own landmark vertices.
    focal_source : str
        ``"given"``/``"exif:…"`` (known), ``"prior"`` (estimated under the focal prior) or
        ``"default"`` (photo only).
    """

    camera: Camera
    alpha: np.ndarray
    box: tuple = POSE_BOX
    vertex_ids: np.ndarray | None = None
    focal_source: str = "prior"


def _focal_prior(opts: FitOptions, size):
    """``(μ, s)`` of the log-focal prior, or None when the focal is known."""
    return None if opts.focal is not None else focal_prior(size, opts.focal_prior_mm, opts.focal_prior_sd)


def initial_pose(photo: np.ndarray, model, marks: Landmarks2D, opts: FitOptions,
                 rng: np.random.Generator) -> InitialPose:
    """The start pose and shape of one photo: the landmarks' MAP estimate, or (photo only) the face
    found by a batched grid search from a frontal default camera."""
    size = photo.shape[:2]
    if marks.points is not None:
        contour = ContourRows.from_model(model) if marks.convention == "2d" else None
        est = fit_landmarks(marks.points, model, size, sigma_px=marks.sigma, nu=marks.nu, contour=contour,
                            focal=opts.focal, prior=_focal_prior(opts, size), n_shape=model.n_shape)
        source = (opts.focal_source or "given") if opts.focal is not None else "prior"
        return InitialPose(est.camera, est.alpha, POSE_BOX, est.vertex_ids, source)
    wide = InitialPose(default_camera(model, size), np.zeros(model.n_shape), SEARCH_BOX, focal_source="default")
    search = build_objective(model, photo, marks, wide, opts, rng.spawn(1)[0])
    found = search_pose(search, max(opts.blur[0], 4.0))
    # the fit's pose box is centred on the face the search found
    return replace(wide, camera=search.camera_for(found), box=FOUND_BOX)


def parameter_layout(model, start: InitialPose, opts: FitOptions) -> ParameterLayout:
    """Names, start values, bounds and the free mask of one photo's vector ``[α, e, β, ρ]``."""
    nc = model.n_colour if opts.n_colour is None else min(opts.n_colour, model.n_colour)
    layout = ParameterLayout(model.n_shape, nc)
    layout.x_init[:model.n_shape] = start.alpha[:model.n_shape]
    rot, trans, depth = start.box
    for name in ("rot_x", "rot_y", "rot_z"):
        layout.set(name, 0.0, lower=-rot, upper=rot)
    for name in ("trans_x", "trans_y"):
        layout.set(name, 0.0, lower=-trans, upper=trans)
    layout.set("trans_z", 0.0, lower=-depth, upper=depth)
    if opts.focal is not None:
        layout.fix(["log_focal"])
    return layout


def model_resolution(model, start: InitialPose, opts: FitOptions) -> FitOptions:
    """The options with every stage's blur widened to the model's resolution in this photo.

    The model's colour is a per-vertex signal, so its image holds no detail finer than the projected
    vertex spacing ``h`` (px); the photo is compared at that resolution, not at its own (skin pores,
    hair and sensor noise of a large photo would steer the fit). The anti-aliasing filter for a
    ``h``-fold downscale is a Gaussian of σ = (h − 1)/2 (the rule of ``skimage.transform.rescale``),
    combined with each stage's own blur in quadrature.
    """
    v = start.camera.project(model.shape_mean.astype(np.float64))
    t = np.asarray(model.triangles)
    edges = np.concatenate([np.linalg.norm(v[t[:, i]] - v[t[:, (i + 1) % 3]], axis=1) for i in range(3)])
    h = float(np.median(edges[np.isfinite(edges)])) if len(edges) else 1.0
    sigma = max(h - 1.0, 0.0) / 2.0
    return replace(opts, blur=tuple(float(np.hypot(b, sigma)) for b in opts.blur))


def build_objective(model, photo: np.ndarray, marks: Landmarks2D, start: InitialPose, opts: FitOptions,
                    rng: np.random.Generator) -> Objective:
    """One photo's batched energy at ``start`` (sample points on the surface visible there, the photo
    blurred as the first stage wants); the one place an :class:`Objective` is made.

    The priors are ``w·|α|²`` with ``w`` = :data:`PRIOR_WEIGHT`, so ``λ = 2w`` is the unit of every
    negative log-likelihood term (landmarks, focal prior) until the photo noise rescales them.
    """
    layout = parameter_layout(model, start, opts)
    unit = 2.0 * PRIOR_WEIGHT
    prior = _focal_prior(opts, photo.shape[:2]) if marks.points is not None else None
    objective = Objective(model, photo, layout, start.camera, marks.points, n_points=opts.n_points,
                          shape_prior=PRIOR_WEIGHT, colour_prior=PRIOR_WEIGHT,
                          landmark_weight=unit if marks.points is not None else 0.0,
                          landmark_sigma=marks.sigma, landmark_nu=marks.nu,
                          focal_prior=None if prior is None else (*prior, unit), penalty=PENALTY,
                          blur_sigma=opts.blur[0], rng=rng, cavity=mouth_cavity(model))
    if start.vertex_ids is not None:
        objective.set_landmark_vertices(start.vertex_ids)
    return objective

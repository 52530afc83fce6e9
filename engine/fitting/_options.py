"""The options of :func:`engine.fit`: :class:`FitOptions`, the GA defaults and :class:`FitError`."""

from __future__ import annotations

import dataclasses
import inspect
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["FitOptions", "FitError", "METHODS", "GA_DEFAULTS", "GA_DEFAULTS_PHOTO_ONLY", "GA_GENERATIONS",
           "SGD_DEFAULTS"]

#: The optimisers :func:`engine.fit` can run (its stage runners, ``engine.fitting._stages``).
METHODS = ("ga", "sgd")

#: GA settings of a fit with landmarks unless ``FitOptions.ga`` overrides them: the paper's operators
#: plus a batched ES step on the elite, coarse stage on 500 points; why and the measurements:
#: docs/fitting.md (``python -m engine.bench.fit --methods ga ga-paper``). ``coarse_points`` is the
#: fit's (sample points of every stage but the last); the rest goes to ``GeneticOptimizer``.
GA_DEFAULTS = {"strategy": "paper+es", "c_max": "generation", "es_samples": 64, "es_sigma": 1.0,
               "es_scale": "curvature", "coarse_points": 500}

#: GA settings of a photo-only fit: sequential elite refinement measured better there
#: (docs/fitting.md, ``python -m engine.bench.fit --methods ga --landmarks without``).
GA_DEFAULTS_PHOTO_ONLY = {"strategy": "paper+local", "c_max": "generation", "local_steps": 10,
                          "local_samples": 3, "coarse_points": None}

#: SGD settings unless ``FitOptions.sgd`` overrides them: steps preconditioned by the energy's diagonal
#: curvature, measured at each stage's start (round 15, docs/fitting.md); ``{"metric": None}`` gives
#: Blanz & Vetter's plain gradient steps.
SGD_DEFAULTS = {"metric": "curvature"}

#: Default GA generations (``FitOptions.generations=None``) per strategy.
GA_GENERATIONS = {"paper+es": 300, "paper+local": 150, "paper": 150}

#: Keys of ``FitOptions.ga`` / ``.sgd`` that the fit sets itself (so they cannot be passed).
_SET_BY_FIT = {"func", "func_grad", "bounds", "x0", "init", "population_size", "generations", "iterations",
               "rng", "callback", "time_limit", "args", "full_func", "groups"}


class FitError(ValueError):
    """The fit cannot run on this input (the message says what to fix)."""


@dataclass
class FitOptions:
    """Options of :func:`fit` (every field has a documented default).

    Attributes
    ----------
    population : int
        GA population size ``M`` (default 32).
    generations : int or None
        GA generations in total over all stages (default None: 300 with landmarks, where the
        default strategy ``paper+es`` makes one batched call per generation; 150 photo-only).
    iterations : int
        SGD iterations in total over all stages (default 3000: since round 9 the photo term's
        noise comes from the information equality and the posterior is sharper; 1000 iterations, the
        earlier default, stop short of its optimum on the real photo — docs/fitting.md, "Round 9").
    seed : int or None
        Seed used when :func:`fit` gets no ``rng``.
    time_limit : float or None
        Wall-clock limit (s) for the optimiser; the best so far is returned.
    n_points : int
        ``K``, sampled surface points of the batched energy (default 2000).
    sgd_points : int
        Points per SGD iteration (Blanz & Vetter's random subset; default 100).
    point_sampling : {"stratified", "random"}
        How the ``n_points`` are drawn from the face's pixels (each pixel with the same
        probability either way). ``"stratified"`` (default, round 11): one point from each of
        ``n_points`` equal runs of a Z-order curve through the pixels, so the points cover the face
        evenly and a fit depends less on which points it drew; ``"random"``: uniformly (rounds
        1–10). Measured: docs/fitting.md, "Round 11".
    n_shape, n_colour : int or None
        Model components fitted (None: all).
    landmark_noise : {"measured", "legacy"}
        ``"measured"`` (default): the landmark term is the negative log-likelihood of the
        measured landmark noise model (:mod:`engine.landmarks._noise`: a Student-t per landmark
        group, scaled by the face size; detected and given landmarks have their own scales), in
        the same units as the priors, so its weight follows from the noise (MAP): no hand-set
        weight. ``"legacy"``: the earlier ``landmark_weight``/``landmark_sigma_px`` Gaussian form.
    landmark_correlation : {"none", "group"}
        ``"group"``: a landmark group's errors share a common shift (the equicorrelated
        likelihood, :class:`engine.landmarks._noise.GroupShift`, with the measured share of each
        group's variance): a group displaced as a whole — a detector's brows set low, an
        annotation's jaw drawn wider — costs about 1/n of what independent points charge, and
        bends the face less, but each group's inner shape counts ``1/(1 − ρ)`` times more;
        measured worse on ``xpop`` and james (docs/fitting.md, "Round 5"), so ``"none"``
        (independent landmarks) is the default. With ``landmark_noise="measured"`` only.
    given_landmark_scale : float or None
        Noise scale of *given* landmarks, as a fraction of the outer-eye-corner distance, for all
        68; None (default): the measured difference between annotations and the model's landmark
        vertices, per group (:data:`engine.landmarks._noise.DEFINITION_SCALE`).
    landmark_convention : {"2d", "3d"} or None
        ``"2d"``: jaw points 1–17 lie on the face's outline in the photo (a detector, a person
        annotating it) and are matched to the model's occluding contour at the current pose;
        ``"3d"``: they are projections of fixed 3D jaw points (the benchmarks' ``.pts``). None
        (default): detected landmarks are 2d, given ones 3d.
    focal : float or None
        Known focal length (px), e.g. from EXIF (:func:`engine.io.read_exif_focal`); it is then
        fixed. None: estimated under the focal prior.
    focal_source : str or None
        Where ``focal`` came from, for the report (e.g. ``"exif:FocalLengthIn35mmFilm"``;
        default ``"given"`` when ``focal`` is set).
    focal_prior_mm, focal_prior_sd : float
        Log-normal prior over the full-frame-equivalent focal length when it is unknown: median
        (mm, default 50) and s.d. of its log (default 0.5: ±2 s.d. is 18–136 mm).
    expressions : bool
        Fit the model's expression space with the identity, each with its N(0, 1) prior (default
        True; no effect for a model without one). ``mesh.glb`` is then the face with the fitted
        expression and ``neutral.glb`` the identity alone (at the prior's centre, below).
    expression_prior : {"neutral", "mean"}
        Where the expression prior is centred. ``"neutral"`` (default): on the model's neutral
        expression, the least one that closes the mean face's mouth
        (:meth:`engine.model.MorphableModel.neutral_expression`; the scans' mean has the mouth
        open because most scans do, a face at rest has its lips together). ``"mean"``: on
        ``e = 0``, the scans' mean expression.
    expression_scale : float
        The expression prior's s.d. as a multiple of the model's (default 1; the GA's ±3 σ bounds
        scale with it). ``0`` fixes the expression at the prior's centre: a photo known to show a face
        at rest. Narrower, it helped the one real photo of a face at rest and cost the cross-population
        renders, neutral ones too (docs/fitting.md, "Round 16"), which is why the default stays 1.
    photo_noise : {"estimated", "start", "fixed"}
        ``"estimated"`` (default): the weight of every prior and landmark term relative to the
        photo term, ``λ = 2σ²/N_eff``, is measured on the photo's residuals (variance and
        correlation area, :meth:`engine.objective.Objective.residual_noise`) at the start and
        re-measured at the current best before every later stage (EM); ``"start"``: measured at
        the start only; ``"fixed"``: ``λ = 2 · shape_prior``. Photo-only fits keep the fixed value.
    photo_noise_estimator : {"score", "correlation"}
        How the photo noise λ is measured (``photo_noise="estimated"`` or ``"start"``). ``"score"``
        (default): from the information equality — ``λ = tr B / tr H``, the colour term's score
        variance across blocks of the face (``B``, blocks two correlation lengths wide) over its
        Gauss–Newton curvature (``H``), both along the shape coefficients
        (:mod:`engine.objective._information`); a face of fewer than 8 blocks falls back to
        ``"correlation"``. ``"correlation"`` (rounds 3–8): ``λ = 2σ²/(N_eff · c/3)``, the
        residuals' variance over the independent observations their correlation area leaves.
    photo_likelihood : {"blocks", "gaussian", "student"}
        The photo residuals' noise model. ``"blocks"`` (default, round 10): a Huber M-estimator over
        the face's blocks (two correlation lengths wide): a block whose RMS residual is above
        Huber's ``k = 1.345`` times the typical block's is weighted down to pull no harder than one
        at that bound, so a region the colour model cannot explain (a beard, make-up, a cast
        shadow) pulls the face less (:func:`engine.fitting._robust.block_photo_weights`); the
        weights are re-found on every stage's points, the first stage's included, and the photo
        noise is the weighted residuals'. ``"gaussian"``: every point weighs the same.
        ``"student"``: a multivariate Student-t whose scale and degrees of freedom are estimated
        (ML) from the residuals at the current best before every stage after the first, its EM
        weights down-weighting single points the model cannot explain (eyes, hair, teeth,
        background mixed in at the silhouette; :func:`engine.fitting._robust.robust_photo_weights`).
        The robust likelihoods need an estimated photo noise (not ``photo_noise="fixed"``).
    initial_colour : bool or None
        Start the optimiser from the colour coefficients' MAP: at the landmark start the colour term
        is exactly quadratic in ``β``, so its minimum under the prior is solved for, alternated
        ``colour_rounds`` times with the initial light's least squares, and the photo noise is
        measured again there (:mod:`engine.pose._colour`). False: the mean colour, as rounds 1–13.
        None (default): True for one photo and for photos of different moments, False for photos of
        one moment (``shared_expression`` with ``photo_consistency``), where the photos' comparison
        carries the shape where the colour model fails and the solved colour's sharper colour term
        outweighs it (``docs/fitting.md``, "Round 14").
    colour_rounds : int
        How often the light's least squares is fitted again to the solved colour, and the colour to
        that light, at the start (default 1).
    antialias : bool
        Compare the photo at the model's resolution (default True): every stage's blur is
        combined with the anti-aliasing Gaussian for the projected vertex spacing at the start
        pose (:func:`engine.fitting._pipeline.model_resolution`); the photo noise is measured at
        the finest stage's blur.
    mouth_cavity : bool
        Render the mouth's opening as an unlit cavity (default True): the model's mesh ends at the
        inner lips, so without it an open model mouth over a closed one in the photo costs the
        photo term nothing (:func:`engine.model.mouth_cavity`). No effect for a mesh without one.
    identity_check : bool
        Several photos: leave out of the shared identity a photo the others' identity explains far
        worse than its own, with a warning (default True; ``engine.fitting._multi.identity_check``).
    shared_expression : bool
        Several photos taken at one moment (a stereo pair, a multi-camera rig, frames of one
        instant): one expression for all of them, fitted with the identity, instead of one per photo
        (default False: photos of one person taken at different times, each with its own). No
        effect for one photo or a model without an expression space.
    photo_consistency : bool
        Photos taken at one moment (``shared_expression``): compare them with each other through
        the shape as well — a surface point the cameras both see has one colour in both photos, up
        to a gain per channel (default True; :mod:`engine.objective._consistency`). Each later
        photo is compared with the first, at ``consistency_points`` points seen by both cameras,
        weighted by the comparison's own noise scale. No effect for photos of different moments.
    consistency_points : int
        Points of each such comparison (default 500).
    shared_albedo : bool
        With ``photo_consistency``: where the photos' colour residuals agree with each other — the
        colour model wrong about the skin (a beard, make-up) in the same way in every photo — the
        colour terms weigh ``σ²/(σ² + τ²)``, ``τ²`` that shared part per block of the face and ``σ²``
        the photos' own noise (default True; :func:`engine.fitting._robust.shared_albedo_weights`).
    multi_pixels : int
        Several photos: the pixels all photos together are fitted at (default 16 MP); above it every
        photo is fitted at one smaller scale and the result given in its own pixels (the memory of
        a fit grows ≈ 40 MB per fitted megapixel; one photo of up to 16 MP is fitted as it is).
    landmark_weight : float
        ``w_lm`` of the landmark term (default 50; see :class:`engine.objective.Objective`).
    jaw_weight : float
        Relative weight of the 17 jaw-contour landmarks (default 1).
    shape_prior, colour_prior : float
        ``w_α``, ``w_β`` of the Gaussian priors (default 5e-5 each).
    landmark_sigma_px : float
        Landmark noise (px) assumed by the linear landmark shape fit (default 2).
    shape_from_landmarks : bool
        Start α from the linear landmark-only shape fit (default True; needs landmarks).
    init : {"estimate", "random"}
        Initialisation policy shared by GA and SGD (see the module docstring).
    init_spread : float
        ``"estimate"``: the GA's initial population is the estimate plus Gaussian noise of this
        fraction of each parameter's bound range (default 0.01).
    blur : tuple of float
        Gaussian σ (px) of the photo per stage (default (2.0, 0.0)).
    free_focal, free_specular, free_colour_transform : bool
        Whether the focal length (default True), the specular term (default True) and the
        colour gain/offset/contrast (default False) are optimised.
    penalty : float
        Colour cost of a sampled point that is not visible (default 0.3).
    rotation_bound, translation_bound, depth_bound : float
        Half-widths of the pose bounds around the initial pose: rad, mm, mm (defaults 0.15,
        10, 40 with landmarks; photo-only uses 0.4, 40, 200).
    threads : int
        BLAS and numba threads used by the fit (default 1: on a shared or multi-worker machine
        oversubscribed BLAS threads slow the small GEMMs down many times).
    ga : dict
        Keyword arguments for :class:`engine.optimise.GeneticOptimizer`, on top of
        :data:`GA_DEFAULTS` (the paper's GA plus a batched ES step on the elite), and
        ``coarse_points`` (sample points of every stage but the last; None: ``n_points``). Pass
        ``{"strategy": "paper", "c_max": "initial", "coarse_points": None}`` for the paper's GA
        exactly.
    sgd : dict
        Keyword arguments for :class:`engine.optimise.StochasticGradientDescent`, on top of
        :data:`SGD_DEFAULTS` (steps preconditioned by the energy's diagonal curvature). Pass
        ``{"metric": None}`` for Blanz & Vetter's plain gradient steps.
    """

    population: int = 32
    generations: int | None = None
    iterations: int = 3000
    seed: int | None = None
    time_limit: float | None = None
    n_points: int = 2000
    sgd_points: int = 100
    point_sampling: str = "stratified"
    n_shape: int | None = None
    n_colour: int | None = None
    landmark_noise: str = "measured"
    landmark_correlation: str = "none"
    given_landmark_scale: float | None = None
    landmark_convention: str | None = None
    focal: float | None = None
    focal_source: str | None = None
    focal_prior_mm: float = 50.0
    focal_prior_sd: float = 0.5
    photo_noise: str = "estimated"
    photo_noise_estimator: str = "score"
    photo_likelihood: str = "blocks"
    initial_colour: bool | None = None
    colour_rounds: int = 1
    antialias: bool = True
    mouth_cavity: bool = True
    identity_check: bool = True
    shared_expression: bool = False
    photo_consistency: bool = True
    consistency_points: int = 500
    shared_albedo: bool = True
    multi_pixels: int = 16_000_000
    expressions: bool = True
    expression_prior: str = "neutral"
    expression_scale: float = 1.0
    landmark_weight: float = 50.0
    jaw_weight: float = 1.0
    shape_prior: float = 5e-5
    colour_prior: float = 5e-5
    landmark_sigma_px: float = 2.0
    shape_from_landmarks: bool = True
    init: str = "estimate"
    init_spread: float = 0.01
    blur: tuple = (2.0, 0.0)
    free_focal: bool = True
    free_specular: bool = True
    free_colour_transform: bool = False
    penalty: float = 0.3
    rotation_bound: float | None = None
    translation_bound: float | None = None
    depth_bound: float | None = None
    threads: int = 1
    ga: dict = field(default_factory=dict)
    sgd: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.blur = tuple(float(b) for b in np.atleast_1d(self.blur))
        self.validate()

    def validate(self) -> None:
        def positive_int(name):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"option {name}: expected a positive integer, got {v!r}")

        for name in ("population", "iterations", "n_points", "sgd_points", "threads", "multi_pixels"):
            positive_int(name)
        if self.generations is not None:
            positive_int("generations")
        if self.population < 4:
            raise ValueError(f"option population: at least 4 individuals needed, got {self.population}")
        for name in ("n_shape", "n_colour"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0):
                raise ValueError(f"option {name}: expected None or an integer >= 0, got {v!r}")
        for name in ("landmark_weight", "jaw_weight", "shape_prior", "colour_prior", "penalty",
                     "init_spread"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not np.isfinite(v) or v < 0:
                raise ValueError(f"option {name}: expected a finite number >= 0, got {v!r}")
        if isinstance(self.colour_rounds, bool) or not isinstance(self.colour_rounds, (int, np.integer)) \
                or self.colour_rounds < 0:
            raise ValueError(f"option colour_rounds: expected an integer >= 0, got {self.colour_rounds!r}")
        if self.initial_colour is not None and not isinstance(self.initial_colour, (bool, np.bool_)):
            raise ValueError(f"option initial_colour: expected true, false or null, got {self.initial_colour!r}")
        for name in ("shared_expression", "photo_consistency", "shared_albedo"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ValueError(f"option {name}: expected true or false, got {getattr(self, name)!r}")
        v = self.consistency_points
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 20:
            raise ValueError(f"option consistency_points: expected an integer >= 20, got {v!r}")
        if self.landmark_noise not in ("measured", "legacy"):
            raise ValueError(f"option landmark_noise: expected 'measured' or 'legacy', got {self.landmark_noise!r}")
        if self.photo_noise not in ("estimated", "start", "fixed"):
            raise ValueError("option photo_noise: expected 'estimated', 'start' or 'fixed', "
                             f"got {self.photo_noise!r}")
        if self.photo_noise_estimator not in ("score", "correlation"):
            raise ValueError("option photo_noise_estimator: expected 'score' or 'correlation', "
                             f"got {self.photo_noise_estimator!r}")
        if self.landmark_correlation not in ("none", "group"):
            raise ValueError("option landmark_correlation: expected 'none' or 'group', "
                             f"got {self.landmark_correlation!r}")
        if self.expression_prior not in ("neutral", "mean"):
            raise ValueError(f"option expression_prior: expected 'neutral' or 'mean', got {self.expression_prior!r}")
        if (isinstance(self.expression_scale, bool) or not isinstance(self.expression_scale, (int, float))
                or not np.isfinite(self.expression_scale) or self.expression_scale < 0):
            raise ValueError(f"option expression_scale: expected a number >= 0, got {self.expression_scale!r}")
        if self.point_sampling not in ("stratified", "random"):
            raise ValueError("option point_sampling: expected 'stratified' or 'random', "
                             f"got {self.point_sampling!r}")
        if self.photo_likelihood not in ("blocks", "student", "gaussian"):
            raise ValueError("option photo_likelihood: expected 'blocks', 'student' or 'gaussian', "
                             f"got {self.photo_likelihood!r}")
        if self.landmark_convention not in (None, "2d", "3d"):
            raise ValueError(f"option landmark_convention: expected '2d', '3d' or None, got {self.landmark_convention!r}")
        if self.given_landmark_scale is not None and not (
                isinstance(self.given_landmark_scale, (int, float)) and self.given_landmark_scale > 0):
            raise ValueError(f"option given_landmark_scale: expected a number > 0 or None, got "
                             f"{self.given_landmark_scale!r}")
        for name in ("focal_prior_mm", "focal_prior_sd"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v <= 0:
                raise ValueError(f"option {name}: expected a finite number > 0, got {v!r}")
        if self.focal is not None and (isinstance(self.focal, bool) or not isinstance(self.focal, (int, float))
                                       or not np.isfinite(self.focal) or self.focal <= 0):
            raise ValueError(f"option focal: expected a focal length in pixels > 0 or None, got {self.focal!r}")
        if not self.landmark_sigma_px > 0:
            raise ValueError(f"option landmark_sigma_px: must be > 0, got {self.landmark_sigma_px!r}")
        if self.init not in ("estimate", "random"):
            raise ValueError(f"option init: expected 'estimate' or 'random', got {self.init!r}")
        if not self.blur or any(b < 0 or not np.isfinite(b) for b in self.blur):
            raise ValueError(f"option blur: expected one or more sigmas >= 0, got {self.blur!r}")
        if self.time_limit is not None and not self.time_limit > 0:
            raise ValueError(f"option time_limit: must be > 0 seconds or None, got {self.time_limit!r}")
        for name in ("rotation_bound", "translation_bound", "depth_bound"):
            v = getattr(self, name)
            if v is not None and not v > 0:
                raise ValueError(f"option {name}: must be > 0 or None, got {v!r}")
        if not isinstance(self.ga, dict) or not isinstance(self.sgd, dict):
            raise ValueError("options ga and sgd must be dicts of optimiser keyword arguments")
        self._validate_optimiser_options()

    def _validate_optimiser_options(self) -> None:
        """``ga``/``sgd`` keys the optimisers accept, and ``ga.coarse_points`` (before any work is done)."""
        from ..optimise import GeneticOptimizer, StochasticGradientDescent

        for name, solver, extra in (("ga", GeneticOptimizer, {"coarse_points"}),
                                    ("sgd", StochasticGradientDescent, set())):
            known = (set(inspect.signature(solver).parameters) | extra) - _SET_BY_FIT
            bad = sorted(set(getattr(self, name)) - known)
            if bad:
                raise ValueError(f"option {name}: unknown or reserved key(s) {bad}; accepted: {sorted(known)}")
        coarse = self.ga.get("coarse_points")
        if coarse is not None and (isinstance(coarse, bool) or not isinstance(coarse, (int, np.integer))
                                   or coarse < 50):
            raise ValueError(f"option ga.coarse_points: an integer >= 50 or None, got {coarse!r}")

    def ga_settings(self, with_landmarks: bool) -> dict[str, Any]:
        """The GA settings of a fit: the defaults for the setting, updated by :attr:`ga`."""
        return {**(GA_DEFAULTS if with_landmarks else GA_DEFAULTS_PHOTO_ONLY), **self.ga}

    def sgd_settings(self) -> dict[str, Any]:
        """The SGD settings of a fit: :data:`SGD_DEFAULTS` updated by :attr:`sgd`."""
        return {**SGD_DEFAULTS, **self.sgd}

    def total_units(self, method: str, with_landmarks: bool) -> int:
        """Generations (GA) or iterations (SGD) over all stages."""
        if method != "ga":
            return self.iterations
        if self.generations is not None:
            return self.generations
        return GA_GENERATIONS.get(self.ga_settings(with_landmarks).get("strategy", "paper"), 150)

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None) -> "FitOptions":
        """Options from a dict; raises ValueError naming an unknown or out-of-range option."""
        if d is None:
            return cls()
        if isinstance(d, FitOptions):
            return d
        if not isinstance(d, dict):
            raise ValueError(f"options must be a dict or FitOptions, got {type(d).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown option(s) {unknown}; known options: {sorted(names)}")
        try:
            return cls(**d)
        except TypeError as exc:
            raise ValueError(f"bad option value: {exc}") from None

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["blur"] = list(self.blur)
        return out

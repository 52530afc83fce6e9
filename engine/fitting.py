"""One API for both fitting engines: ``fit(image, model, method="ga"|"sgd", ...) -> FitResult``.

Data flow::

    photo ─► landmarks (given | "detect" | None) ─► initial pose (+ linear landmark shape fit)
          ─► initial light (least squares) ─► optimiser (GA | SGD), coarse-to-fine stages
          ─► FitResult (coefficients, camera, light, mesh, energy history, timings)

Both engines share the initialisation policy (:attr:`FitOptions.init`): ``"estimate"`` starts from
the landmark/pose/light estimate (the GA's population is drawn around it, SGD starts at it);
``"random"`` is the paper's setting (the GA's population uniform in the bounds, SGD from one
uniform random point). The run is split into ``len(FitOptions.blur)`` stages; before each stage
the photo is blurred by that stage's σ (coarse to fine) and the sample points are redrawn on the
surface visible in the current best estimate (so visibility is refreshed once per stage).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
from scipy.optimize import Bounds, OptimizeResult

from .objective import Objective, ParameterLayout, RHO, light_direction
from .render import Camera, Light

__all__ = ["fit", "FitOptions", "FitProgress", "FitResult", "FitError"]

METHODS = ("ga", "sgd")

#: GA settings used by the fit unless ``FitOptions.ga`` overrides them (see ``docs/optimise.md``):
#: the paper's GA operators plus a batched evolution-strategy step on the elite whose 1 + 64 rows
#: ride along in the children's evaluation call (one large call per generation instead of the
#: 1 + 10 small ones), with a per-gene metric from one batched curvature probe per stage, and the
#: coarse (blurred) stage on 500 sample points. ``coarse_points`` is consumed by :func:`fit`; the
#: rest goes to :class:`engine.optimise.GeneticOptimizer`. The previous default (sequential
#: local refinement) is ``{"strategy": "paper+local", "local_steps": 10, "local_samples": 3,
#: "coarse_points": None}`` with ``generations=150``; the paper's GA exactly is
#: ``{"strategy": "paper", "c_max": "initial", "coarse_points": None}``.
GA_DEFAULTS = {"strategy": "paper+es", "c_max": "generation", "es_samples": 64, "es_sigma": 1.0,
               "es_scale": "curvature", "coarse_points": 500}

#: GA settings for a photo-only fit (no landmarks): sequential elite refinement measured
#: better there (3D error, frontal dev photos, same model: 0.735 mm vs 0.780 mm with ``paper+es``).
GA_DEFAULTS_PHOTO_ONLY = {"strategy": "paper+local", "c_max": "generation", "local_steps": 10,
                          "local_samples": 3, "coarse_points": None}

#: Default GA generations (``FitOptions.generations=None``) per default strategy.
GA_GENERATIONS = {"paper+es": 300, "paper+local": 150, "paper": 150}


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
        SGD iterations in total over all stages (default 1000).
    seed : int or None
        Seed used when :func:`fit` gets no ``rng``.
    time_limit : float or None
        Wall-clock limit (s) for the optimiser; the best so far is returned.
    n_points : int
        ``K``, sampled surface points of the batched energy (default 2000).
    sgd_points : int
        Points per SGD iteration (Blanz & Vetter's random subset; default 100).
    n_shape, n_colour : int or None
        Model components fitted (None: all).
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
        Extra keyword arguments for :class:`engine.optimise.StochasticGradientDescent`.
    """

    population: int = 32
    generations: int | None = None
    iterations: int = 1000
    seed: int | None = None
    time_limit: float | None = None
    n_points: int = 2000
    sgd_points: int = 100
    n_shape: int | None = None
    n_colour: int | None = None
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

        for name in ("population", "iterations", "n_points", "sgd_points", "threads"):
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


@dataclass
class FitProgress:
    """What the progress callback receives (about once per generation / every 10 SGD iterations)."""

    method: str
    fraction: float
    iteration: int
    best_energy: float
    evaluations: int
    seconds: float


@dataclass
class FitResult:
    """The outcome of :func:`fit` (see ``docs/INTERFACES.md`` §5)."""

    method: str
    alpha: np.ndarray
    beta: np.ndarray
    camera: Camera
    light: Light
    vertices: np.ndarray
    colours: np.ndarray
    energy: float
    energy_history: np.ndarray
    history: dict
    evaluations: int
    seconds: float
    timings: dict
    landmarks2d_input: np.ndarray | None
    landmarks2d_fitted: np.ndarray
    landmark_residuals_px: np.ndarray
    options: dict
    stopped: bool
    optimizer_result: OptimizeResult
    parameters: dict = field(default_factory=dict)   # every ρ entry by name, for reports

    def to_trimesh(self, model=None):
        """The fitted face as a :class:`trimesh.Trimesh` with vertex colours (model coordinates, mm)."""
        import trimesh

        if model is None:
            raise ValueError("to_trimesh needs the model (for its triangles)")
        rgba = np.concatenate([np.round(np.clip(self.colours, 0, 1) * 255),
                               np.full((len(self.vertices), 1), 255)], 1).astype(np.uint8)
        return trimesh.Trimesh(self.vertices, model.triangles, vertex_colors=rgba, process=False)


# --------------------------------------------------------------------------- helpers
def _check_image(image) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] not in (3, 4) or img.shape[0] < 16 or img.shape[1] < 16:
        raise FitError(f"image must be an (H, W, 3) RGB array of at least 16x16 pixels, got shape {img.shape}")
    if img.dtype != np.uint8:
        raise FitError(f"image must be uint8 RGB (use engine.io.load_image), got dtype {img.dtype}")
    return img[..., :3]


def _resolve_landmarks(landmarks, image):
    if landmarks is None:
        return None
    if isinstance(landmarks, str):
        if landmarks != "detect":
            raise FitError(f"landmarks must be a (68, 2) array, 'detect' or None, got {landmarks!r}")
        try:
            from .landmarks import detect_landmarks
        except ImportError as exc:  # pragma: no cover - depends on the installation
            raise FitError(f"automatic landmark detection is not available ({exc}); pass landmarks "
                           "explicitly (e.g. from a .pts file) or landmarks=None") from None
        return np.asarray(detect_landmarks(image), np.float64)
    try:
        from .landmarks import validate_landmarks
        return np.asarray(validate_landmarks(landmarks, image.shape), np.float64)
    except ImportError:  # pragma: no cover
        lm = np.asarray(landmarks, np.float64)
        if lm.shape != (68, 2) or not np.all(np.isfinite(lm)):
            raise FitError(f"landmarks must be a finite (68, 2) array, got {lm.shape}") from None
        return lm


def _initial_light(obj: Objective, x: np.ndarray) -> np.ndarray:
    """Least-squares ambient/diffuse per channel for each light direction of a small grid; the best.

    Uses the model colour at the current sample points and the photo values there: for a fixed
    direction ``I_c ≈ C_c·a_c + C_c·max(0, n·d)·d_c`` is linear in ``(a_c, d_c)``.
    """
    lay = obj.layout
    r0 = lay.rho0
    ns, nc = obj.ns, obj.nc
    cam = obj.camera_for(x)
    S = obj.s_mean + np.tensordot(x[:ns], obj.s_basis, 1)
    C = obj.c_mean + np.tensordot(x[ns:ns + nc], obj.c_basis, 1)            # (3, K)
    Xc = cam.R @ (S + obj.pivot[:, None]) + cam.t[:, None]
    u = cam.focal * Xc[0] / Xc[2] + cam.cx
    v = cam.focal * Xc[1] / Xc[2] + cam.cy
    ok = (u >= 0) & (u <= obj.width - 1) & (v >= 0) & (v <= obj.height - 1)
    if ok.sum() < 20:
        return x
    ui = np.clip(np.round(u[ok]).astype(int), 0, obj.width - 1)
    vi = np.clip(np.round(v[ok]).astype(int), 0, obj.height - 1)
    J = obj.photo[vi, ui].astype(np.float64).T                                # (3, k)
    N = cam.R @ obj.normals[:, ok]
    Cc = C[:, ok]
    best = (np.inf, None)
    for az in np.linspace(-0.8, 0.8, 9):
        for el in np.linspace(-0.8, 0.8, 9):
            d = light_direction(az, el)
            lam = np.maximum(d @ N, 0)
            err, sol = 0.0, []
            for c in range(3):
                A = np.stack([Cc[c], Cc[c] * lam], 1)
                coef, *_ = np.linalg.lstsq(A, J[c], rcond=None)
                coef = np.clip(coef, 0.0, 1.5)
                err += float(np.sum((A @ coef - J[c]) ** 2))
                sol.append(coef)
            if err < best[0]:
                best = (err, (az, el, np.array(sol)))
    az, el, sol = best[1]
    x = x.copy()
    x[r0 + RHO["ambient_r"]:r0 + RHO["ambient_r"] + 3] = sol[:, 0]
    x[r0 + RHO["diffuse_r"]:r0 + RHO["diffuse_r"] + 3] = sol[:, 1]
    x[r0 + RHO["light_azimuth"]] = az
    x[r0 + RHO["light_elevation"]] = el
    return x


def _search_pose(obj: Objective, layout: ParameterLayout, sigma: float, n_relit: int = 32) -> np.ndarray:
    """Find the face without landmarks: grid search over translation x/y/z and yaw with the mean face.

    Coarse grid 7 × 7 × 5 × 9 (yaw ±0.6 rad) with the default light, on the photo blurred by
    ``sigma`` (batched energy calls of ≤ 512 candidates); the ``n_relit`` best candidates are then
    re-ranked with their own visible sample points and least-squares light (with the default light
    a face shrunk inside the skin region can beat the true pose; with its light it cannot), and a
    fine grid 5 × 5 × 3 × 5 around the winner, with its light, gives the result (a full x).
    """
    obj.set_blur(sigma)
    lo, hi = layout.lower, layout.upper
    idx = [layout.index(n) for n in ("trans_x", "trans_y", "trans_z", "rot_y")]

    def evaluate(base, axes):
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 4)
        X = np.broadcast_to(base, (len(grid), layout.size)).copy()
        X[:, idx] = grid
        energies = np.concatenate([obj.energy_full(X[i:i + 512]) for i in range(0, len(X), 512)])
        return X, energies

    coarse = [np.linspace(lo[idx[0]], hi[idx[0]], 7), np.linspace(lo[idx[1]], hi[idx[1]], 7),
              np.linspace(lo[idx[2]], hi[idx[2]], 5), np.linspace(-0.6, 0.6, 9)]
    X, energies = evaluate(layout.x_init, coarse)
    best, best_e = X[int(np.argmin(energies))], np.inf
    for i in np.argsort(energies)[:n_relit]:
        obj.resample(X[i], n_points=500)
        lit = _initial_light(obj, X[i])
        e = float(obj.energy_full(lit[None])[0])
        if e < best_e:
            best, best_e = lit, e
    obj.resample(best, n_points=obj.n_points)
    fine = [best[i] + np.linspace(-1, 1, n) * (c[1] - c[0]) for i, n, c in zip(idx, (5, 5, 3, 5), coarse)]
    X, energies = evaluate(best, fine)
    return X[int(np.argmin(energies))]


def _light_from(x: np.ndarray, r0: int) -> Light:
    rho = x[r0:]
    g = lambda name, n=1: rho[RHO[name]:RHO[name] + n]  # noqa: E731
    return Light(direction=light_direction(rho[RHO["light_azimuth"]], rho[RHO["light_elevation"]]),
                 ambient=g("ambient_r", 3), diffuse=g("diffuse_r", 3), specular=float(rho[RHO["specular"]]),
                 shininess=float(rho[RHO["shininess"]]), gain=g("gain_r", 3), offset=g("offset_r", 3),
                 contrast=float(rho[RHO["contrast"]]))


def _groups(layout: ParameterLayout) -> np.ndarray:
    """Step-size groups for SGD (free parameters only): shape, colour, rotation, translation xy,
    depth, focal, ambient, diffuse, light direction, specular/shininess, colour transform."""
    ns, nc = layout.n_shape, layout.n_colour
    label = np.zeros(layout.size, int)
    label[ns:ns + nc] = 1
    r0 = layout.rho0
    table = {"rot_x": 2, "rot_y": 2, "rot_z": 2, "trans_x": 3, "trans_y": 3, "trans_z": 4,
             "log_focal": 5, "ambient_r": 6, "ambient_g": 6, "ambient_b": 6, "diffuse_r": 7,
             "diffuse_g": 7, "diffuse_b": 7, "light_azimuth": 8, "light_elevation": 8,
             "specular": 9, "shininess": 9}
    for name, i in RHO.items():
        label[r0 + i] = table.get(name, 10)
    free = label[layout.free_index]
    _, dense = np.unique(free, return_inverse=True)   # consecutive group ids
    return dense


# --------------------------------------------------------------------------- fit
def fit(image: np.ndarray, model, *, method: str = "ga", landmarks="detect",
        options: FitOptions | dict | None = None, rng=None,
        callback: Callable[[FitProgress], bool | None] | None = None) -> FitResult:
    """Fit the morphable model to one photo.

    Parameters
    ----------
    image : (H, W, 3) uint8
        RGB photo.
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
    """
    opts = FitOptions.from_dict(options) if not isinstance(options, FitOptions) else options
    opts.validate()
    with _thread_limits(opts.threads):
        return _fit(image, model, method=method, landmarks=landmarks, opts=opts, rng=rng,
                    callback=callback)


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


def _fit(image, model, *, method, landmarks, opts, rng, callback) -> FitResult:
    """:func:`fit` with validated options, inside the thread limits."""
    t_start = time.perf_counter()
    cpu_start = time.process_time()
    timings: dict[str, float] = {}
    if method not in METHODS:
        raise FitError(f"method must be one of {METHODS}, got {method!r}")
    img = _check_image(image)
    h, w = img.shape[:2]
    gen = np.random.default_rng(opts.seed if rng is None else rng)
    seeds = gen.spawn(3)
    ns = model.n_shape if opts.n_shape is None else min(opts.n_shape, model.n_shape)
    nc = model.n_colour if opts.n_colour is None else min(opts.n_colour, model.n_colour)

    # 1. landmarks
    t = time.perf_counter()
    lm = _resolve_landmarks(landmarks, img)
    timings["landmarks"] = time.perf_counter() - t

    # 2. initial pose (+ shape)
    t = time.perf_counter()
    from .pose import default_camera, estimate_pose, estimate_pose_and_shape

    lm_weights = None
    if lm is not None:
        lm_weights = np.ones(68)
        lm_weights[:17] = opts.jaw_weight
        if opts.shape_from_landmarks and ns > 0:
            camera0, alpha0 = estimate_pose_and_shape(lm, model, (h, w), n_shape=ns,
                                                      sigma_px=opts.landmark_sigma_px,
                                                      weights=lm_weights)
        else:
            camera0, alpha0 = estimate_pose(lm, model, (h, w), weights=lm_weights), np.zeros(ns)
        rot_b = opts.rotation_bound or 0.15
        tr_b = opts.translation_bound or 10.0
        z_b = opts.depth_bound or 40.0
    else:
        camera0, alpha0 = default_camera(model, (h, w)), np.zeros(ns)
        rot_b = opts.rotation_bound or 0.4
        tr_b = opts.translation_bound or 40.0
        z_b = opts.depth_bound or 200.0
    timings["pose"] = time.perf_counter() - t

    # 3. parameter layout and objective
    t = time.perf_counter()
    layout = ParameterLayout(ns, nc)
    r0 = layout.rho0
    layout.x_init[:ns] = alpha0[:ns]
    for name in ("rot_x", "rot_y", "rot_z"):
        layout.set(name, 0.0, lower=-rot_b, upper=rot_b)
    for name in ("trans_x", "trans_y"):
        layout.set(name, 0.0, lower=-tr_b, upper=tr_b)
    layout.set("trans_z", 0.0, lower=-z_b, upper=z_b)
    if not opts.free_focal:
        layout.fix(["log_focal"])
    if not opts.free_specular:
        layout.fix(["specular"])
    if opts.free_colour_transform:
        for name in ("gain_r", "gain_g", "gain_b", "offset_r", "offset_g", "offset_b", "contrast"):
            layout.free[layout.index(name)] = True
    obj = Objective(model, img, layout, camera0, lm, n_points=opts.n_points,
                    shape_prior=opts.shape_prior, colour_prior=opts.colour_prior,
                    landmark_weight=opts.landmark_weight if lm is not None else 0.0,
                    landmark_weights=lm_weights, penalty=opts.penalty, blur_sigma=opts.blur[0],
                    rng=seeds[0])
    if lm is None:
        # photo only: find the face by a batched grid search over its position, size and yaw, then
        # re-centre the pose bounds on the best candidate
        x_found = _search_pose(obj, layout, max(opts.blur[0], 4.0))
        camera0 = obj.camera_for(x_found)
        layout = ParameterLayout(ns, nc, free=layout.free)
        for name in ("rot_x", "rot_y", "rot_z"):
            layout.set(name, 0.0, lower=-0.25, upper=0.25)
        for name in ("trans_x", "trans_y"):
            layout.set(name, 0.0, lower=-20.0, upper=20.0)
        layout.set("trans_z", 0.0, lower=-80.0, upper=80.0)
        obj = Objective(model, img, layout, camera0, None, n_points=opts.n_points,
                        shape_prior=opts.shape_prior, colour_prior=opts.colour_prior,
                        landmark_weight=0.0, penalty=opts.penalty, blur_sigma=opts.blur[0],
                        rng=seeds[2])
        timings["pose"] += time.perf_counter() - t
    x_est = _initial_light(obj, layout.x_init)
    layout.x_init = layout.clip(x_est)
    timings["light"] = time.perf_counter() - t

    # 4. optimise, coarse to fine
    t_opt = time.perf_counter()
    lower, upper = layout.free_bounds()
    bounds = Bounds(lower, upper)
    opt_rng = seeds[1]
    x_free = layout.to_free(layout.x_init)
    if opts.init == "random":
        x_free = lower + opt_rng.random(len(lower)) * (upper - lower)
    stopped = False
    n_stages = len(opts.blur)
    ga_defaults = GA_DEFAULTS if lm is not None else GA_DEFAULTS_PHOTO_ONLY
    generations = opts.generations
    if generations is None:
        generations = GA_GENERATIONS.get({**ga_defaults, **opts.ga}.get("strategy", "paper"), 150)
    total_units = generations if method == "ga" else opts.iterations
    per_stage = [total_units // n_stages + (1 if i < total_units % n_stages else 0) for i in range(n_stages)]
    histories: list[dict] = []
    results: list[OptimizeResult] = []
    energy_history: list[np.ndarray] = []
    done_units = 0
    population = None
    es_state: dict = {}

    def remaining_time(stage_units: int, units_left: int):
        """This stage's share of the time left, in proportion to its units (so a time limit that
        binds still runs every coarse-to-fine stage, ending on the finest photo)."""
        if opts.time_limit is None:
            return None
        left = max(opts.time_limit - (time.perf_counter() - t_opt), 1e-3)
        return max(left * stage_units / max(units_left, 1), 1e-3)

    from .optimise import GeneticOptimizer
    from .optimise.sgd import StochasticGradientDescent

    for stage, (sigma, units) in enumerate(zip(opts.blur, per_stage)):
        if units < 2 and method == "ga":
            continue
        obj.set_blur(sigma)
        stage_points = None
        if method == "ga":
            # the GA's coarse stages may use fewer sample points (cheaper rows, more generations per
            # second); the last stage, whose energy is the result, always uses n_points
            coarse = {**ga_defaults, **opts.ga}.get("coarse_points")
            if coarse is not None:
                if isinstance(coarse, bool) or not isinstance(coarse, (int, np.integer)) or coarse < 50:
                    raise ValueError(f"option ga.coarse_points: an integer >= 50 or None, got {coarse!r}")
                stage_points = opts.n_points if stage == n_stages - 1 else min(int(coarse), opts.n_points)
        if stage > 0 or (stage_points is not None and stage_points != obj.K):
            obj.resample(layout.to_full(x_free), n_points=stage_points)
        offset = done_units
        progress_every = 1 if method == "ga" else 10

        def stage_callback(res, offset=offset):
            nonlocal stopped
            if callback is None:
                return False
            it = offset + int(res.nit)
            if method == "sgd" and it % progress_every:
                return False
            prog = FitProgress(method, min(it / total_units, 1.0), it, float(res.fun), obj.nfev,
                               time.perf_counter() - t_start)
            if callback(prog):
                stopped = True
                return True
            return False

        if method == "ga":
            if population is None:
                if opts.init == "random":
                    init = "random"
                else:
                    spread = opts.init_spread * (upper - lower)
                    init = np.clip(x_free + opt_rng.standard_normal((opts.population, len(lower))) * spread,
                                   lower, upper)
                    init[0] = x_free
            else:
                init = population
                init[0] = x_free
            ga_kwargs = {**ga_defaults, **opts.ga, **es_state}   # later stages continue the ES
            ga_kwargs.pop("coarse_points", None)
            if isinstance(ga_kwargs.get("es_scale"), str) and ga_kwargs["es_scale"] == "curvature" \
                    and "es_probe" not in ga_kwargs:
                # probe the curvature with steps of the initial spread at every stage (the
                # population may have collapsed by the second stage)
                ga_kwargs["es_probe"] = np.maximum(opts.init_spread, 1e-3) * (upper - lower)
            solver = GeneticOptimizer(obj, bounds, population_size=opts.population, generations=units,
                                      init=init, rng=opt_rng, callback=stage_callback,
                                      time_limit=remaining_time(units, total_units - done_units), **ga_kwargs)
            res = solver.solve()
            population = np.asarray(res.get("population"), np.float64) if "population" in res else None
            if "es_sigma" in res:   # "paper+es": the next stage continues the ES's step size and scale
                es_state = {"es_sigma": res.es_sigma, "es_scale": res.es_scale}
                if isinstance(opts.ga.get("es_scale", ga_defaults.get("es_scale")), str):
                    es_state.pop("es_scale")   # re-measured on the next stage's photo
            energy_history.append(np.asarray(res.history.get("best", [res.fun])))
        else:
            pool = obj.K
            m = min(opts.sgd_points, pool)

            def func_grad(xf, r):
                idx = r.choice(pool, size=m, replace=False)
                e, g = obj.energy_and_gradient(layout.to_full(xf), idx)
                obj.nfev += 1
                return e, g[layout.free_index]

            kwargs = dict(full_func=obj, groups=_groups(layout), iterations=units, rng=opt_rng,
                          callback=stage_callback, time_limit=remaining_time(units, total_units - done_units))
            kwargs.update(opts.sgd)
            res = StochasticGradientDescent(func_grad, np.clip(x_free, lower, upper), bounds, **kwargs).solve()
            energy_history.append(np.asarray(res.history.get("energy", [res.fun])))
        results.append(res)
        histories.append({k: np.asarray(v) for k, v in dict(res.history).items()})
        x_free = np.asarray(res.x, np.float64)
        done_units += units
        if stopped or (opts.time_limit is not None and time.perf_counter() - t_opt >= opts.time_limit):
            stopped = stopped or bool(getattr(res, "status", 0) == 1)
            break
    timings["optimise"] = time.perf_counter() - t_opt

    # 5. result (the energy on the finest stage's photo, whichever stage a time limit ended in)
    x = layout.to_full(x_free)
    if obj.blur_sigma != opts.blur[-1]:
        obj.set_blur(opts.blur[-1])
        obj.resample(x)
    final_e = float(obj.energy_full(x[None])[0])
    alpha, beta = x[:ns].copy(), x[ns:ns + nc].copy()
    cam = obj.camera_for(x)
    vertices = model.shape(alpha).astype(np.float64)
    colours = np.clip(model.colour(beta), 0, 1).astype(np.float64)
    fitted = cam.project(vertices[model.landmarks])
    residuals = (np.linalg.norm(fitted - lm, axis=1) if lm is not None else np.full(68, np.nan))
    history: dict[str, np.ndarray] = {}
    for i, hst in enumerate(histories):
        for k, v in hst.items():
            history.setdefault(k, []).append(v)
        n = len(next(iter(hst.values()))) if hst else 0
        history.setdefault("stage", []).append(np.full(n, i))
    history = {k: np.concatenate(v) if len(v) else np.zeros(0) for k, v in history.items()}
    last = results[-1] if results else OptimizeResult(x=x_free, fun=final_e, nit=0, nfev=0, status=0,
                                                      message="no optimisation", success=True)
    timings["total"] = time.perf_counter() - t_start
    timings["cpu_total"] = time.process_time() - cpu_start   # ≈ wall time on an idle machine (1 thread)
    return FitResult(
        method=method, alpha=alpha, beta=beta, camera=cam, light=_light_from(x, r0),
        vertices=vertices, colours=colours, energy=final_e,
        energy_history=np.concatenate(energy_history) if energy_history else np.zeros(0),
        history=history, evaluations=int(obj.nfev), seconds=timings["total"], timings=timings,
        landmarks2d_input=lm, landmarks2d_fitted=fitted, landmark_residuals_px=residuals,
        options=opts.to_dict(), stopped=bool(stopped), optimizer_result=last,
        parameters={name: float(x[r0 + i]) for name, i in RHO.items()})

"""The options of :func:`engine.fit`: :class:`FitOptions`, the optimisers' defaults and :class:`FitError`."""

from __future__ import annotations

import dataclasses
import inspect
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["FitOptions", "FitError", "METHODS", "GA_DEFAULTS", "GA_DEFAULTS_PHOTO_ONLY", "GA_GENERATIONS",
           "SGD_DEFAULTS"]

#: The optimisers :func:`engine.fit` can run (its stage runners, ``engine.fitting._stages``).
METHODS = ("ga", "sgd")

#: GA settings of a fit with landmarks unless ``FitOptions.ga`` overrides them: the paper's operators plus a
#: batched ES step on the elite, the coarse stage on 500 points (docs/optimise.md says why and what it
#: measured). ``coarse_points`` is the fit's (sample points of every stage but the last); the rest goes to
#: :class:`engine.optimise.GeneticOptimizer`.
GA_DEFAULTS = {"strategy": "paper+es", "c_max": "generation", "es_samples": 64, "es_sigma": 1.0,
               "es_scale": "curvature", "coarse_points": 500}

#: GA settings of a photo-only fit: sequential elite refinement measured better without landmarks.
GA_DEFAULTS_PHOTO_ONLY = {"strategy": "paper+local", "c_max": "generation", "local_steps": 10,
                          "local_samples": 3, "coarse_points": None}

#: SGD settings unless ``FitOptions.sgd`` overrides them: steps preconditioned by the energy's diagonal
#: curvature, measured at each stage's start; ``{"metric": None}`` gives Blanz & Vetter's plain steps.
SGD_DEFAULTS = {"metric": "curvature"}

#: Default GA generations (``FitOptions.generations=None``) per strategy: one batched call per generation.
GA_GENERATIONS = {"paper+es": 300, "paper+local": 150, "paper": 150}

#: Keys of ``FitOptions.ga`` / ``.sgd`` that the fit sets itself (so they cannot be passed).
_SET_BY_FIT = {"func", "func_grad", "bounds", "x0", "init", "population_size", "generations", "iterations",
               "rng", "callback", "time_limit", "args", "full_func", "groups"}


class FitError(ValueError):
    """The fit cannot run on this input (the message says what to fix)."""


@dataclass
class FitOptions:
    """Options of :func:`engine.fit`; every default says why in a line.

    Attributes
    ----------
    population : int
        GA population size ``M`` (32: the paper's order of magnitude; one GEMM row block per individual).
    generations : int or None
        GA generations over all stages (None: :data:`GA_GENERATIONS` for the strategy).
    iterations : int
        SGD iterations over all stages (3000: fewer stop short of the optimum on real photos).
    seed : int or None
        Seed used when :func:`engine.fit` gets no ``rng``.
    time_limit : float or None
        Wall-clock limit (s) of the optimiser; the best so far is returned, optimised on the finest stage.
    n_points : int
        ``K``, sampled surface points of the batched energy (2000: the colour term's noise is then
        below the landmark term's on a 512² face).
    sgd_points : int
        Points per SGD iteration (100: Blanz & Vetter's random subset of the face).
    n_shape, n_colour : int or None
        Model components fitted (None: all the model has).
    landmark_convention : {"2d", "3d"} or None
        ``"2d"``: jaw points 1–17 lie on the face's outline in the photo (a detector, a person annotating
        it) and are matched to the model's occluding contour; ``"3d"``: projections of fixed 3D jaw points
        (the benchmarks' ``.pts``). None: detected landmarks are 2d, given ones 3d.
    focal : float or None
        Known focal length (px), e.g. from EXIF (:func:`engine.io.read_exif_focal`); then fixed. None:
        estimated under the focal prior. With several photos it is the first photo's.
    focal_source : str or None
        Where ``focal`` came from, for the report (e.g. ``"exif:FocalLengthIn35mmFilm"``).
    focal_prior_mm, focal_prior_sd : float
        Log-normal prior over the full-frame-equivalent focal length when it is unknown: median 50 mm and
        s.d. 0.5 of its log (±2 s.d. = 18–136 mm, phone main cameras to portrait lenses).
    expressions : bool
        Fit the model's expression space with the identity (True: a photo shows a face that can move;
        its N(0, 1) prior is centred on the neutral expression, the mouth closed).
    identity_check : bool
        Several photos: check that each photo shows the same person (True: a photo of somebody else
        would pull the face). One the others' identity explains worse than the model expects is
        doubtful, kept with a warning; beyond strong evidence it is left out of the shared identity,
        with a warning. False keeps every photo, unchecked (``facefit fit --keep-all-photos``).
    same_moment : bool
        Several photos taken at one moment (a stereo pair, a multi-camera rig): one expression for all,
        and the photos compared with each other through the shape (False: photos of one person taken at
        different times, each with its own expression).
    max_pixels : int
        The pixels all photos together are fitted at (16 MP: a fit's memory grows ≈ 40 MB per fitted
        megapixel); above it every photo is fitted at one smaller scale and the result given in its
        own pixels.
    init : {"estimate", "random"}
        ``"estimate"``: the optimisers start from the landmark/pose/light/colour estimate (the GA's
        population drawn around it); ``"random"``: the paper's setting (uniform in the bounds).
    blur : tuple of float
        Gaussian σ (px) of the photo per coarse-to-fine stage ((2, 0): a blurred stage widens the
        basin of the pose, the sharp one decides the detail).
    threads : int
        BLAS and numba threads of the fit (1: on a shared or multi-worker machine oversubscribed BLAS
        threads slow the small GEMMs down many times).
    ga : dict
        Keyword arguments of :class:`engine.optimise.GeneticOptimizer` on top of :data:`GA_DEFAULTS`, and
        ``coarse_points``; ``{"strategy": "paper", "c_max": "initial", "coarse_points": None}`` is the
        paper's GA exactly.
    sgd : dict
        Keyword arguments of :class:`engine.optimise.StochasticGradientDescent` on top of
        :data:`SGD_DEFAULTS`; ``{"metric": None}`` is Blanz & Vetter's plain gradient steps.
    """

    population: int = 32
    generations: int | None = None
    iterations: int = 3000
    seed: int | None = None
    time_limit: float | None = None
    n_points: int = 2000
    sgd_points: int = 100
    n_shape: int | None = None
    n_colour: int | None = None
    landmark_convention: str | None = None
    focal: float | None = None
    focal_source: str | None = None
    focal_prior_mm: float = 50.0
    focal_prior_sd: float = 0.5
    expressions: bool = True
    identity_check: bool = True
    same_moment: bool = False
    max_pixels: int = 16_000_000
    init: str = "estimate"
    blur: tuple = (2.0, 0.0)
    threads: int = 1
    ga: dict = field(default_factory=dict)
    sgd: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.blur = tuple(float(b) for b in np.atleast_1d(self.blur)) if _is_numbers(self.blur) else self.blur
        self.validate()

    def validate(self) -> None:
        """Check every field against :data:`_RULES`; raises ValueError naming the option and what it expects."""
        for name, rule in _RULES.items():
            rule.check(name, getattr(self, name))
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


def _is_numbers(v) -> bool:
    try:
        return np.asarray(v).dtype.kind in "iuf" and np.asarray(v).ndim <= 1
    except Exception:
        return False


@dataclass(frozen=True)
class _Rule:
    """What one option accepts: a kind, an optional lower bound (``low``; ``open`` excludes it), None or not."""

    kind: str                    # "int", "number", "bool", "str", "choice", "dict", "blur"
    low: float | None = None
    open: bool = False
    none: bool = False
    choices: tuple = ()

    def expects(self) -> str:
        what = {"int": "an integer", "number": "a finite number", "bool": "true or false", "str": "a string",
                "dict": "a dict of optimiser keyword arguments",
                "blur": "one or more blur sigmas >= 0 (px)"}.get(self.kind)
        if self.kind == "choice":
            what = "one of " + ", ".join(repr(c) for c in self.choices if c is not None)
        if self.low is not None:
            what += f" {'>' if self.open else '>='} {self.low:g}"
        return what + (" or null" if self.none else "")

    def ok(self, v) -> bool:
        if v is None:
            return self.none or (self.kind == "choice" and None in self.choices)
        if self.kind == "bool":
            return isinstance(v, (bool, np.bool_))
        if self.kind == "str":
            return isinstance(v, str)
        if self.kind == "dict":
            return isinstance(v, dict)
        if self.kind == "choice":
            return isinstance(v, str) and v in self.choices
        if self.kind == "blur":
            return (isinstance(v, tuple) and len(v) > 0
                    and all(isinstance(b, float) and math.isfinite(b) and b >= 0 for b in v))
        if isinstance(v, (bool, np.bool_)):
            return False
        if self.kind == "int" and not isinstance(v, (int, np.integer)):
            return False
        if self.kind == "number" and not (isinstance(v, (int, float, np.integer, np.floating)) and math.isfinite(v)):
            return False
        return self.low is None or (v > self.low if self.open else v >= self.low)

    def check(self, name: str, v) -> None:
        if not self.ok(v):
            raise ValueError(f"option {name}: expected {self.expects()}, got {v!r}")


#: Every option's accepted values: validation is this table, not a chain of ifs.
_RULES = {
    "population": _Rule("int", 4), "generations": _Rule("int", 1, none=True), "iterations": _Rule("int", 1),
    "seed": _Rule("int", 0, none=True), "time_limit": _Rule("number", 0, open=True, none=True),
    "n_points": _Rule("int", 1), "sgd_points": _Rule("int", 1),
    "n_shape": _Rule("int", 0, none=True), "n_colour": _Rule("int", 0, none=True),
    "landmark_convention": _Rule("choice", choices=(None, "2d", "3d")),
    "focal": _Rule("number", 0, open=True, none=True), "focal_source": _Rule("str", none=True),
    "focal_prior_mm": _Rule("number", 0, open=True), "focal_prior_sd": _Rule("number", 0, open=True),
    "expressions": _Rule("bool"), "identity_check": _Rule("bool"), "same_moment": _Rule("bool"),
    "max_pixels": _Rule("int", 1), "init": _Rule("choice", choices=("estimate", "random")),
    "blur": _Rule("blur"), "threads": _Rule("int", 1), "ga": _Rule("dict"), "sgd": _Rule("dict"),
}
assert set(_RULES) == {f.name for f in dataclasses.fields(FitOptions)}, "every option needs a rule"

"""Request and response schemas of the HTTP API (pydantic), also the source of ``openapi/openapi.json``."""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, create_model, model_validator

from .settings import Settings

JobState = Literal["queued", "running", "succeeded", "failed", "cancelled"]
MODEL_NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$"


class FitParametersBase(BaseModel):
    """The form fields of ``POST /v1/fits`` besides the files; bounds come from the settings."""

    model_config = ConfigDict(extra="forbid", str_strip_whitespace=True)

    @model_validator(mode="after")
    def _options_match_method(self):
        ga_only = [n for n in ("population", "generations") if getattr(self, n) is not None]
        if self.method == "sgd" and ga_only:
            raise ValueError(f"{', '.join(ga_only)} only apply to method=ga; use iterations for method=sgd")
        if self.method == "ga" and self.iterations is not None:
            raise ValueError("iterations only applies to method=sgd; use generations (and population) for method=ga")
        return self

    def engine_options(self) -> dict[str, Any]:
        """The options passed to ``engine.fit`` (only those the client set)."""
        names = ("population", "generations", "iterations", "seed", "time_limit")
        out = {n: getattr(self, n) for n in names if getattr(self, n) is not None}
        if self.same_moment:
            out["same_moment"] = True
        if self.keep_all_photos:        # the engine's identity check off: no photo left out
            out["identity_check"] = False
        return out


def make_fit_parameters(settings: Settings) -> type[FitParametersBase]:
    """The ``FitParameters`` model with the option bounds of ``settings``."""
    return create_model(
        "FitParameters",
        __base__=FitParametersBase,
        method=(Literal["ga", "sgd"], Field("ga", description="optimiser: the paper's genetic algorithm (ga) or "
                                                              "stochastic gradient descent (sgd)")),
        model=(str, Field(settings.default_model, pattern=MODEL_NAME_PATTERN,
                          description="morphable model name, one of GET /v1/models")),
        population=(int | None, Field(None, ge=4, le=settings.max_population,
                                      description="GA population size (method=ga)")),
        generations=(int | None, Field(None, ge=1, le=settings.max_generations,
                                       description="GA generations (method=ga)")),
        iterations=(int | None, Field(None, ge=1, le=settings.max_iterations,
                                      description="SGD iterations (method=sgd)")),
        seed=(int | None, Field(None, ge=0, le=2**32 - 1, description="random seed, for reproducible fits")),
        time_limit=(float | None, Field(None, gt=0, le=settings.max_time_limit,
                                        description="stop the optimiser after this many seconds")),
        same_moment=(bool, Field(False, description="several photos taken at one moment (a stereo pair, a camera "
                                                     "rig): one expression for all of them, and the photos "
                                                     "compared with each other through the shape; default: each "
                                                     "photo its own expression")),
        keep_all_photos=(bool, Field(False, description="several photos: keep every photo in the shared identity, "
                                                         "the identity check off (report.json then says "
                                                         "'not_checked' per photo); default: a photo that shows "
                                                         "somebody else on strong evidence is left out, on weaker "
                                                         "evidence kept, each with a warning")),
        # engine.output: which texture mesh.glb gets
        texture=(Literal["photo", "model"], Field("photo", description="mesh.glb's texture: the photo's own "
                                                  "(shading undone, the model colour where the face is hidden) "
                                                  "or the colour model's")),
    )


class Progress(BaseModel):
    fraction: float = Field(0.0, description="0..1, how much of the optimiser's budget is used")
    iteration: int = Field(0, description="GA generation or SGD iteration reached")
    best_energy: float | None = Field(None, description="best objective value E so far")
    evaluations: int | None = Field(None, description="objective evaluations so far")
    seconds: float | None = Field(None, description="seconds the optimiser has run")
    method: str | None = None


class Timings(BaseModel):
    submitted_at: datetime | None = None
    started_at: datetime | None = None
    ended_at: datetime | None = None
    queued_seconds: float | None = Field(None, description="time spent waiting for a worker")
    run_seconds: float | None = Field(None, description="time spent running (so far, while running)")
    engine: dict[str, float] | None = Field(None, description="engine step timings (landmarks, pose, optimise, …)")


class ErrorInfo(BaseModel):
    type: str = Field(description="stable identifier of the failure kind")
    title: str
    detail: str = Field(description="what went wrong and what to do about it")


class FitStatus(BaseModel):
    """The state of one fit job."""

    id: str
    status: JobState
    method: str | None = None
    model: str | None = None
    options: dict[str, Any] = Field(default_factory=dict)
    progress: Progress | None = None
    timings: Timings
    attempts: int = Field(0, description="times a worker started this job (2 after a re-queue)")
    worker: str | None = Field(None, description="name of the worker that ran it last")
    cancel_requested: bool = False
    error: ErrorInfo | None = None
    result: dict[str, Any] | None = Field(None, description="summary of a succeeded fit (energy, evaluations, …)")
    photos: int = Field(1, description="photos of one person fitted together (several 'image' parts)")
    warnings: list[str] = Field(default_factory=list, description="e.g. a photo where several faces were found "
                                "(the largest is fitted; report.json's photos[].faces has their boxes), a photo "
                                "that may show somebody else (kept on weak evidence, left out on strong; each "
                                "photo's decision is in result.photos and report.json); the fit still succeeds")
    links: dict[str, str]


class FitAccepted(BaseModel):
    id: str
    status: JobState
    status_url: str
    links: dict[str, str]


class ModelInfo(BaseModel):
    name: str
    vertices: int
    triangles: int
    shape_components: int
    colour_components: int
    licence: str
    method: str = "unknown"
    default: bool = False


class ModelList(BaseModel):
    models: list[ModelInfo]
    default: str


class Health(BaseModel):
    status: Literal["ok"]


class Readiness(BaseModel):
    status: Literal["ready", "not ready"]
    redis: bool
    models: list[str]
    workers: int | None = Field(None, description="RQ workers listening on the queue")
    queued: int | None = Field(None, description="jobs waiting in the queue")
    detail: str | None = None


class ProblemDetails(BaseModel):
    """RFC 9457 problem details (``application/problem+json``)."""

    type: str
    title: str
    status: int
    detail: str
    instance: str


class Limits(BaseModel):
    max_upload_bytes: int = Field(description="largest image upload (FACEFIT_MAX_UPLOAD_BYTES)")
    max_pixels: int = Field(description="largest image, width x height (FACEFIT_MAX_PIXELS)")
    max_images_per_fit: int = Field(description="'image' parts one POST may carry")
    max_population: int
    max_generations: int
    max_iterations: int
    max_time_limit: float = Field(description="largest time_limit a fit may ask for (s)")
    job_timeout: int = Field(description="seconds a fit may run before it is stopped")
    max_queued_jobs: int = Field(description="POST answers 503 while this many fits wait")
    max_active_fits_per_key: int | None = Field(None, description="queued + running fits per API key (429 beyond); "
                                                                  "null without keys")


class Retention(BaseModel):
    upload: str = Field(description="when the uploaded photo is deleted")
    result_seconds: int = Field(description="seconds results and finished job records are kept (FACEFIT_RESULT_TTL)")
    failure_seconds: int = Field(description="seconds failed or cancelled job records are kept (FACEFIT_FAILURE_TTL)")
    queued_seconds: int = Field(description="seconds a fit may wait for a worker (FACEFIT_QUEUED_TTL)")
    erase: str = Field(description="how to delete a fit before then")


class ServiceInfo(BaseModel):
    """What this deployment is and what it accepts."""

    service: Literal["facefit"] = "facefit"
    version: str = Field(description="facefit package version")
    api_version: str
    auth: Literal["none", "api-key"] = Field(description="'api-key': send Authorization: Bearer KEY on /v1/")
    methods: list[str]
    default_model: str
    limits: Limits
    retention: Retention
    landmark_detector: dict[str, str] = Field(description="what detects the landmarks when a photo comes without "
                                                          "them, and its licence (engine.landmarks.DETECTOR)")

"""Models, service information, health and readiness."""

from __future__ import annotations

from fastapi import APIRouter, Depends

from engine.landmarks import DETECTOR

from ..auth import KeyRing, Principal
from ..deps import get_catalogue, get_jobs, get_keyring, get_principal, get_settings
from ..errors import Problem
from ..jobs import JobQueue
from ..models import ModelCatalogue
from ..schemas import Health, ModelList, Readiness, ServiceInfo
from ..settings import Settings
from ._openapi import problem_responses

API_VERSION = "2.0.0"  # 2: DELETE erases a fit; cancelling is POST /v1/fits/{id}/cancel

router = APIRouter()


@router.get("/v1/models", response_model=ModelList, tags=["models"], summary="Models a fit can use",
            responses=problem_responses(401))
def list_models(settings: Settings = Depends(get_settings), catalogue: ModelCatalogue = Depends(get_catalogue),
                _: Principal = Depends(get_principal)):
    models = [{"name": e.name, "vertices": e.vertices, "triangles": e.triangles,
               "shape_components": e.shape_components, "colour_components": e.colour_components,
               "licence": e.licence, "method": e.method, "default": e.name == settings.default_model}
              for e in catalogue.entries().values()]
    return {"models": models, "default": settings.default_model}


def service_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("facefit")
    except PackageNotFoundError:  # running from a source tree that was never installed
        return "unknown"


@router.get("/v1/info", response_model=ServiceInfo, tags=["service"],
            summary="Version, limits and data retention of this deployment", responses=problem_responses(401))
def info(settings: Settings = Depends(get_settings), keys: KeyRing = Depends(get_keyring),
         _: Principal = Depends(get_principal)):
    s = settings
    limits = {"max_upload_bytes": s.max_upload_bytes, "max_pixels": s.max_pixels, "max_images_per_fit": s.max_photos,
              "max_population": s.max_population, "max_generations": s.max_generations,
              "max_iterations": s.max_iterations, "max_time_limit": s.max_time_limit, "job_timeout": s.job_timeout,
              "max_queued_jobs": s.max_queued_jobs,
              "max_active_fits_per_key": s.max_active_fits_per_key if keys.enabled else None}
    retention = {"upload": "deleted as soon as the fit ends (succeeded, failed or cancelled)",
                 "result_seconds": s.result_ttl, "failure_seconds": s.failure_ttl, "queued_seconds": s.queued_ttl,
                 "erase": "DELETE /v1/fits/{id} erases the photo, the results and the job record at any time"}
    return {"version": service_version(), "api_version": API_VERSION, "auth": "api-key" if keys.enabled else "none",
            "methods": ["ga", "sgd"], "default_model": s.default_model, "limits": limits, "retention": retention,
            "landmark_detector": DETECTOR}


@router.get("/healthz", response_model=Health, tags=["health"], summary="The process is up")
def healthz():
    return {"status": "ok"}


@router.get("/readyz", response_model=Readiness, tags=["health"], summary="Redis reachable, a model loadable",
            responses=problem_responses(503))
def readyz(settings: Settings = Depends(get_settings), jobs: JobQueue = Depends(get_jobs),
           catalogue: ModelCatalogue = Depends(get_catalogue)):
    redis_ok, workers, queued = True, None, None
    try:
        queued, workers = jobs.readiness()
    except Exception:
        redis_ok = False
    models = sorted(catalogue.entries())
    body = {"redis": redis_ok, "models": models, "workers": workers, "queued": queued}
    if redis_ok and models:
        return {"status": "ready", **body}
    why = []
    if not redis_ok:
        why.append(f"Redis at {_redact(settings.redis_url)} is not reachable")
    if not models:
        why.append(f"no loadable model in {settings.model_dir} (run `make model` or set FACEFIT_MODEL_DIR)")
    raise Problem(503, "not-ready", "Not ready", "; ".join(why), headers={"Retry-After": "5"}, **body)


def _redact(url: str) -> str:
    # never show a password in an answer
    if "@" in url:
        scheme, _, rest = url.partition("://")
        return f"{scheme}://***@{rest.split('@', 1)[1]}"
    return url

"""The facefit HTTP API (FastAPI): submit a photo, poll the fit, download the mesh.

``create_app(settings)`` builds the application; ``service.app:app`` is the instance uvicorn runs
(settings from the environment). The API is HTTP only: it checks the upload (size while
reading, pixel count from the header, content sniffing, a full decode, landmarks), stores the
photo, queues an RQ job and reports on it; the fitting happens in ``worker``.
"""

from __future__ import annotations

import logging
import threading
from typing import Any

from fastapi import FastAPI, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse, RedirectResponse, Response
from pydantic import ValidationError
from starlette.datastructures import UploadFile

from . import errors, jobs
from .errors import PROBLEM_JSON, Problem
from .inputs import check_image, parse_landmarks
from .limits import FORM_OVERHEAD_BYTES, BodyLimitMiddleware
from .models import ModelCatalogue
from .schemas import (RESULT_NAMES, FitAccepted, FitStatus, Health, ModelList, ProblemDetails, Readiness,
                      make_fit_parameters)
from .settings import Settings, get_settings
from .store import RedisResultStore, make_store

log = logging.getLogger("facefit.service")

API_VERSION = "1.0.0"
MEDIA_TYPES = {"mesh.glb": "model/gltf-binary", "report.json": "application/json", "overlay.png": "image/png"}
FILE_FIELDS = ("image", "landmarks")


def _problem_responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    return {code: {"model": ProblemDetails, "content": {PROBLEM_JSON: {}}, "description": desc}
            for code, desc in ((c, _DESCRIPTIONS.get(c, "error")) for c in codes)}


_DESCRIPTIONS = {400: "malformed request", 404: "unknown job id (or expired)", 409: "not finished / not cancellable",
                 413: "upload larger than FACEFIT_MAX_UPLOAD_BYTES", 415: "not a JPEG, PNG or WebP image",
                 422: "invalid image, landmarks or fields", 503: "Redis unavailable or queue full"}


def _multipart_schema(params_model) -> dict[str, Any]:
    schema = params_model.model_json_schema()
    props = {
        "image": {"type": "string", "format": "binary", "description": "the photo: JPEG, PNG or WebP (content "
                  "is sniffed, the file name is ignored); EXIF orientation is honoured"},
        "landmarks": {"type": "string", "format": "binary", "description": "optional: an iBUG .pts file (1-based "
                      "pixels) or a JSON array of 68 [x, y] (0-based pixels), as a file or a text field; "
                      "'detect' (the default when left out) finds them in the photo, 'none' fits the "
                      "photo alone (no landmark term)"},
    }
    for name, prop in schema["properties"].items():
        prop = {k: v for k, v in prop.items() if k != "title"}
        if "anyOf" in prop:  # Optional[int] → int (a form field is simply left out when unset)
            options = [o for o in prop.pop("anyOf") if o.get("type") != "null"]
            prop.update(options[0])
        props[name] = prop
    return {"requestBody": {"required": True, "content": {"multipart/form-data": {"schema": {
        "type": "object", "required": ["image"], "properties": props}}}}}


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the API for ``settings`` (default: from the environment)."""
    settings = settings or get_settings()
    FitParameters = make_fit_parameters(settings)
    app = FastAPI(
        title="facefit", version=API_VERSION,
        description="One photo of a face in, a textured 3D face mesh out. POST a photo to /v1/fits, poll "
                    "the returned status URL, download mesh.glb / report.json / overlay.png. Errors are "
                    "RFC 9457 problem details (application/problem+json).",
    )
    app.state.settings = settings
    app.state.redis = jobs.connect(settings)
    app.state.store = make_store(settings, app.state.redis)
    app.state.catalogue = ModelCatalogue(settings.model_dir)
    app.add_middleware(BodyLimitMiddleware, max_body_bytes=settings.max_upload_bytes + FORM_OVERHEAD_BYTES,
                       max_upload_bytes=settings.max_upload_bytes)
    errors.install(app)
    decode_slots = threading.BoundedSemaphore(settings.max_concurrent_decodes)
    conn = app.state.redis
    store = app.state.store
    catalogue = app.state.catalogue

    # ------------------------------------------------------------------ submit
    @app.post("/v1/fits", status_code=202, response_model=FitAccepted, tags=["fits"],
              summary="Submit a photo for fitting",
              openapi_extra=_multipart_schema(FitParameters),
              responses={**_problem_responses(400, 413, 415, 422, 503),
                         202: {"description": "queued; poll the status URL (also in Location)",
                               "headers": {"Location": {"schema": {"type": "string"}}}}})
    async def submit_fit(request: Request):
        ctype = request.headers.get("content-type", "")
        if not ctype.startswith("multipart/form-data"):
            raise Problem(415, "not-multipart", "Send multipart/form-data",
                          f"POST /v1/fits takes multipart/form-data with an 'image' file part, not "
                          f"{ctype.split(';')[0] or 'no content type'}; e.g. curl -F image=@face.jpg")
        form = await request.form(max_files=4, max_fields=32)
        try:
            image_part = form.get("image")
            if image_part is None:
                raise Problem(422, "missing-image", "Missing image",
                              "the form has no 'image' part; attach the photo as a file field named 'image'")
            if not isinstance(image_part, UploadFile):
                raise Problem(422, "missing-image", "Image must be a file",
                              "'image' must be a file part (curl -F image=@face.jpg), not a text field")
            data = await image_part.read(settings.max_upload_bytes + 1)
            landmarks_part = form.get("landmarks")
            if isinstance(landmarks_part, UploadFile):
                landmarks_raw: bytes | str | None = await landmarks_part.read(FORM_OVERHEAD_BYTES)
            else:
                landmarks_raw = landmarks_part
            fields = {k: v for k, v in form.multi_items() if k not in FILE_FIELDS}
            for k in FILE_FIELDS:
                if len(form.getlist(k)) > 1:
                    raise Problem(422, "invalid-request", "Invalid request", f"send one '{k}' part, not several")
        finally:
            await form.close()
        for key, value in fields.items():
            if isinstance(value, UploadFile):
                raise Problem(422, "invalid-request", "Invalid request", f"'{key}' must be a text field, not a file")
        try:
            params = FitParameters.model_validate(fields)
        except ValidationError as exc:
            raise Problem(422, "invalid-request", "Invalid request", _pydantic_detail(exc),
                          errors=[{"loc": [str(p) for p in e["loc"]], "msg": e["msg"]} for e in exc.errors()])
        return await run_in_threadpool(_accept, params, data, landmarks_raw)

    def _accept(params, data: bytes, landmarks_raw) -> JSONResponse:
        if catalogue.get(params.model) is None:
            known = sorted(catalogue.entries())
            raise Problem(422, "unknown-model", "Unknown model",
                          f"there is no model named {params.model!r}; available: "
                          f"{', '.join(known) if known else 'none (the server has no models installed)'}",
                          available=known)
        # the schema's bounds are the engine's (FitOptions.validate); the API does not import the
        # fitting code, so an option the engine still refuses fails the job with its message
        options = params.engine_options()
        with decode_slots:  # bounds the API's memory: each decode holds a full-size RGB copy
            width, height = check_image(data, settings.max_pixels, settings.max_upload_bytes)
        mode = landmarks_raw.strip().lower() if isinstance(landmarks_raw, str) else None
        if landmarks_raw is None or mode == "detect":
            landmarks: list | str | None = "detect"
        elif mode == "none":
            landmarks = None  # the paper's photo-only setting: no landmark term
        else:
            landmarks = parse_landmarks(landmarks_raw, width, height)
        q = jobs.queue(settings, conn)
        if q.count >= settings.max_queued_jobs:
            raise Problem(503, "queue-full", "Queue full",
                          f"{settings.max_queued_jobs} fits are already waiting; retry in a minute",
                          headers={"Retry-After": "60"})
        job_id = jobs.new_job_id()
        input_ttl = settings.queued_ttl + settings.job_timeout + 60
        request_doc = {"method": params.method, "model": params.model, "options": options,
                       "landmarks": landmarks, "image_size": [width, height]}
        if isinstance(store, RedisResultStore):
            # photo and job in one MULTI/EXEC: a worker never sees the job without its photo
            with conn.pipeline() as pipe:
                jobs.enqueue_fit(settings, conn, job_id, request_doc, pipeline=pipe)  # RQ starts the MULTI
                store.put(job_id, jobs.INPUT_NAME, data, input_ttl, pipeline=pipe)
                pipe.execute()
        else:
            store.put(job_id, jobs.INPUT_NAME, data, input_ttl)
            try:
                jobs.enqueue_fit(settings, conn, job_id, request_doc)
            except Exception:
                store.delete(job_id)
                raise
        url = f"/v1/fits/{job_id}"
        body = {"id": job_id, "status": "queued", "status_url": url, "links": {"self": url, "cancel": url}}
        return JSONResponse(body, status_code=202, headers={"Location": url})

    # ------------------------------------------------------------------ status
    def _unknown(job_id: str) -> Problem:
        return Problem(404, "unknown-job", "Unknown job",
                       f"there is no fit job {job_id!r}: the id is wrong, or the job finished more than "
                       f"{settings.result_ttl} s ago and was removed")

    def _job_or_404(job_id: str):
        job = jobs.fetch(settings, conn, job_id)
        if job is None:
            raise _unknown(job_id)
        return job

    def _view_or_404(job_id: str) -> jobs.JobView:
        view = jobs.fetch_view(settings, conn, job_id)
        if view is None:
            raise _unknown(job_id)
        if view.abandoned_pending and jobs.state(view.job) == "running":
            # some running job missed its heartbeat (its worker died): let RQ fail or re-queue it now
            jobs.reap_abandoned(settings, conn)
            view = jobs.fetch_view(settings, conn, job_id) or view
        return view

    def _status_doc(job_id: str) -> dict[str, Any]:
        view = _view_or_404(job_id)
        doc = jobs.describe(view.job, settings, n_attempts=view.attempts)
        doc["cancel_requested"] = doc["status"] == "running" and view.cancel_flag
        return doc

    @app.get("/v1/fits/{job_id}", response_model=FitStatus, tags=["fits"], summary="Status of a fit",
             responses=_problem_responses(404, 503))
    def get_fit(job_id: str):
        return JSONResponse(FitStatus.model_validate(_status_doc(job_id)).model_dump(mode="json"))

    @app.delete("/v1/fits/{job_id}", response_model=FitStatus, tags=["fits"], summary="Cancel a fit",
                responses={**_problem_responses(404, 409, 503),
                           202: {"description": "running: the fit stops at its next progress callback"}})
    def cancel_fit(job_id: str, force: bool = Query(False, description="also kill the worker's fit process at "
                                                                       "once instead of waiting for the fit "
                                                                       "to notice")):
        job = _job_or_404(job_id)
        status = jobs.state(job)
        if status not in ("queued", "running"):
            raise Problem(409, "not-cancellable", "Fit already finished",
                          f"fit {job_id} is already {status}; there is nothing to cancel")
        new_status = jobs.request_cancel(settings, conn, job)
        if new_status == "running" and force:
            jobs.stop_now(conn, job)
        if new_status == "cancelled":
            store.delete(job_id)
        doc = _status_doc(job_id)
        code = 202 if doc["status"] == "running" else 200
        return JSONResponse(FitStatus.model_validate(doc).model_dump(mode="json"), status_code=code)

    def _result(job_id: str, name: str) -> Response:
        job = _job_or_404(job_id)
        status = jobs.state(job)
        if status != "succeeded":
            if status in ("queued", "running"):
                raise Problem(409, "not-finished", "Fit not finished",
                              f"fit {job_id} is {status}; poll /v1/fits/{job_id} until it is 'succeeded'",
                              headers={"Retry-After": "2"}, fit_status=status)
            raise Problem(409, "no-result", "Fit has no result",
                          f"fit {job_id} is {status}, so it has no {name}; see /v1/fits/{job_id} for why",
                          fit_status=status)
        data = store.get(job_id, name)
        if data is None:
            raise Problem(404, "result-missing", "Result not found",
                          f"fit {job_id} has no {name} (it expired or was not produced); submit the photo again")
        headers = {"Content-Disposition": f'attachment; filename="{job_id}-{name}"'}
        return Response(data, media_type=MEDIA_TYPES[name], headers=headers)

    for result_name in RESULT_NAMES:
        def endpoint(job_id: str, _name: str = result_name) -> Response:
            return _result(job_id, _name)

        app.add_api_route(f"/v1/fits/{{job_id}}/{result_name}", endpoint, methods=["GET"], tags=["results"],
                          summary=f"Download {result_name}", response_class=Response,
                          operation_id=f"get_{result_name.replace('.', '_')}",
                          responses={200: {"content": {MEDIA_TYPES[result_name]: {}}, "description": result_name},
                                     **_problem_responses(404, 409, 503)})

    # ------------------------------------------------------------------ models and health
    @app.get("/v1/models", response_model=ModelList, tags=["models"], summary="Models a fit can use")
    def list_models():
        entries = catalogue.entries()
        models = [{"name": e.name, "vertices": e.vertices, "triangles": e.triangles,
                   "shape_components": e.shape_components, "colour_components": e.colour_components,
                   "licence": e.licence, "method": e.method, "default": e.name == settings.default_model}
                  for e in entries.values()]
        return {"models": models, "default": settings.default_model}

    @app.get("/healthz", response_model=Health, tags=["health"], summary="The process is up")
    def healthz():
        return {"status": "ok"}

    @app.get("/readyz", response_model=Readiness, tags=["health"], summary="Redis reachable, a model loadable",
             responses=_problem_responses(503))
    def readyz():
        from rq import Worker

        redis_ok, workers, queued = True, None, None
        try:
            conn.ping()
            q = jobs.queue(settings, conn)
            queued = q.count
            workers = Worker.count(connection=conn, queue=q)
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

    @app.get("/", include_in_schema=False)
    def root():
        return RedirectResponse("/docs")

    return app


def _redact(url: str) -> str:
    # never show a password in an answer
    if "@" in url:
        scheme, _, rest = url.partition("://")
        return f"{scheme}://***@{rest.split('@', 1)[1]}"
    return url


def _pydantic_detail(exc: ValidationError) -> str:
    parts = []
    for err in exc.errors():
        where = ".".join(str(p) for p in err["loc"]) or "form"
        msg = err["msg"]
        if err["type"] == "extra_forbidden":
            msg = "unknown field; allowed: method, model, population, generations, iterations, seed, time_limit"
        elif err["type"] == "literal_error" and where == "method":
            msg = f"must be 'ga' or 'sgd', not {err.get('input')!r}"
        parts.append(f"{where}: {msg}")
    return "; ".join(parts)


def __getattr__(name: str):
    # `uvicorn service.app:app` builds the app from the environment on first access
    if name == "app":
        global app
        app = create_app()
        return app
    raise AttributeError(name)

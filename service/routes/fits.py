"""``/v1/fits``: submit a photo, poll the fit, cancel it, erase it, download its results."""

from __future__ import annotations

import functools
import threading
from typing import Any

from fastapi import APIRouter, Depends, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse, Response
from pydantic import ValidationError
from starlette.datastructures import UploadFile

# the artefacts' names and media types are the engine's own table: engine.output imports only numpy
# and its own modules (the exporters' heavy imports are inside them), ≈ 20 ms on top of the API's
from engine.output import MEDIA_TYPES, OUTPUT_NAMES

from .. import jobs as jobs_module
from ..auth import Principal
from ..deps import get_catalogue, get_decode_slots, get_jobs, get_principal, get_settings
from ..errors import Problem
from ..inputs import check_image, parse_landmarks
from ..jobs import JobQueue, JobView
from ..limits import FORM_OVERHEAD_BYTES
from ..models import ModelCatalogue
from ..schemas import FitAccepted, FitParametersBase, FitStatus
from ..settings import Settings
from ._openapi import multipart_schema, problem_responses

#: Downloads whose summary says more than the name.
_ABOUT = {"neutral.glb": "the shared identity, no expression"}
FILE_FIELDS = ("image", "landmarks")


# ---------------------------------------------------------------------- submit
async def _read_form(request: Request, settings: Settings) -> tuple[list[bytes], list, dict[str, Any]]:
    """The photos' bytes, the raw landmarks (one per photo, None where left out) and the other
    (text) fields of the multipart body; 1 to ``FACEFIT_MAX_PHOTOS`` 'image' parts."""
    ctype = request.headers.get("content-type", "")
    if not ctype.startswith("multipart/form-data"):
        raise Problem(415, "not-multipart", "Send multipart/form-data",
                      f"POST /v1/fits takes multipart/form-data with an 'image' file part, not "
                      f"{ctype.split(';')[0] or 'no content type'}; e.g. curl -F image=@face.jpg")
    n_max = settings.max_photos
    form = await request.form(max_files=max(8, 2 * n_max), max_fields=32 + 2 * n_max)
    try:
        image_parts, landmark_parts = form.getlist("image"), form.getlist("landmarks")
        if not image_parts:
            raise Problem(422, "missing-image", "Missing image",
                          "the form has no 'image' part; attach the photo as a file field named 'image'")
        if len(image_parts) > n_max:
            raise Problem(422, "too-many-photos", "Too many photos",
                          f"{len(image_parts)} 'image' parts: one fit takes 1 to {n_max} photos of one person "
                          "(FACEFIT_MAX_PHOTOS)", limit=n_max)
        if landmark_parts and len(landmark_parts) != len(image_parts):
            raise Problem(422, "invalid-request", "Invalid request",
                          f"{len(landmark_parts)} 'landmarks' parts for {len(image_parts)} photos: send none, or "
                          "one per 'image' part in the same order ('detect' or 'none' for a photo without)")
        datas = []
        for k, image_part in enumerate(image_parts, start=1):
            if not isinstance(image_part, UploadFile):
                raise Problem(422, "missing-image", "Image must be a file",
                              f"'image' part {k} must be a file part (curl -F image=@face.jpg), not a text field")
            datas.append(await image_part.read(settings.max_upload_bytes + 1))
        landmarks_raw: list = []
        for landmarks_part in landmark_parts or [None] * len(image_parts):
            if isinstance(landmarks_part, UploadFile):
                landmarks_raw.append(await landmarks_part.read(FORM_OVERHEAD_BYTES))
            else:
                landmarks_raw.append(landmarks_part)
        fields = {k: v for k, v in form.multi_items() if k not in FILE_FIELDS}
    finally:
        await form.close()
    for key, value in fields.items():
        if isinstance(value, UploadFile):
            raise Problem(422, "invalid-request", "Invalid request", f"'{key}' must be a text field, not a file")
    return datas, landmarks_raw, fields


def _parameters(model: type[FitParametersBase], fields: dict[str, Any]) -> FitParametersBase:
    try:
        return model.model_validate(fields)
    except ValidationError as exc:
        raise Problem(422, "invalid-request", "Invalid request", _pydantic_detail(exc),
                      errors=[{"loc": [str(p) for p in e["loc"]], "msg": e["msg"]} for e in exc.errors()]) from None


def _landmarks(raw: bytes | str | None, width: int, height: int) -> list | str | None:
    mode = raw.strip().lower() if isinstance(raw, str) else None
    if raw is None or mode == "detect":
        return "detect"
    if mode == "none":
        return None  # the paper's photo-only setting: no landmark term
    return parse_landmarks(raw, width, height)


def _checked_request(params: FitParametersBase, datas: list[bytes], landmarks_raw: list, *, settings: Settings,
                     catalogue: ModelCatalogue, decode_slots: threading.BoundedSemaphore) -> dict[str, Any]:
    """The job's request document once the model, every photo and its landmarks pass their checks."""
    if catalogue.get(params.model) is None:
        known = sorted(catalogue.entries())
        raise Problem(422, "unknown-model", "Unknown model",
                      f"there is no model named {params.model!r}; available: "
                      f"{', '.join(known) if known else 'none (the server has no models installed)'}",
                      available=known)
    # the schema's bounds are the engine's (FitOptions.validate); the API does not import the
    # fitting code, so an option the engine still refuses fails the job with its message
    options = params.engine_options()
    sizes, marks = [], []
    for k, (data, raw) in enumerate(zip(datas, landmarks_raw), start=1):
        try:
            with decode_slots:  # bounds the API's memory: a PNG or WebP decode holds a full-size RGB copy
                width, height = check_image(data, settings.max_pixels, settings.max_upload_bytes)
            marks.append(_landmarks(raw, width, height))
        except Problem as exc:
            if len(datas) > 1:     # name the photo of several that failed
                exc.detail = f"photo {k} of {len(datas)}: {exc.detail}"
            raise
        sizes.append([width, height])
    several = len(datas) > 1
    return {"method": params.method, "model": params.model, "options": options,
            "landmarks": marks if several else marks[0], "image_size": sizes if several else sizes[0],
            "photos": len(datas),
            "texture": params.texture}   # read by worker.tasks (engine.output.export_artefacts)


async def submit_fit(request: Request, settings: Settings = Depends(get_settings), jobs: JobQueue = Depends(get_jobs),
                     catalogue: ModelCatalogue = Depends(get_catalogue),
                     decode_slots: threading.BoundedSemaphore = Depends(get_decode_slots),
                     principal: Principal = Depends(get_principal)):
    datas, landmarks_raw, fields = await _read_form(request, settings)
    params = _parameters(request.app.state.fit_parameters, fields)
    check = functools.partial(_checked_request, params, datas, landmarks_raw, settings=settings, catalogue=catalogue)
    # in a thread: the decode releases the interpreter lock, so the event loop serves the next
    # requests on the other core meanwhile (shorter tails than on the loop: docs/service.md)
    request_doc = await run_in_threadpool(check, decode_slots=decode_slots)
    try:
        job_id = await jobs.submit_async(request_doc, datas[0], owner=principal.owner, more_images=datas[1:])
    except jobs_module.QueueFull:
        raise Problem(503, "queue-full", "Queue full",
                      f"{settings.max_queued_jobs} fits are already waiting; retry in a minute",
                      headers={"Retry-After": "60"}) from None
    except jobs_module.TooManyActive:
        raise Problem(429, "too-many-fits", "Too many fits in progress",
                      f"this API key already has {settings.max_active_fits_per_key} fits queued or running "
                      "(FACEFIT_MAX_ACTIVE_FITS_PER_KEY); wait for one to finish, or cancel one",
                      headers={"Retry-After": "10"}, limit=settings.max_active_fits_per_key) from None
    url = f"/v1/fits/{job_id}"
    body = {"id": job_id, "status": "queued", "status_url": url,
            "links": {"self": url, "cancel": f"{url}/cancel", "erase": url}}
    return JSONResponse(body, status_code=202, headers={"Location": url})


# ---------------------------------------------------------------------- status, cancel, erase
def _unknown(job_id: str, settings: Settings) -> Problem:
    return Problem(404, "unknown-job", "Unknown job",
                   f"there is no fit job {job_id!r}: the id is wrong, it was erased, or the job finished more "
                   f"than {settings.result_ttl} s ago and was removed")


def _view(job_id: str, jobs: JobQueue, principal: Principal) -> JobView:
    view = jobs.view(job_id, owner=principal.owner)
    if view is None:
        raise _unknown(job_id, jobs.settings)
    return view


def _status_response(doc: dict[str, Any], status_code: int = 200) -> JSONResponse:
    return JSONResponse(FitStatus.model_validate(doc).model_dump(mode="json"), status_code=status_code)


def get_fit(job_id: str, jobs: JobQueue = Depends(get_jobs), principal: Principal = Depends(get_principal)):
    return _status_response(jobs.status(_view(job_id, jobs, principal)))


def cancel_fit(job_id: str, force: bool = Query(False, description="also kill the worker's fit process at once "
                                                                   "instead of waiting for the fit to notice"),
               jobs: JobQueue = Depends(get_jobs), principal: Principal = Depends(get_principal)):
    view = _view(job_id, jobs, principal)
    status = jobs_module.state(view.job)
    if status not in ("queued", "running"):
        raise Problem(409, "not-cancellable", "Fit already finished",
                      f"fit {job_id} is already {status}; there is nothing to cancel (DELETE erases it)")
    jobs.cancel(view, force=force)
    doc = jobs.status(_view(job_id, jobs, principal))
    return _status_response(doc, 202 if doc["status"] == "running" else 200)


def erase_fit(job_id: str, jobs: JobQueue = Depends(get_jobs), principal: Principal = Depends(get_principal)):
    jobs.erase(_view(job_id, jobs, principal))
    return Response(status_code=204)


# ---------------------------------------------------------------------- results
def _result(job_id: str, name: str, jobs: JobQueue, principal: Principal) -> Response:
    view = _view(job_id, jobs, principal)
    status = jobs_module.state(view.job)
    if status != "succeeded":
        if status in ("queued", "running"):
            raise Problem(409, "not-finished", "Fit not finished",
                          f"fit {job_id} is {status}; poll /v1/fits/{job_id} until it is 'succeeded'",
                          headers={"Retry-After": "2"}, fit_status=status)
        raise Problem(409, "no-result", "Fit has no result",
                      f"fit {job_id} is {status}, so it has no {name}; see /v1/fits/{job_id} for why",
                      fit_status=status)
    data = jobs.result(view, name)
    if data is None:
        raise Problem(404, "result-missing", "Result not found",
                      f"fit {job_id} has no {name} (it expired or was not produced); submit the photo again")
    headers = {"Content-Disposition": f'attachment; filename="{job_id}-{name}"'}
    # the other artefacts are the further photos' overlays, overlay_2.png, … (PNG as overlay.png)
    return Response(data, media_type=MEDIA_TYPES.get(name, MEDIA_TYPES["overlay.png"]), headers=headers)


def _download_photo_overlay(job_id: str, index: int, jobs: JobQueue = Depends(get_jobs),
                            principal: Principal = Depends(get_principal)):
    """``overlay_2.png``, … of a fit of several photos."""
    if index < 2:
        raise Problem(404, "result-missing", "Result not found", f"photo {index}'s overlay is overlay.png")
    return _result(job_id, f"overlay_{index}.png", jobs, principal)


def _download(name: str):
    def download(job_id: str, jobs: JobQueue = Depends(get_jobs), principal: Principal = Depends(get_principal)):
        return _result(job_id, name, jobs, principal)

    return download


# ---------------------------------------------------------------------- the router
def router(fit_parameters: type[FitParametersBase], max_photos: int = 8) -> APIRouter:
    """The ``/v1/fits`` routes; ``fit_parameters`` (bounds from the settings) documents the form."""
    r = APIRouter(prefix="/v1/fits")
    r.add_api_route("", submit_fit, methods=["POST"], status_code=202, response_model=FitAccepted, tags=["fits"],
                    summary="Submit a photo for fitting", openapi_extra=multipart_schema(fit_parameters, max_photos),
                    responses={**problem_responses(400, 401, 413, 415, 422, 429, 503),
                               202: {"description": "queued; poll the status URL (also in Location)",
                                     "headers": {"Location": {"schema": {"type": "string"}}}}})
    r.add_api_route("/{job_id}", get_fit, methods=["GET"], response_model=FitStatus, tags=["fits"],
                    summary="Status of a fit", responses=problem_responses(401, 404, 503))
    r.add_api_route("/{job_id}", erase_fit, methods=["DELETE"], status_code=204, response_class=Response,
                    tags=["fits"], summary="Erase a fit: cancel it if needed, delete photo, results and record",
                    responses={204: {"description": "erased; every URL of the fit now answers 404"},
                               **problem_responses(401, 404, 503)})
    r.add_api_route("/{job_id}/cancel", cancel_fit, methods=["POST"], response_model=FitStatus, tags=["fits"],
                    summary="Cancel a fit (keeps its record)",
                    responses={**problem_responses(401, 404, 409, 503),
                               202: {"description": "running: the fit stops at its next progress callback"}})
    for name in OUTPUT_NAMES:      # the artefacts of every fit (engine.output)
        about = f" ({_ABOUT[name]})" if name in _ABOUT else ""
        r.add_api_route(f"/{{job_id}}/{name}", _download(name), methods=["GET"], tags=["results"],
                        summary=f"Download {name}{about}", response_class=Response,
                        operation_id=f"get_{name.replace('.', '_')}",
                        responses={200: {"content": {MEDIA_TYPES[name]: {}}, "description": name},
                                   **problem_responses(401, 404, 409, 503)})
    # a fit of several photos: one overlay per further photo
    r.add_api_route("/{job_id}/overlay_{index:int}.png", _download_photo_overlay, methods=["GET"], tags=["results"],
                    summary="Download overlay_N.png (several photos: photo N's overlay, N ≥ 2)",
                    response_class=Response, operation_id="get_overlay_n_png",
                    responses={200: {"content": {"image/png": {}}, "description": "overlay of photo N"},
                               **problem_responses(401, 404, 409, 503)})
    return r


def _pydantic_detail(exc: ValidationError) -> str:
    parts = []
    for err in exc.errors():
        where = ".".join(str(p) for p in err["loc"]) or "form"
        msg = err["msg"]
        if err["type"] == "extra_forbidden":
            msg = ("unknown field; allowed: method, model, population, generations, iterations, seed, time_limit, "
                   "texture, same_moment, keep_all_photos")
        elif err["type"] == "literal_error" and where == "method":
            msg = f"must be 'ga' or 'sgd', not {err.get('input')!r}"
        parts.append(f"{where}: {msg}")
    return "; ".join(parts)

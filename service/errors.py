"""RFC 9457 problem details: every error the API returns is ``application/problem+json``.

A handler raises :class:`Problem` (or one of the exceptions mapped below) and the client gets::

    {"type": "urn:facefit:problem:<slug>", "title": "...", "status": 422,
     "detail": "<what is wrong and what to do about it>", "instance": "/v1/fits"}

The ``type`` URNs are stable identifiers a client may switch on; ``docs/service.md`` lists them.
No handler ever returns a stack trace: unexpected exceptions become a plain 500 problem and
are logged server-side.
"""

from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

log = logging.getLogger("facefit.service")

PROBLEM_JSON = "application/problem+json"
TYPE_PREFIX = "urn:facefit:problem:"


class Problem(Exception):
    """An error answer: HTTP ``status``, a stable ``slug``, a ``title`` and a ``detail`` saying what to fix."""

    def __init__(self, status: int, slug: str, title: str, detail: str, *,
                 headers: dict[str, str] | None = None, **extra: Any):
        super().__init__(detail)
        self.status = status
        self.slug = slug
        self.title = title
        self.detail = detail
        self.headers = headers or {}
        self.extra = extra

    def body(self, instance: str) -> dict[str, Any]:
        body = {"type": TYPE_PREFIX + self.slug, "title": self.title, "status": self.status,
                "detail": self.detail, "instance": instance}
        body.update(self.extra)
        return body


def problem_response(problem: Problem, instance: str) -> JSONResponse:
    return JSONResponse(problem.body(instance), status_code=problem.status, headers=problem.headers,
                        media_type=PROBLEM_JSON)


def redis_unavailable(exc: Exception | None = None) -> Problem:
    return Problem(503, "redis-unavailable", "Job store unavailable",
                   "the job queue (Redis) is not reachable right now; nothing was lost on your side, "
                   "retry in a few seconds", headers={"Retry-After": "5"})


def _validation_detail(errors: list[dict]) -> str:
    parts = []
    for err in errors:
        loc = [str(p) for p in err.get("loc", ()) if p not in ("body", "query", "path")]
        where = ".".join(loc) or "request"
        parts.append(f"{where}: {err.get('msg', 'invalid')}")
    return "; ".join(parts)


_STATUS_SLUG = {400: "bad-request", 404: "not-found", 405: "method-not-allowed", 406: "not-acceptable",
                409: "conflict", 413: "upload-too-large", 415: "unsupported-media-type", 503: "unavailable"}


def install(app: FastAPI) -> None:
    """Register the problem+json exception handlers on ``app``."""
    import redis.exceptions

    @app.exception_handler(Problem)
    async def _problem(request: Request, exc: Problem):
        return problem_response(exc, request.url.path)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        errors = exc.errors()
        problem = Problem(422, "invalid-request", "Invalid request", _validation_detail(errors),
                          errors=[{"loc": [str(p) for p in e.get("loc", ())], "msg": e.get("msg")} for e in errors])
        return problem_response(problem, request.url.path)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        detail = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
        if exc.status_code == 404 and detail == "Not Found":
            detail = f"there is no resource at {request.url.path}; see /docs for the API"
        elif exc.status_code == 405:
            detail = f"{request.method} is not allowed on {request.url.path}; see /docs for the API"
        problem = Problem(exc.status_code, _STATUS_SLUG.get(exc.status_code, "http-error"),
                          _title(exc.status_code), detail, headers=getattr(exc, "headers", None) or {})
        return problem_response(problem, request.url.path)

    @app.exception_handler(redis.exceptions.ConnectionError)
    @app.exception_handler(redis.exceptions.TimeoutError)
    async def _redis_down(request: Request, exc: Exception):
        log.warning("Redis unavailable during %s %s: %s", request.method, request.url.path, exc)
        return problem_response(redis_unavailable(exc), request.url.path)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception):
        # a redis error wrapped by a library still means "Redis is down" to the client
        if isinstance(exc, (redis.exceptions.ConnectionError, redis.exceptions.TimeoutError)):
            return problem_response(redis_unavailable(exc), request.url.path)
        log.exception("unexpected error during %s %s", request.method, request.url.path)
        problem = Problem(500, "internal-error", "Internal server error",
                          "the server failed unexpectedly; the error was logged. Retry, and report it if it "
                          "persists")
        return problem_response(problem, request.url.path)


def _title(status: int) -> str:
    from http import HTTPStatus

    try:
        return HTTPStatus(status).phrase
    except ValueError:
        return "Error"

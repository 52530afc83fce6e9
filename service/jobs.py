"""The job layer shared by the API and the workers: Redis connection, enqueueing, status, cancel.

RQ keeps the job record (``rq:job:<id>``: status, timestamps, ``meta``); facefit adds, under
``<key_prefix>:``, the job's input and results (:mod:`service.store`) and a cancel flag. The
worker writes progress, the outcome and a client-facing error into ``job.meta``; this module
turns an RQ job into the API's status vocabulary:

=========================================  ===========
RQ status                                  API status
=========================================  ===========
queued, deferred, scheduled, created, …    queued
started                                    running
finished (meta outcome ``succeeded``)      succeeded
finished (meta outcome ``cancelled``)      cancelled
failed                                     failed (``cancelled`` if the fit was cancelled)
stopped, canceled                          cancelled
=========================================  ===========

A job whose worker died stays ``started`` in RQ until its heartbeat expires; then RQ's
``StartedJobRegistry.cleanup`` re-queues it (``Retry(max=FACEFIT_JOB_RETRIES)``) or fails it
with ``AbandonedJobError``. Workers run that clean-up periodically, and the API runs it whenever
it is asked about a running job, so a dead worker's job never reads ``running`` forever.
"""

from __future__ import annotations

import time
import uuid
from datetime import datetime, timezone
from typing import Any

import redis
from rq import Queue, Retry
from rq.exceptions import InvalidJobOperation, NoSuchJobError
from rq.job import Job, JobStatus
from rq.registry import StartedJobRegistry

from .settings import Settings

#: The RQ job function (imported by the worker only: the API never imports the engine's fit).
JOB_FUNCTION = "worker.tasks.run_fit"
INPUT_NAME = "input.image"

_QUEUED = {JobStatus.QUEUED, JobStatus.DEFERRED, JobStatus.SCHEDULED, JobStatus.CREATED,
           JobStatus.RATE_LIMITED, JobStatus.READY_TO_ENQUEUE}


def connect(settings: Settings) -> redis.Redis:
    """A Redis connection (pool) with short timeouts, so a dead Redis gives a quick 503, not a hang."""
    return redis.Redis.from_url(settings.redis_url, socket_connect_timeout=settings.redis_timeout,
                                socket_timeout=max(settings.redis_timeout, 1.0), health_check_interval=15,
                                retry_on_timeout=False)


def queue(settings: Settings, connection: redis.Redis) -> Queue:
    return Queue(settings.queue_name, connection=connection)


def cancel_key(settings: Settings, job_id: str) -> str:
    return settings.key(settings.queue_name, "cancel", job_id)


def attempts_key(settings: Settings, job_id: str) -> str:
    # a key of its own: when a work-horse dies, RQ re-saves the job from the parent's stale copy,
    # which would reset a counter kept in job.meta
    return settings.key(settings.queue_name, "attempts", job_id)


def count_attempt(settings: Settings, connection: redis.Redis, job_id: str) -> int:
    """Record that a worker starts ``job_id``; return the attempt number (1, 2, …)."""
    key = attempts_key(settings, job_id)
    with connection.pipeline() as pipe:
        pipe.incr(key)
        pipe.expire(key, settings.queued_ttl + settings.job_timeout + max(settings.result_ttl, settings.failure_ttl))
        n, _ = pipe.execute()
    return int(n)


def attempts(settings: Settings, connection: redis.Redis, job_id: str) -> int:
    return int(connection.get(attempts_key(settings, job_id)) or 0)


def new_job_id() -> str:
    return uuid.uuid4().hex


def enqueue_fit(settings: Settings, connection: redis.Redis, job_id: str, request: dict[str, Any],
                pipeline=None) -> Job:
    """Queue a fit; the image must be in the store under ``(job_id, INPUT_NAME)`` before a worker looks.

    With ``pipeline``, the enqueue joins it (one round trip with the input upload); the caller
    executes it.
    """
    q = queue(settings, connection)
    retry = Retry(max=settings.job_retries) if settings.job_retries > 0 else None
    return q.enqueue_call(
        JOB_FUNCTION, kwargs={"request": request}, job_id=job_id,
        timeout=settings.job_timeout, result_ttl=settings.result_ttl, failure_ttl=settings.failure_ttl,
        ttl=settings.queued_ttl, retry=retry, description=f"fit {request.get('method')} {request.get('model')}",
        meta={"request": request, "attempts": 0, "submitted_at": time.time()}, pipeline=pipeline,
    )


def fetch(settings: Settings, connection: redis.Redis, job_id: str) -> Job | None:
    """The facefit job ``job_id`` of this queue, or ``None`` (unknown, expired, or someone else's job)."""
    if not job_id or len(job_id) > 64 or not job_id.isalnum():
        return None
    try:
        job = Job.fetch(job_id, connection=connection)
    except NoSuchJobError:
        return None
    if job.origin != settings.queue_name or job.func_name != JOB_FUNCTION:
        return None
    return job


class JobView:
    """A job with the facefit extras read in the same round trip (see :func:`fetch_view`)."""

    __slots__ = ("job", "attempts", "cancel_flag", "abandoned_pending")

    def __init__(self, job: Job, attempts: int, cancel_flag: bool, abandoned_pending: bool):
        self.job = job
        self.attempts = attempts
        self.cancel_flag = cancel_flag
        self.abandoned_pending = abandoned_pending


def fetch_view(settings: Settings, connection: redis.Redis, job_id: str) -> JobView | None:
    """Like :func:`fetch`, plus the attempt count, the cancel flag and whether any running job of the
    queue is past its heartbeat, in one pipelined round trip (the status endpoint's hot path)."""
    if not job_id or len(job_id) > 64 or not job_id.isalnum():
        return None
    job = Job(job_id, connection=connection)
    started_key = StartedJobRegistry(settings.queue_name, connection=connection).key
    with connection.pipeline(transaction=False) as pipe:
        pipe.hgetall(job.key)
        pipe.get(attempts_key(settings, job_id))
        pipe.exists(cancel_key(settings, job_id))
        pipe.zrangebyscore(started_key, 0, time.time(), start=0, num=1)
        data, n_attempts, flag, expired = pipe.execute()
    if not data:
        return None
    job.restore(data)
    if job.origin != settings.queue_name or job.func_name != JOB_FUNCTION:
        return None
    return JobView(job, int(n_attempts or 0), bool(flag), bool(expired))


def reap_abandoned(settings: Settings, connection: redis.Redis) -> None:
    """Run RQ's clean-up of jobs whose worker stopped heart-beating (re-queue once or fail)."""
    StartedJobRegistry(settings.queue_name, connection=connection).cleanup()


def state(job: Job) -> str:
    """The API status of an RQ job (see the module docstring)."""
    rq_status = job.get_status(refresh=False)
    outcome = job.meta.get("outcome")
    if rq_status in _QUEUED:
        return "queued"
    if rq_status == JobStatus.STARTED:
        return "running"
    if rq_status == JobStatus.FINISHED:
        return "cancelled" if outcome == "cancelled" else "succeeded"
    if rq_status == JobStatus.FAILED:
        return "cancelled" if outcome == "cancelled" else "failed"
    return "cancelled"  # stopped, canceled


def _iso(dt: datetime | None) -> datetime | None:
    if dt is None:
        return None
    return dt if dt.tzinfo else dt.replace(tzinfo=timezone.utc)


def _failure(job: Job, attempts: int) -> dict[str, str]:
    """A client-facing reason for a failed job: the worker's own, or what RQ recorded."""
    error = job.meta.get("error")
    if error:
        return error
    exc_string = ""
    try:
        result = job.latest_result()
        exc_string = (result.exc_string or "") if result is not None else ""
    except Exception:  # an unreadable result must not break the status answer
        exc_string = ""
    tried = f" (after {attempts} attempt{'s' if attempts != 1 else ''})" if attempts else ""
    if "AbandonedJobError" in exc_string or "terminated unexpectedly" in exc_string:
        return {"type": "urn:facefit:problem:worker-lost", "title": "Worker lost",
                "detail": "the worker running this fit stopped unexpectedly (killed, out of memory or lost its "
                          f"Redis connection){tried}; submit the photo again"}
    if "JobTimeoutException" in exc_string:
        return {"type": "urn:facefit:problem:job-timeout", "title": "Fit timed out",
                "detail": "the fit ran longer than the job time limit; ask for fewer generations/iterations "
                          "or a time_limit"}
    return {"type": "urn:facefit:problem:fit-failed", "title": "Fit failed",
            "detail": "the fit failed inside the worker; the error was logged on the worker"}


def describe(job: Job, settings: Settings, base_url: str = "", n_attempts: int | None = None) -> dict[str, Any]:
    """The ``FitStatus`` document of a job (``n_attempts`` from :func:`attempts`)."""
    status = state(job)
    meta = job.meta
    request = meta.get("request", {})
    self_url = f"{base_url}/v1/fits/{job.id}"
    links = {"self": self_url}
    if status in ("queued", "running"):
        links["cancel"] = self_url
    if status == "succeeded":
        for name in meta.get("results", ()):
            links[name.split(".")[0]] = f"{self_url}/{name}"
    started = _iso(job.started_at) if status != "queued" else None
    ended = _iso(job.ended_at) if status in ("succeeded", "failed", "cancelled") else None
    enqueued = _iso(job.enqueued_at) or _iso(job.created_at)
    submitted = meta.get("submitted_at")
    submitted_at = datetime.fromtimestamp(submitted, timezone.utc) if submitted else enqueued
    now = datetime.now(timezone.utc)
    timings: dict[str, Any] = {"submitted_at": submitted_at, "started_at": started, "ended_at": ended}
    if submitted_at is not None:
        timings["queued_seconds"] = round(((started or ended or now) - submitted_at).total_seconds(), 3)
    if started is not None:
        timings["run_seconds"] = round(((ended or now) - started).total_seconds(), 3)
    if meta.get("timings"):
        timings["engine"] = meta["timings"]
    doc: dict[str, Any] = {
        "id": job.id, "status": status, "method": request.get("method"), "model": request.get("model"),
        "options": request.get("options", {}), "progress": meta.get("progress"), "timings": timings,
        "attempts": int(meta.get("attempts", 0)) if n_attempts is None else n_attempts,
        "worker": job.worker_name or meta.get("worker"),
        "cancel_requested": bool(meta.get("cancel_requested")), "error": None,
        "result": meta.get("summary") if status == "succeeded" else None, "links": links,
    }
    if status == "failed":
        doc["error"] = _failure(job, doc["attempts"])
    return doc


def request_cancel(settings: Settings, connection: redis.Redis, job: Job) -> str:
    """Cancel a queued job now, or flag a running one for its fit callback; return the new API status."""
    status = state(job)
    if status == "queued":
        try:
            job.cancel()
        except InvalidJobOperation:
            pass
        job.refresh()
        if state(job) == "cancelled":
            return "cancelled"
        status = state(job)  # it started meanwhile: fall through to flag it
    if status == "running":
        connection.set(cancel_key(settings, job.id), b"1", ex=settings.job_timeout + 60)
        return "running"
    return status


def stop_now(connection: redis.Redis, job: Job) -> None:
    """Kill the job's work-horse (RQ's stop-job command): for a fit that ignores its callback."""
    from rq.command import send_stop_job_command

    try:
        send_stop_job_command(connection, job.id)
    except InvalidJobOperation:
        pass

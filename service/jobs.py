"""The job layer shared by the API and the workers: Redis connection, enqueueing, status, cancel, erase.

The API uses one object, :class:`JobQueue`; the functions below are the pieces it and the worker
share. RQ keeps the job record (``rq:job:<id>``: status, timestamps, ``meta``); facefit adds, under
``<key_prefix>:``, the job's input and results (:mod:`service.store`), a cancel/erase flag, an
attempt counter and, with API keys, each key's set of active fits. The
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

import asyncio
import time
import uuid
from datetime import datetime, timezone
from typing import Any, NamedTuple

import redis
from rq import Queue, Retry
from rq.exceptions import InvalidJobOperation, NoSuchJobError
from rq.job import Job, JobStatus
from rq.registry import StartedJobRegistry

from .settings import Settings

#: The RQ job function (imported by the worker only: the API never imports the engine's fit).
JOB_FUNCTION = "worker.tasks.run_fit"
INPUT_NAME = "input.image"


def input_name(k: int) -> str:
    """The store name of photo ``k`` (1-based) of a job: ``input.image``, ``input.image.2``, …"""
    return INPUT_NAME if k == 1 else f"{INPUT_NAME}.{k}"
#: Values of a job's cancel flag: stop the fit, or stop it and erase every trace of the job.
CANCEL, ERASE = b"1", b"erase"

_QUEUED = {JobStatus.QUEUED, JobStatus.DEFERRED, JobStatus.SCHEDULED, JobStatus.CREATED,
           JobStatus.RATE_LIMITED, JobStatus.READY_TO_ENQUEUE}


def connect(settings: Settings) -> redis.Redis:
    """A Redis connection (pool) with short timeouts, so a dead Redis gives a quick 503, not a hang."""
    return redis.Redis.from_url(settings.redis_url, socket_connect_timeout=settings.redis_timeout,
                                socket_timeout=max(settings.redis_timeout, 1.0), health_check_interval=15,
                                retry_on_timeout=False)


def connect_async(settings: Settings):
    """:func:`connect` for asyncio (``redis.asyncio``), with the same timeouts."""
    import redis.asyncio

    return redis.asyncio.Redis.from_url(settings.redis_url, socket_connect_timeout=settings.redis_timeout,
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


def marker_ttl(settings: Settings) -> int:
    """Seconds a job's side keys must live: as long as its record can exist."""
    return settings.queued_ttl + settings.job_timeout + max(settings.result_ttl, settings.failure_ttl)


def count_attempt(settings: Settings, connection: redis.Redis, job_id: str) -> int:
    """Record that a worker starts ``job_id``; return the attempt number (1, 2, …)."""
    key = attempts_key(settings, job_id)
    with connection.pipeline() as pipe:
        pipe.incr(key)
        pipe.expire(key, marker_ttl(settings))
        n, _ = pipe.execute()
    return int(n)


def attempts(settings: Settings, connection: redis.Redis, job_id: str) -> int:
    return int(connection.get(attempts_key(settings, job_id)) or 0)


def new_job_id() -> str:
    return uuid.uuid4().hex


def enqueue_fit(settings: Settings, connection: redis.Redis, job_id: str, request: dict[str, Any],
                pipeline=None, extra_meta: dict[str, Any] | None = None) -> Job:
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
        meta={"request": request, "attempts": 0, "submitted_at": time.time(), **(extra_meta or {})},
        pipeline=pipeline,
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

    __slots__ = ("job", "attempts", "flag", "abandoned_pending")

    def __init__(self, job: Job, attempts: int, flag: bytes | None, abandoned_pending: bool):
        self.job = job
        self.attempts = attempts
        self.flag = flag
        self.abandoned_pending = abandoned_pending

    @property
    def cancel_flag(self) -> bool:
        return self.flag is not None

    @property
    def erased(self) -> bool:
        return self.flag == ERASE

    @property
    def owner(self) -> str | None:
        return self.job.meta.get("owner")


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
        pipe.get(cancel_key(settings, job_id))
        pipe.zrangebyscore(started_key, 0, time.time(), start=0, num=1)
        data, n_attempts, flag, expired = pipe.execute()
    if not data:
        return None
    job.restore(data)
    if job.origin != settings.queue_name or job.func_name != JOB_FUNCTION:
        return None
    return JobView(job, int(n_attempts or 0), flag, bool(expired))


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
    links = {"self": self_url, "erase": self_url}
    if status in ("queued", "running"):
        links["cancel"] = f"{self_url}/cancel"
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
        "photos": int(request.get("photos", 1)), "warnings": list(meta.get("warnings", ())),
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
        connection.set(cancel_key(settings, job.id), CANCEL, ex=settings.job_timeout + 60, nx=True)
        return "running"
    return status


def stop_now(connection: redis.Redis, job: Job) -> None:
    """Kill the job's work-horse (RQ's stop-job command): for a fit that ignores its callback."""
    from rq.command import send_stop_job_command

    try:
        send_stop_job_command(connection, job.id)
    except InvalidJobOperation:
        pass


class QueueFull(Exception):
    """``FACEFIT_MAX_QUEUED_JOBS`` fits are waiting."""


class TooManyActive(Exception):
    """The caller's key has ``FACEFIT_MAX_ACTIVE_FITS_PER_KEY`` fits queued or running."""


# The whole submission in one atomic script, one round trip: refuse when the queue is full (-2) or the
# owner's set of active fits is (-1), else reserve the owner's slot and replay the writes the caller
# staged on a redis-py pipeline (RQ's enqueue, the photos) from ARGV: count, then per command its
# length and its words. An owner's ended fits are pruned only when the set is full (so a POST under the
# limit costs O(log n)); an id without a record is counted for `grace` seconds.
_SUBMIT = """
if redis.call('LLEN', KEYS[1]) >= tonumber(ARGV[1]) then return -2 end
local n = 0
if ARGV[2] ~= '' then
  local limit, now, grace = tonumber(ARGV[3]), tonumber(ARGV[5]), tonumber(ARGV[6])
  n = redis.call('ZCARD', KEYS[2])
  if n >= limit then
    local ids = redis.call('ZRANGE', KEYS[2], 0, -1, 'WITHSCORES')
    for i = 1, #ids, 2 do
      local status = redis.call('HGET', ARGV[8] .. ids[i], 'status')
      local active
      if status then
        active = status ~= 'finished' and status ~= 'failed' and status ~= 'stopped' and status ~= 'canceled'
      else
        active = now - tonumber(ids[i + 1]) < grace
      end
      if not active then redis.call('ZREM', KEYS[2], ids[i]) end
    end
    n = redis.call('ZCARD', KEYS[2])
    if n >= limit then return -1 end
  end
  redis.call('ZADD', KEYS[2], now, ARGV[4])
  redis.call('EXPIRE', KEYS[2], ARGV[7])
end
local i = 10
for _ = 1, tonumber(ARGV[9]) do
  local words = tonumber(ARGV[i])
  redis.call(unpack(ARGV, i + 1, i + words))
  i = i + words + 1
end
return n + 1
"""


def _flatten(command_stack) -> list:
    """A redis-py pipeline's staged commands as ``_SUBMIT``'s ARGV tail: count, then length + words each."""
    out: list = [len(command_stack)]
    for args, _options in command_stack:
        out.append(len(args))
        out.extend(args)
    return out


class _Submission(NamedTuple):
    """A submission staged by :meth:`JobQueue._prepare`: ``_SUBMIT``'s keys and arguments."""

    job_id: str
    keys: list[str]
    args: list
    photos: dict[str, bytes]
    ttl: int
    in_redis: bool  # the photos' writes are in ``args`` (else the caller stores them first)


class JobQueue:
    """The fit jobs of one queue as the API sees them: submit, look up, cancel, erase, results, readiness.

    It owns the RQ queue, the result store and facefit's side keys (cancel/erase flag, attempt
    counter, each API key's set of active fits), so a route handler never touches Redis or RQ.
    """

    def __init__(self, settings: Settings, connection: redis.Redis, store):
        self.settings = settings
        self.connection = connection
        self.store = store
        self.queue = queue(settings, connection)
        self._submit = connection.register_script(_SUBMIT)
        self._async: tuple[asyncio.AbstractEventLoop, Any] | None = None

    # ------------------------------------------------------------------ submit
    def _active_key(self, owner: str) -> str:
        return self.settings.key(self.settings.queue_name, "active", owner)

    def submit(self, request: dict[str, Any], image: bytes, owner: str | None = None,
               more_images: list[bytes] = ()) -> str:
        """Store the photo and queue its fit in one step; return the job id.

        ``more_images``: the other photos of a multi-photo fit, stored as :func:`input_name`
        ``(2)``, ``(3)``, … so that the worker finds them all. With the Redis store, the limit
        checks, the owner's slot, the photos and RQ's enqueue are one Lua script (one round trip,
        all or nothing); with another store the photos are written first and removed on refusal.

        Raises :class:`QueueFull`, or :class:`TooManyActive` when ``owner`` (an API key's owner id)
        already has ``max_active_fits_per_key`` fits queued or running.
        """
        return self._submit_prepared(self._prepare(request, [image, *more_images], owner))

    async def submit_async(self, request: dict[str, Any], image: bytes, owner: str | None = None,
                           more_images: list[bytes] = ()) -> str:
        """:meth:`submit` for the event loop: with the Redis store its one round trip is awaited on an
        asyncio Redis client, so no thread is woken; another store's file writes run in a thread."""
        sub = self._prepare(request, [image, *more_images], owner)
        if not sub.in_redis:
            from anyio import to_thread

            return await to_thread.run_sync(self._submit_prepared, sub)
        return self._outcome(sub, await self._async_submit_script()(keys=sub.keys, args=sub.args))

    def _prepare(self, request: dict[str, Any], images: list[bytes], owner: str | None) -> "_Submission":
        s = self.settings
        job_id = new_job_id()
        meta = {"owner": owner} if owner is not None else {}
        ttl = s.queued_ttl + s.job_timeout + 60
        photos = {input_name(k): data for k, data in enumerate(images, start=1)}
        # a transaction pipeline only collects the writes here: _SUBMIT runs them after its checks
        staged = self.connection.pipeline(transaction=True)
        enqueue_fit(s, self.connection, job_id, request, pipeline=staged, extra_meta=meta)
        in_redis = self.store.stage(job_id, photos, ttl, staged)
        args = [s.max_queued_jobs, owner or "", s.max_active_fits_per_key, job_id, time.time(), 60, marker_ttl(s),
                Job.redis_job_namespace_prefix, *_flatten(staged.command_stack)]
        staged.reset()
        return _Submission(job_id, [self.queue.key, self._active_key(owner or "-")], args, photos, ttl, in_redis)

    def _submit_prepared(self, sub: "_Submission") -> str:
        if not sub.in_redis:  # another store: the photos first, so a worker never sees the job without them
            for name, data in sub.photos.items():
                self.store.put(sub.job_id, name, data, sub.ttl)
        try:
            code = self._submit(keys=sub.keys, args=sub.args)
        except BaseException:
            if not sub.in_redis:
                self.store.delete(sub.job_id)
            raise
        return self._outcome(sub, code)

    def _outcome(self, sub: "_Submission", code: int) -> str:
        if code >= 0:
            return sub.job_id
        if not sub.in_redis:
            self.store.delete(sub.job_id)
        if code == -2:
            raise QueueFull(self.settings.max_queued_jobs)
        raise TooManyActive(self.settings.max_active_fits_per_key)

    def _async_submit_script(self):
        # asyncio connections belong to the loop that opened them (a test client runs a loop per request)
        loop = asyncio.get_running_loop()
        if self._async is None or self._async[0] is not loop:
            self._async = (loop, connect_async(self.settings).register_script(_SUBMIT))
        return self._async[1]

    # ------------------------------------------------------------------ look up
    def view(self, job_id: str, owner: str | None = None) -> JobView | None:
        """The job ``job_id`` as ``owner`` may see it: ``None`` when unknown, erased, or another key's."""
        v = fetch_view(self.settings, self.connection, job_id)
        if v is None:
            return None
        if v.erased:
            if state(v.job) != "running":  # a record re-saved while it was being erased: finish the erasure
                self._delete_record(v.job)
            return None
        if v.owner != owner:
            return None
        if v.abandoned_pending and state(v.job) == "running":
            # some running job missed its heartbeat (its worker died): let RQ fail or re-queue it now
            reap_abandoned(self.settings, self.connection)
            v = fetch_view(self.settings, self.connection, job_id) or v
        return v

    def status(self, v: JobView) -> dict[str, Any]:
        """The ``FitStatus`` document of a job."""
        doc = describe(v.job, self.settings, n_attempts=v.attempts)
        doc["cancel_requested"] = doc["status"] == "running" and v.cancel_flag
        if doc["status"] == "failed":
            # a job whose worker died never reached the worker's own clean-up: drop its photo now
            self.store.delete(v.job.id, INPUT_NAME)
        return doc

    def result(self, v: JobView, name: str) -> bytes | None:
        return self.store.get(v.job.id, name)

    # ------------------------------------------------------------------ cancel and erase
    def cancel(self, v: JobView, force: bool = False) -> str:
        """Cancel a queued or running fit (see :func:`request_cancel`); return the new status."""
        new_status = request_cancel(self.settings, self.connection, v.job)
        if new_status == "running" and force:
            stop_now(self.connection, v.job)
        if new_status == "cancelled":
            self.store.delete(v.job.id)
        return new_status

    def erase(self, v: JobView) -> None:
        """Erase the photo, the results and the job record, cancelling the fit first if it is running.

        The erase flag outlives every record of the job: a running fit sees it at its next callback
        and its worker deletes the record when the fit returns (``result_ttl = 0``); until then, and if
        a dead worker's record is re-saved, the id answers as unknown and is deleted on sight.
        """
        job = v.job
        self.connection.set(cancel_key(self.settings, job.id), ERASE, ex=marker_ttl(self.settings))
        if state(job) == "queued":
            try:
                job.cancel()
            except InvalidJobOperation:
                pass
        self.store.delete(job.id)
        self.connection.delete(attempts_key(self.settings, job.id))
        if v.owner is not None:
            self.connection.zrem(self._active_key(v.owner), job.id)
        try:
            job.refresh()
        except NoSuchJobError:  # its worker finished meanwhile and already deleted it
            return
        if state(job) != "running":
            self._delete_record(job)

    def _delete_record(self, job: Job) -> None:
        job.delete(remove_from_queue=True)
        self.connection.delete(attempts_key(self.settings, job.id))
        self.store.delete(job.id)

    # ------------------------------------------------------------------ readiness
    def readiness(self) -> tuple[int, int]:
        """``(queued, workers)``; raises a Redis error when Redis is down."""
        from rq import Worker

        self.connection.ping()
        return self.queue.count, Worker.count(connection=self.connection, queue=self.queue)

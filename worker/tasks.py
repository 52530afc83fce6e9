"""The RQ job function: one fit, from the stored photo(s) to the stored meshes, report and overlays.

``run_fit(request)`` runs in an RQ work-horse. It

* reads the photos from the result store (the API put them there under ``input.image``, ``input.image.2``,
  …; ``request["photos"]`` says how many),
* fits them with ``engine.fit`` (one photo or several of one person: one pipeline) and the model named in
  the request (loaded once per worker process), the EXIF focal by ``engine.io.exif_focal_for_photos``,
* writes progress (fraction, generation/iteration, best E) into ``job.meta`` every
  ``FACEFIT_PROGRESS_INTERVAL`` seconds from the fit callback, and stops the fit at the next
  callback once the API has set the job's cancel flag,
* stores ``mesh.glb``, ``report.json``, ``overlay.png``, ``neutral.glb`` and, for several photos,
  ``overlay_2.png``, … (``engine.output.export_artefacts``, the bytes ``facefit fit`` writes) for
  ``FACEFIT_RESULT_TTL``,
* on failure, puts a client-facing reason into ``job.meta["error"]`` and re-raises, so RQ marks
  the job failed. Such failures are final (never retried): the re-queue (``Retry``) is meant
  only for a worker that died, which RQ detects from the missing heartbeat.
"""

from __future__ import annotations

import importlib
import logging
import os
import time
from contextlib import contextmanager
from typing import Any

import numpy as np
import redis

from service import jobs
from service.settings import get_settings
from service.store import make_store

from . import models

log = logging.getLogger("facefit.worker")


@contextmanager
def _population_threads(settings):
    """The fit's population threads (``FACEFIT_FIT_THREADS``; 0: two when two CPUs are free now)."""
    from engine._threads import free_cpus
    from engine.objective import set_population_threads

    before = set_population_threads(settings.fit_threads or free_cpus(1))
    try:
        yield
    finally:
        set_population_threads(before)


def _engine():
    fit_module = importlib.import_module("engine.fitting")
    output = importlib.import_module("engine.output")
    return fit_module.fit, output.export_artefacts


class ProgressReporter:
    """The fit callback: throttled progress into ``job.meta``, and the cancel check."""

    def __init__(self, job, connection, cancel_key: str, interval: float):
        self.job = job
        self.connection = connection
        self.cancel_key = cancel_key
        self.interval = interval
        self._last = -1e9
        self.cancelled = False
        self.calls = 0

    def check_cancel(self) -> bool:
        if not self.cancelled and self.connection.exists(self.cancel_key):
            self.cancelled = True
        return self.cancelled

    def __call__(self, progress) -> bool:
        self.calls += 1
        now = time.monotonic()
        if now - self._last < self.interval:
            return self.cancelled
        self._last = now
        self.job.meta["progress"] = _progress_dict(progress)
        try:
            self.job.save_meta()
            return self.check_cancel()
        except (redis.exceptions.ConnectionError, redis.exceptions.TimeoutError) as exc:
            # progress is best effort: a Redis blip must not kill a fit that may take minutes
            log.warning("progress of %s not saved: %s", self.job.id, exc)
            return self.cancelled


def _number(value, kind=float):
    try:
        value = kind(value)
    except (TypeError, ValueError):
        return None
    return value if kind is int or np.isfinite(value) else None


def _progress_dict(progress) -> dict[str, Any]:
    get = (lambda k: progress.get(k)) if isinstance(progress, dict) else (lambda k: getattr(progress, k, None))
    fraction = _number(get("fraction")) or 0.0
    return {"fraction": float(min(max(fraction, 0.0), 1.0)), "iteration": _number(get("iteration"), int) or 0,
            "best_energy": _number(get("best_energy")), "evaluations": _number(get("evaluations"), int),
            "seconds": _number(get("seconds")), "method": get("method")}


def _fail(job, slug: str, title: str, detail: str) -> None:
    job.meta["error"] = {"type": f"urn:facefit:problem:{slug}", "title": title, "detail": detail}
    job.meta["outcome"] = "failed"
    job.retries_left = 0  # a failure of the fit itself is final; only a dead worker is re-queued
    job.save_meta()


def _summary(result) -> dict[str, Any]:
    residuals = getattr(result, "landmark_residuals_px", None)
    out = {"energy": _number(getattr(result, "energy", None)), "evaluations": _number(getattr(result, "evaluations",
                                                                                             None), int),
           "seconds": _number(getattr(result, "seconds", None)), "stopped": bool(getattr(result, "stopped", False))}
    if residuals is not None and len(residuals):
        out["landmark_error_px"] = _number(np.mean(residuals))
    return out


def run_fit(request: dict[str, Any]) -> dict[str, Any]:
    """Fit one stored photo (see the module docstring); returns a small summary."""
    from rq import get_current_job

    job = get_current_job()
    settings = get_settings()
    connection = job.connection
    store = make_store(settings, connection)
    cancel_key = jobs.cancel_key(settings, job.id)
    job.meta["attempts"] = jobs.count_attempt(settings, connection, job.id)
    job.meta["worker"] = os.environ.get("RQ_WORKER_ID")
    for stale in ("progress", "error", "outcome"):  # left by an attempt whose worker died
        job.meta.pop(stale, None)
    job.save_meta()
    reporter = ProgressReporter(job, connection, cancel_key, settings.progress_interval)
    if reporter.check_cancel():
        return _cancelled(job, store)
    try:
        return _run(job, request, settings, store, reporter)
    finally:
        if job.meta.get("outcome") == "failed":  # final (never retried): the photos are not needed any more
            for k in range(1, int(request.get("photos", 1)) + 1):
                store.delete(job.id, jobs.input_name(k))


def _run(job, request, settings, store, reporter) -> dict[str, Any]:
    """The fit of the job's stored photos (one or several of one person): load, fit, store the artefacts;
    a photo that seems to show somebody else is a warning in the status, not a failure."""
    from rq.timeouts import JobTimeoutException

    from engine.io import exif_focal_for_photos, load_image

    try:
        n_photos = int(request.get("photos", 1))
        datas = []
        for k in range(1, n_photos + 1):
            data = store.get(job.id, jobs.input_name(k))
            if data is None:
                which = "the uploaded photo" if n_photos == 1 else f"photo {k} of {n_photos}"
                _fail(job, "input-missing", "Input missing",
                      f"{which} is no longer stored (it expired while the job waited); submit it again")
                raise RuntimeError(f"input image {k} missing from the store")
            datas.append(data)
        images = [load_image(d, max_pixels=settings.max_pixels) for d in datas]
        model = models.get_model(settings.model_dir, request.get("model") or settings.default_model)
        # per photo 68 [x, y] | "detect" | None (photo only); one entry for a single photo
        landmarks = request.get("landmarks", "detect") if n_photos == 1 else (
            request.get("landmarks") or ["detect"] * n_photos)
        if n_photos == 1:
            landmarks = [landmarks]
        landmarks = [np.asarray(m, np.float64) if isinstance(m, list) else m for m in landmarks]
        options = {**exif_focal_for_photos(datas, [im.shape for im in images]), **dict(request.get("options") or {})}
        fit, _ = _engine()
        t0 = time.perf_counter()
        with _population_threads(settings):
            result = fit(images, model, method=request.get("method", "ga"), landmarks=landmarks, options=options,
                         callback=reporter, names=[f"photo {k}" for k in range(1, n_photos + 1)])
        fit_seconds = time.perf_counter() - t0
        if reporter.cancelled or reporter.check_cancel():
            return _cancelled(job, store)
        stored = _store_outputs(job, store, settings, reporter, result, model, images, request, fit_seconds)
        if stored is None:
            return _cancelled(job, store)
        outputs, timings, summary = stored
        if n_photos > 1:
            from engine.output import overlay_name

            summary["photos"] = [{"name": v.name, "overlay": overlay_name(v.index), "outlier": v.outlier,
                                  "identity": v.identity["decision"],
                                  "landmark_error_px": _number(np.nanmean(v.landmark_residuals_px))}
                                 for v in result.views]
        job.meta.update(outcome="succeeded", results=list(outputs), timings=timings, summary=summary,
                        warnings=list(result.warnings))
        last = job.meta.get("progress") or {}
        job.meta["progress"] = {**_progress_dict(last), "fraction": 1.0, "iteration": last.get("iteration") or 0,
                                "best_energy": summary["energy"], "evaluations": summary["evaluations"]}
        job.save_meta()
        for k in range(1, n_photos + 1):
            store.delete(job.id, jobs.input_name(k))
        return summary
    except JobTimeoutException:
        _fail_timeout(job)
        raise
    except (ValueError, models.UnknownModelError) as exc:  # bad input the API could not see (no face found, …)
        if not job.meta.get("error"):
            _fail(job, "fit-input", "Cannot fit this photo", str(exc))
        raise
    except Exception as exc:
        if _caused_by(exc, JobTimeoutException):  # the timeout signal arrived inside a library call
            _fail_timeout(job)
        elif not job.meta.get("error"):
            log.exception("fit %s failed", job.id)
            _fail(job, "fit-failed", "Fit failed",
                  f"the fit failed inside the worker ({type(exc).__name__}); the error was logged on the worker")
        raise


def _store_outputs(job, store, settings, reporter, result, model, image, request, fit_seconds):
    """Export and store the artefacts; ``(outputs, timings, summary)``, or None when the job was
    cancelled or erased while they were written (then none are kept)."""
    _, export_artefacts = _engine()
    t0 = time.perf_counter()
    # the same bytes `facefit fit` writes; jobs queued before the texture field have none: photo
    outputs = export_artefacts(result, model, image, texture=request.get("texture") or "photo",
                               overlay_max_pixels=settings.overlay_max_pixels)
    for name, blob in outputs.items():
        store.put(job.id, name, blob, settings.result_ttl)
    if reporter.check_cancel():
        return None
    timings = {k: float(v) for k, v in (getattr(result, "timings", None) or {}).items() if _number(v) is not None}
    timings.update(fit=round(fit_seconds, 4), outputs=round(time.perf_counter() - t0, 4))
    return outputs, timings, _summary(result)


def _fail_timeout(job) -> None:
    _fail(job, "job-timeout", "Fit timed out",
          f"the fit ran longer than the job time limit ({job.timeout} s); ask for fewer generations or "
          "iterations, or set time_limit")


def _caused_by(exc: BaseException | None, kind: type) -> bool:
    while exc is not None:
        if isinstance(exc, kind):
            return True
        exc = exc.__cause__ or exc.__context__
    return False


def _cancelled(job, store) -> dict[str, Any]:
    job.meta["outcome"] = "cancelled"
    job.save_meta()
    store.delete(job.id)
    if job.connection.get(jobs.cancel_key(get_settings(), job.id)) == jobs.ERASE:
        job.result_ttl = 0  # erased while running: RQ deletes the job record as soon as this returns
    return {"outcome": "cancelled"}


__all__ = ["run_fit", "ProgressReporter"]

"""The worker process: an RQ ``Worker`` tuned so that a dead worker's job is noticed in seconds.

RQ marks a running job in the queue's ``StartedJobRegistry`` with an expiry that the worker
renews every ``job_monitoring_interval`` seconds (its heartbeat). If the worker dies, the entry
expires and ``StartedJobRegistry.cleanup`` (run by every worker's maintenance and, here, by the
API whenever it reports on a running job) re-queues the job if it has retries left
(``Retry(max=FACEFIT_JOB_RETRIES)``) or moves it to the failed registry (``AbandonedJobError``).

Stock RQ adds a fixed 60 s to that expiry; :class:`FacefitWorker` uses
``FACEFIT_HEARTBEAT_INTERVAL + FACEFIT_HEARTBEAT_GRACE`` instead. It also makes the work-horse
(the forked process running the fit) die with its parent: RQ puts the horse in its own process
group, so without ``PR_SET_PDEATHSIG`` a ``kill -9`` of the worker would leave the fit running
unsupervised while the job is re-queued elsewhere.
"""

from __future__ import annotations

import ctypes
import logging
import os
import signal
import sys

from rq import Queue, Worker

from service import jobs
from service.settings import Settings
from service.store import FilesystemResultStore, make_store

log = logging.getLogger("facefit.worker")

_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    """Ask Linux to SIGKILL this process when its parent (the RQ worker) dies."""
    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):  # pragma: no cover - not glibc
        return


class FacefitWorker(Worker):
    """``rq.Worker`` with a short, configurable heartbeat expiry and horses that die with it."""

    heartbeat_grace: int = 20

    def get_heartbeat_ttl(self, job, working_time: float = 0.0) -> int:
        interval = float(self.job_monitoring_interval)
        if job.timeout and job.timeout > 0:
            interval = min(interval, max(job.timeout - working_time, 1.0))
        return int(interval + self.heartbeat_grace)

    def main_work_horse(self, job, queue):
        parent = os.getppid()
        _die_with_parent()
        if os.getppid() != parent:  # the worker died between fork and prctl
            os._exit(1)
        return super().main_work_horse(job, queue)

    def run_maintenance_tasks(self):
        super().run_maintenance_tasks()
        store = getattr(self, "_facefit_store", None)
        if isinstance(store, FilesystemResultStore):
            store.purge_expired()


def make_worker(settings: Settings, name: str | None = None) -> FacefitWorker:
    connection = jobs.connect(settings)
    # the worker blocks on the queue for up to dequeue_timeout: reads must be allowed to last that long
    connection = type(connection).from_url(settings.redis_url, socket_connect_timeout=settings.redis_timeout,
                                           health_check_interval=15)
    queue = Queue(settings.queue_name, connection=connection)
    worker = FacefitWorker([queue], connection=connection, name=name,
                           job_monitoring_interval=settings.heartbeat_interval,
                           maintenance_interval=settings.maintenance_interval,
                           # an idle worker blocks on the queue for worker_ttl - 15 s; keeping that to the
                           # maintenance interval lets idle workers clean up after dead ones on time
                           worker_ttl=settings.maintenance_interval + 15)
    worker.heartbeat_grace = settings.heartbeat_grace
    worker._facefit_store = make_store(settings, connection)
    return worker

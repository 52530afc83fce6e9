"""``facefit worker``: an RQ worker on the fits queue, configured from ``FACEFIT_*`` variables."""

from __future__ import annotations

import argparse
import logging
import os

_FLAG_TO_ENV = {"redis_url": "FACEFIT_REDIS_URL", "model_dir": "FACEFIT_MODEL_DIR", "queue": "FACEFIT_QUEUE_NAME"}


def register(subparsers) -> None:
    p = subparsers.add_parser("worker", help="run a fit worker (RQ) on the fits queue",
                              description="Take fit jobs from the Redis queue and run them. Start as many as "
                                          "you like, on as many machines as share the Redis. Settings come "
                                          "from FACEFIT_* environment variables (see docs/service.md); the "
                                          "flags override them.")
    p.add_argument("--redis-url", help="Redis URL (FACEFIT_REDIS_URL)")
    p.add_argument("--model-dir", help="folder of .npz models (FACEFIT_MODEL_DIR)")
    p.add_argument("--queue", help="queue name (FACEFIT_QUEUE_NAME, default 'fits')")
    p.add_argument("--name", help="worker name (default: host and pid)")
    p.add_argument("--burst", action="store_true", help="exit when the queue is empty")
    p.add_argument("--log-level", default="INFO", help="logging level (default INFO)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from service.settings import settings_from_cli

    settings = settings_from_cli(args, _FLAG_TO_ENV)
    if settings is None:
        return 2
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    log = logging.getLogger("facefit.worker")

    from . import models
    from .runner import make_worker

    if settings.preload_models:
        for name, state in models.preload(settings.model_dir).items():
            log.info("model %s: %s", name, state)
        if not models.loaded():
            log.warning("no model loaded from %s; jobs will fail until one is there", settings.model_dir)
        for what, seconds in models.preload_engine().items():
            log.info("preloaded %s in %.2f s", what, seconds)
    import socket

    name = args.name or f"{socket.gethostname()}.{os.getpid()}"
    worker = make_worker(settings, name=name)
    log.info("worker %s listening on queue %r at %s", name, settings.queue_name, settings.redis_url.split("@")[-1])
    worker.work(burst=args.burst, logging_level=args.log_level.upper(), with_scheduler=False)
    return 0

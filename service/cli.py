"""``facefit serve``: the HTTP API under uvicorn, configured from ``FACEFIT_*`` variables."""

from __future__ import annotations

import argparse

_FLAG_TO_ENV = {"host": "FACEFIT_HOST", "port": "FACEFIT_PORT", "workers": "FACEFIT_WORKERS",
                "redis_url": "FACEFIT_REDIS_URL", "model_dir": "FACEFIT_MODEL_DIR"}


def register(subparsers) -> None:
    p = subparsers.add_parser("serve", help="run the HTTP API (uvicorn)",
                              description="Serve the facefit REST API. Settings come from FACEFIT_* "
                                          "environment variables (see docs/service.md); the flags override them.")
    p.add_argument("--host", help="address to bind (FACEFIT_HOST, default 127.0.0.1)")
    p.add_argument("--port", type=int, help="port (FACEFIT_PORT, default 8000)")
    p.add_argument("--workers", type=int, help="uvicorn worker processes (FACEFIT_WORKERS, default 1)")
    p.add_argument("--redis-url", help="Redis URL (FACEFIT_REDIS_URL)")
    p.add_argument("--model-dir", help="folder of .npz models (FACEFIT_MODEL_DIR)")
    p.add_argument("--log-level", default="info", help="uvicorn log level (default info)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from service.settings import settings_from_cli

    settings = settings_from_cli(args, _FLAG_TO_ENV)
    if settings is None:
        return 2
    import uvicorn

    uvicorn.run("service.app:app", host=settings.host, port=settings.port, workers=settings.workers,
                log_level=args.log_level, proxy_headers=True, access_log=False)
    return 0

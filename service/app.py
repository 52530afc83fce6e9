"""The facefit HTTP API (FastAPI): submit a photo, poll the fit, download the mesh; the web page.

``create_app(settings)`` builds the application; ``service.app:app`` is the instance uvicorn runs
(settings from the environment). The API is HTTP only: it checks the upload (size while
reading, pixel count from the header, content sniffing, a decode, landmarks), stores the
photo, queues an RQ job and reports on it; the fitting happens in ``worker``. The routes live
in :mod:`service.routes` and get what they need (settings, the job queue, the model catalogue,
the caller) as FastAPI dependencies (:mod:`service.deps`) from ``app.state``.
"""

from __future__ import annotations

import gc
import threading

from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles

from . import errors, jobs
from .auth import KeyRing
from .limits import FORM_OVERHEAD_BYTES, BodyLimitMiddleware
from .models import ModelCatalogue
from .routes import fits, meta, page
from .routes.meta import API_VERSION
from .schemas import make_fit_parameters
from .settings import Settings, get_settings
from .store import make_store

__all__ = ["create_app", "API_VERSION"]


def _keyring(settings: Settings) -> KeyRing:
    try:
        return KeyRing(settings.api_key_list())
    except OSError as exc:  # the message names the file, never a key
        raise ValueError(f"FACEFIT_API_KEYS_FILE cannot be read: {exc.strerror} ({settings.api_keys_file})") from None


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the API for ``settings`` (default: from the environment)."""
    settings = settings or get_settings()
    app = FastAPI(
        title="facefit", version=API_VERSION, docs_url=None, redoc_url=None,
        description="Photos of a face in, a textured 3D face mesh out. POST one photo, or several of one "
                    "person, to /v1/fits, poll "
                    "the returned status URL, download mesh.glb / report.json / overlay.png, DELETE the fit "
                    "to erase it. Errors are RFC 9457 problem details (application/problem+json). When the "
                    "deployment has API keys, every /v1/ request needs 'Authorization: Bearer KEY'.",
    )
    conn = jobs.connect(settings)
    store = make_store(settings, conn)
    app.state.settings = settings
    app.state.redis = conn
    app.state.store = store
    app.state.jobs = jobs.JobQueue(settings, conn, store)
    app.state.catalogue = ModelCatalogue(settings.model_dir)
    app.state.keyring = _keyring(settings)
    app.state.decode_slots = threading.BoundedSemaphore(settings.max_concurrent_decodes)
    app.state.fit_parameters = make_fit_parameters(settings)
    app.add_middleware(BodyLimitMiddleware,   # every photo of a multi-photo fit may be as large as one
                       max_body_bytes=settings.max_photos * (settings.max_upload_bytes + FORM_OVERHEAD_BYTES),
                       max_upload_bytes=settings.max_upload_bytes)
    errors.install(app)
    app.include_router(fits.router(app.state.fit_parameters, max_photos=settings.max_photos))
    app.include_router(meta.router)
    app.include_router(page.router)
    app.mount("/static", StaticFiles(directory=page.STATIC_DIR, check_dir=False), name="static")
    return app


def freeze_startup_heap() -> None:
    """Collect once, then keep every object alive now out of later collections (``gc.freeze``).

    The API's start-up heap (FastAPI, pydantic, RQ, numpy, OpenCV, …) is ~100k tracked objects:
    a full collection (due whenever the objects that survived collections grow by a quarter) walked
    them all with the GIL held, stalling every request in flight by 40–130 ms on the 2-core
    development machine. They live as long as the process anyway.
    """
    gc.collect()
    gc.freeze()


def __getattr__(name: str):
    # `uvicorn service.app:app` builds the app from the environment on first access, in each server process
    if name == "app":
        global app
        app = create_app()
        freeze_startup_heap()
        return app
    raise AttributeError(name)

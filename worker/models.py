"""Models loaded once per worker process, from ``FACEFIT_MODEL_DIR`` (``<name>.npz`` → ``name``).

``facefit worker`` calls :func:`preload` before it starts taking jobs. RQ forks a fresh
work-horse process per job, so anything loaded in the parent is shared with every job
(copy-on-write) at no cost; a model that only appears later is loaded by the job that needs it
(and, being loaded in the work-horse, again by the next such job until the worker restarts).
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path

log = logging.getLogger("facefit.worker")

_CACHE: dict[str, tuple[tuple[float, int], object]] = {}
_LOCK = threading.Lock()


class UnknownModelError(ValueError):
    """The job names a model that is not in the model folder."""


def model_path(model_dir: Path, name: str) -> Path:
    if not name or "/" in name or "\\" in name or name.startswith("."):
        raise UnknownModelError(f"invalid model name {name!r}")
    return Path(model_dir) / f"{name}.npz"


def get_model(model_dir: Path, name: str):
    """The model ``name``, from the cache or loaded (and cached) now; reloaded if the file changed."""
    from engine.model import load_model

    path = model_path(model_dir, name)
    try:
        st = path.stat()
    except FileNotFoundError:
        available = sorted(p.stem for p in Path(model_dir).glob("*.npz")) if Path(model_dir).is_dir() else []
        raise UnknownModelError(f"no model named {name!r} in {model_dir}; available: "
                                f"{', '.join(available) or 'none'}") from None
    key = (st.st_mtime, st.st_size)
    with _LOCK:
        cached = _CACHE.get(name)
        if cached is not None and cached[0] == key:
            return cached[1]
        model = load_model(path, name=name)
        _CACHE[name] = (key, model)
        return model


def preload(model_dir: Path) -> dict[str, str]:
    """Load every model in ``model_dir``; return ``{name: "ok" | error message}``."""
    report: dict[str, str] = {}
    folder = Path(model_dir)
    for path in sorted(folder.glob("*.npz")) if folder.is_dir() else []:
        try:
            model = get_model(folder, path.stem)
            report[path.stem] = f"ok ({model.n_vertices} vertices, {model.n_shape}+{model.n_colour} components)"
        except Exception as exc:  # a broken file must not stop the worker serving the others
            report[path.stem] = f"error: {exc}"
            log.error("cannot load model %s: %s", path, exc)
    return report


def preload_engine() -> dict[str, float]:
    """Import the fitting and output code and load the landmark detector now, in the worker.

    RQ forks a fresh work-horse for every job, so whatever a job imports or loads is thrown away
    when it ends: without this every fit would pay about a second of imports (numba, scipy,
    trimesh, the dlib models), and every photo-textured mesh its model's texture layout (the disc
    UVs and texel rasterisation, :func:`engine.output.prepare_bake`) and its mouth's cavity and neutral
    expression (:func:`engine.render.mouth_cavity`), made here once for the models loaded. Besides imports and file loads that layout is the only work; it is numpy and scipy's
    serial sparse solver, and starts no thread pool of its own before the fork.
    """
    import importlib
    import time

    seconds: dict[str, float] = {}
    for name in ("engine.fitting", "engine.output", "engine.landmarks"):
        t0 = time.perf_counter()
        try:
            importlib.import_module(name)
        except ImportError as exc:
            log.warning("cannot preload %s: %s", name, exc)
        seconds[name] = time.perf_counter() - t0
    t0 = time.perf_counter()
    try:
        from engine.landmarks import preload_models as preload_detector

        preload_detector()
    except Exception as exc:  # detection is optional (a request may bring its landmarks)
        log.warning("landmark detector not preloaded: %s", exc)
    seconds["landmark detector"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    try:
        from engine.output import prepare_bake

        for _, model in list(_CACHE.values()):
            prepare_bake(model)
    except Exception as exc:  # a job still makes its layout itself
        log.warning("texture layouts not prepared: %s", exc)
    seconds["texture layouts"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    try:
        from engine.render import mouth_cavity

        for _, model in list(_CACHE.values()):
            mouth_cavity(model)             # both are kept on the model object, which the fork inherits
            model.neutral_expression()
    except Exception as exc:  # a job still finds them itself
        log.warning("mouth cavities not prepared: %s", exc)
    seconds["mouth cavities"] = time.perf_counter() - t0
    return seconds


def loaded() -> list[str]:
    return sorted(_CACHE)

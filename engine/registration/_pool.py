"""Registering many scans: one registration object, a ``fork`` process pool, a progress bar."""

from __future__ import annotations

import multiprocessing as mp
from pathlib import Path
from typing import Any

from engine.io import load_scan

from ._base import RegisteredFace, Registration, write_registered

_WORKER: dict[str, Any] = {}


def _init_worker(registration, registered_dir, limit_threads=True):
    if limit_threads:
        # one BLAS thread per worker: the pool already uses the cores, and oversubscribed
        # OpenBLAS threads spin (measured: a third of the build's CPU time went to sys)
        try:
            from threadpoolctl import threadpool_limits

            _WORKER["thread_limit"] = threadpool_limits(1)
        except ImportError:
            pass
    _WORKER["registration"] = registration
    _WORKER["registered_dir"] = registered_dir


def _register_one(path: str):
    registration = _WORKER["registration"]
    try:
        face = registration.register(load_scan(path))
    except Exception as exc:  # reported by the parent, which decides whether to stop
        return Path(path).stem, f"{type(exc).__name__}: {exc}"
    if _WORKER["registered_dir"] is not None:
        write_registered(Path(_WORKER["registered_dir"]) / f"{face.name}.ply", face,
                         registration.triangles)
    return face.name, face


def register_scans(registration: Registration, paths, *, processes: int = 2,
                   registered_dir: str | Path | None = None,
                   progress: bool = True) -> tuple[dict[str, RegisteredFace], dict[str, str]]:
    """Register every scan of ``paths`` with a prepared ``registration``.

    Parameters
    ----------
    registration : Registration
        Already prepared (its topology fixed); it is pickled into each worker process.
    paths : sequence of path
        The scans' ``.ply`` files.
    processes : int
        Worker processes (1 = in this process).
    registered_dir : path, optional
        Also write every registered face there as ``<name>.ply`` (:func:`write_registered`).
    progress : bool
        Show a tqdm progress bar (on stderr).

    Returns
    -------
    faces : dict
        ``name -> RegisteredFace`` of the scans that registered.
    failures : dict
        ``name -> "ErrorType: message"`` of those whose registration raised.
    """
    from tqdm import tqdm

    results: dict[str, RegisteredFace] = {}
    failures: dict[str, str] = {}
    registered_dir = None if registered_dir is None else str(registered_dir)
    bar = tqdm(total=len(paths), desc=f"registering scans ({registration.name})", unit="scan",
               disable=not progress)
    str_paths = [str(p) for p in paths]
    try:
        if processes == 1:
            _init_worker(registration, registered_dir, limit_threads=False)
            for name, out in map(_register_one, str_paths):
                (results if isinstance(out, RegisteredFace) else failures)[name] = out
                bar.update()
        else:
            ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else mp.get_context()
            with ctx.Pool(processes, initializer=_init_worker, initargs=(registration, registered_dir)) as pool:
                for name, out in pool.imap(_register_one, str_paths):
                    (results if isinstance(out, RegisteredFace) else failures)[name] = out
                    bar.update()
    finally:
        bar.close()
    return results, failures


__all__ = ["register_scans"]

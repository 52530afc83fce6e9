"""Building a morphable model from prototype scans: registration → Procrustes → PCA.

>>> from engine.model.build import build_model
>>> model = build_model("../shared/data/scans", method="nricp")   # doctest: +SKIP
>>> model.save("models/nricp.npz")                                  # doctest: +SKIP

Two registrations bring the scans into one topology (see :mod:`._registration` for the
contract): ``"resample"``, the paper's feature-based patch resampling
(``engine.model.build._resample.PatchResampler``), and ``"nricp"``, the baseline non-rigid ICP
of a template (:class:`._nricp.NricpRegistration`). Registration runs in a process pool; then
each registered face's pose is removed by generalised Procrustes and shapes and colours go
through PCA (:mod:`._pca`).
"""

from __future__ import annotations

import datetime as _dt
import importlib
import multiprocessing as mp
import resource
import time
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from engine.io import list_scans, load_scan

from .._format import MorphableModel
from ._pca import generalised_procrustes, pca
from ._registration import RegisteredFace, Registration

LICENCE = "research use; derived from CC0-labelled 3DMM-Face-Sample scans"


class RegistrationUnavailable(RuntimeError):
    """The requested registration method's implementation cannot be imported."""


class _LazyRegistry(Mapping):
    """``name -> Registration class``; each class is imported only when asked for."""

    _where = {
        "resample": ("engine.model.build._resample", "PatchResampler"),
        "nricp": ("engine.model.build._nricp", "NricpRegistration"),
    }

    def __getitem__(self, name: str):
        if name not in self._where:
            raise KeyError(name)
        module_name, class_name = self._where[name]
        try:
            module = importlib.import_module(module_name)
            return getattr(module, class_name)
        except (ImportError, AttributeError) as exc:
            raise RegistrationUnavailable(
                f"registration method {name!r} is not available: {module_name}.{class_name} cannot "
                f"be imported ({exc}). Use another --method (one of {sorted(self._where)}) or "
                f"install the missing part.") from exc

    def __iter__(self):
        return iter(self._where)

    def __len__(self) -> int:
        return len(self._where)


#: The registration methods by name (imported lazily).
REGISTRATIONS: Mapping[str, type] = _LazyRegistry()


@dataclass
class BuildReport:
    """What :func:`build_model` measured and produced besides the model."""

    names: list[str]
    registered: list[RegisteredFace]
    aligned_shapes: np.ndarray          # (n, N, 3) after Procrustes, model frame
    seconds: float
    peak_memory_mb: float
    failures: dict[str, str] = field(default_factory=dict)

    @property
    def landmark_errors(self) -> np.ndarray:
        return np.array([r.landmark_error_mm for r in self.registered])


# ------------------------------------------------------------------ worker side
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


def write_registered(path: str | Path, face: RegisteredFace, triangles: np.ndarray) -> None:
    """Write a registered face (common topology, scan coordinates, vertex colours) as binary PLY."""
    import trimesh

    rgba = np.concatenate([np.round(np.clip(face.colours, 0, 1) * 255),
                           np.full((len(face.vertices), 1), 255)], 1).astype(np.uint8)
    mesh = trimesh.Trimesh(face.vertices, triangles, vertex_colors=rgba, process=False)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mesh.export(path, file_type="ply")


def _facefit_version() -> str:
    try:
        from importlib.metadata import version

        return version("facefit")
    except Exception:
        return "unknown"


def _peak_memory_mb(processes: int = 1) -> dict[str, float]:
    """Peak resident memory (MB): this process, its largest finished child, and an upper bound
    for the whole build (parent + ``processes`` × largest child), from ``resource.getrusage``."""
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux reports KiB
    child = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
    bound = own + (processes * child if processes > 1 else 0.0)
    return {"parent": round(own, 1), "largest_worker": round(child, 1), "total_upper_bound": round(bound, 1)}


def build_model(scan_dir: str | Path, *, method: str = "resample", n_components: int = 99,
                limit: int | None = None, registered_dir: str | Path | None = None,
                processes: int = 2, progress: bool = True, procrustes: str = "rigid",
                registration: Registration | None = None, return_report: bool = False,
                max_failure_fraction: float = 0.1):
    """Build a morphable model from the scans of a folder.

    Parameters
    ----------
    scan_dir : path
        Folder of ``scan_XXX.ply`` + ``scan_XXX.lmk.txt``.
    method : {"resample", "nricp"}
        Registration method (ignored when ``registration`` is given).
    n_components : int
        Shape and colour components to keep (at most ``n_scans − 1``).
    limit : int, optional
        Use only the first ``limit`` scans (sorted by name).
    registered_dir : path, optional
        Write every registered scan there as ``scan_XXX.ply`` (common topology, scan coordinates,
        vertex colours).
    processes : int
        Worker processes for registration (1 = in this process).
    progress : bool
        Show a tqdm progress bar (on stderr).
    procrustes : {"rigid", "similarity"}
        Pose removal before PCA (see :mod:`._pca` for why rigid is the default).
    registration : Registration, optional
        A ready registration object (its ``prepare`` is still called).
    return_report : bool
        Also return a :class:`BuildReport` (registered faces, aligned shapes, timings).
    max_failure_fraction : float
        Scans whose registration raises are skipped (and listed in the provenance) unless more
        than this fraction fail.

    Returns
    -------
    MorphableModel, or (MorphableModel, BuildReport) when ``return_report``.

    Raises
    ------
    RegistrationUnavailable
        ``method`` names a registration whose implementation is missing.
    FileNotFoundError
        ``scan_dir`` does not exist or holds no scans.
    """
    start = time.perf_counter()
    if n_components < 1:
        raise ValueError(f"n_components must be at least 1, got {n_components}")
    if processes < 1:
        raise ValueError(f"processes must be at least 1, got {processes}")
    if registration is None:
        if method not in REGISTRATIONS:
            raise ValueError(f"unknown registration method {method!r}; choose one of {sorted(REGISTRATIONS)}")
        registration = REGISTRATIONS[method]()
    method = registration.name
    paths = list_scans(scan_dir, limit=limit)
    if len(paths) < 2:
        raise ValueError(f"need at least 2 scans to build a model, {scan_dir} gives {len(paths)}")

    n_prepare = getattr(registration, "prepare_scans", 10)
    n_prepare = len(paths) if n_prepare is None else max(0, min(int(n_prepare), len(paths)))
    pick = np.unique(np.linspace(0, len(paths) - 1, n_prepare).round().astype(int)) if n_prepare else []
    if getattr(registration, "reference", False) is None:  # resample: reference face from all scans' landmarks
        registration.use_reference_landmark_files([p.with_suffix(".lmk.txt") for p in list_scans(scan_dir)])
    registration.prepare([load_scan(paths[i]) for i in pick])

    from tqdm import tqdm

    results: dict[str, RegisteredFace] = {}
    failures: dict[str, str] = {}
    registered_dir = None if registered_dir is None else str(registered_dir)
    bar = tqdm(total=len(paths), desc=f"registering scans ({method})", unit="scan", disable=not progress)
    str_paths = [str(p) for p in paths]
    try:
        if processes == 1:
            _init_worker(registration, registered_dir, limit_threads=False)
            outputs = map(_register_one, str_paths)
            for name, out in outputs:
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
    if failures:
        if len(failures) > max_failure_fraction * len(paths):
            first = next(iter(failures.items()))
            raise RuntimeError(f"registration ({method}) failed for {len(failures)} of {len(paths)} scans, "
                               f"e.g. {first[0]}: {first[1]}")
        warnings.warn(f"registration ({method}) failed for {sorted(failures)}; they are left out")
    names = [p.stem for p in paths if p.stem in results]
    faces = [results[n] for n in names]
    if len(faces) < 2:
        raise RuntimeError("fewer than 2 scans registered; cannot build a model")

    shapes = np.stack([f.vertices for f in faces])
    colours = np.stack([f.colours for f in faces])
    landmarks = np.asarray(registration.landmarks)
    aligned, procrustes_info = generalised_procrustes(shapes, landmarks, mode=procrustes)
    shape_pca = pca(aligned, n_components)
    colour_pca = pca(colours, n_components)
    seconds = time.perf_counter() - start
    memory = _peak_memory_mb(processes)
    peak = memory["total_upper_bound"]

    lm_err = np.array([f.landmark_error_mm for f in faces])
    params = registration.parameters() if hasattr(registration, "parameters") else {}
    provenance = {
        "method": method,
        "parameters": params,
        "n_components_requested": int(n_components),
        "procrustes": procrustes_info,
        "scan_count": len(faces),
        "scans": names,
        "source_folder": str(Path(scan_dir).resolve()),
        "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "facefit_version": _facefit_version(),
        "licence": LICENCE,
        "orthonormal": True,
        "shape_total_variance": shape_pca.total_variance,
        "colour_total_variance": colour_pca.total_variance,
        "registered_landmark_error_mm": {"mean": float(lm_err.mean()), "median": float(np.median(lm_err)),
                                         "max": float(lm_err.max())},
        "build_seconds": round(seconds, 2),
        "build_peak_memory_mb": peak,
        "build_memory_mb": memory,
        "build_processes": int(processes),
        "failures": failures,
        "frame": "origin at the centroid of the 51 inner landmarks; x subject's left, y up, z out of the face; mm",
    }
    model = MorphableModel(
        shape_mean=shape_pca.mean, shape_basis=shape_pca.basis, shape_std=shape_pca.std,
        colour_mean=np.clip(colour_pca.mean, 0.0, 1.0), colour_basis=colour_pca.basis,
        colour_std=colour_pca.std, triangles=registration.triangles, landmarks=landmarks,
        uv=getattr(registration, "uv", None), provenance=provenance, name=f"{method}")
    if return_report:
        report = BuildReport(names=names, registered=faces, aligned_shapes=aligned, seconds=seconds,
                             peak_memory_mb=peak, failures=failures)
        return model, report
    return model


__all__ = ["build_model", "REGISTRATIONS", "RegistrationUnavailable", "BuildReport", "RegisteredFace",
           "Registration", "write_registered", "LICENCE"]

"""Building a morphable model from prototype scans: registration → Procrustes → PCA.

>>> from engine.model import build_model
>>> model = build_model("../shared/data/scans", method="nricp")   # doctest: +SKIP
>>> model.save("models/nricp.npz")                                  # doctest: +SKIP

Registration (:mod:`engine.registration`: ``"resample"``, the paper's patch resampling, or
``"nricp"``, the baseline non-rigid ICP of a template) brings the scans into one topology in a
process pool; then each registered face's pose is removed by generalised Procrustes
(:mod:`._procrustes`) and shapes and colours go through PCA (:mod:`._pca`).
"""

from __future__ import annotations

import datetime as _dt
import resource
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from engine._version import facefit_version
from engine.io import list_scans, load_scan
from engine.registration import REGISTRATIONS, RegisteredFace, Registration, register_scans

from ._format import MorphableModel
from ._neutralise import lip_gap_per_sigma, lip_gaps
from ._pca import PRIORS, PcaResult, pca
from ._procrustes import generalised_procrustes

LICENCE = "research use; derived from CC0-labelled 3DMM-Face-Sample scans"
#: What the identity is built from: the scans with their expressions removed, or as they were scanned.
IDENTITIES = ("auto", "neutral", "as-scanned")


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
                max_failure_fraction: float = 0.1, expressions: str = "auto",
                n_expression: int | None = None, ict_dir: str | Path | None = None, prior: str = "sample",
                identity: str = "auto"):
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
        Pose removal before PCA (see :mod:`._procrustes` for why rigid is the default).
    registration : Registration, optional
        A ready registration object (its ``prepare`` is still called).
    return_report : bool
        Also return a :class:`BuildReport` (registered faces, aligned shapes, timings).
    max_failure_fraction : float
        Scans whose registration raises are skipped (and listed in the provenance) unless more
        than this fraction fail.
    expressions : {"auto", "ict", "none"}
        Add the ICT-FaceKit expression space (:func:`engine.model.add_ict_expressions`): ``"ict"``
        (fails without the ICT folder), ``"none"``, or ``"auto"`` = ``"ict"`` when the folder exists.
    n_expression : int, optional
        Expression components (default :data:`engine.model._expressions.DEFAULT_COMPONENTS`).
    ict_dir : path, optional
        ICT-FaceKit folder (default ``<shared>/models/ict-facekit``).
    prior : {"sample", "out-of-sample"}
        Each component's standard deviation: the scans' own spread, or a held-out scan's
        (leave-one-out, :func:`engine.model._pca.out_of_sample_variance`): the prior of a face the model
        has not seen.
    identity : {"auto", "neutral", "as-scanned"}
        ``"neutral"``: every scan's expression is estimated in the expression space and removed before
        Procrustes and PCA (:mod:`._neutralise`), so that the identity components describe identity and
        the mean face is at rest; needs the expression space. ``"as-scanned"``: the scans as they are.
        ``"auto"``: ``"neutral"`` with an expression space, else ``"as-scanned"``.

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
    if expressions not in ("auto", "ict", "none"):
        raise ValueError(f"expressions must be 'auto', 'ict' or 'none', got {expressions!r}")
    if expressions == "ict" and not _ict_available(ict_dir):
        raise FileNotFoundError(f"--expressions ict: no ICT-FaceKit arrays at {_ict_folder(ict_dir)}")
    if n_components < 1:
        raise ValueError(f"n_components must be at least 1, got {n_components}")
    if identity not in IDENTITIES:
        raise ValueError(f"identity must be one of {IDENTITIES}, got {identity!r}")
    if prior not in PRIORS:
        raise ValueError(f"prior must be one of {PRIORS}, got {prior!r}")
    if processes < 1:
        raise ValueError(f"processes must be at least 1, got {processes}")
    if registration is None:
        if method not in REGISTRATIONS:
            raise ValueError(f"unknown registration method {method!r}; choose one of {sorted(REGISTRATIONS)}")
        registration = REGISTRATIONS[method]()
    paths = list_scans(scan_dir, limit=limit)
    if len(paths) < 2:
        raise ValueError(f"need at least 2 scans to build a model, {scan_dir} gives {len(paths)}")
    _prepare(registration, paths, scan_dir)
    results, failures = register_scans(registration, paths, processes=processes,
                                       registered_dir=registered_dir, progress=progress)
    _check_failures(registration.name, failures, len(paths), max_failure_fraction)
    names = [p.stem for p in paths if p.stem in results]
    faces = [results[n] for n in names]
    if len(faces) < 2:
        raise RuntimeError("fewer than 2 scans registered; cannot build a model")

    from ._expressions import DEFAULT_COMPONENTS, add_ict_expressions, neutralise_scans

    landmarks = np.asarray(registration.landmarks)
    template_ids = getattr(registration, "template_ids", None)
    n_expression = DEFAULT_COMPONENTS if n_expression is None else n_expression
    with_expressions = expressions == "ict" or (expressions == "auto" and _ict_available(ict_dir))
    if identity == "neutral" and not with_expressions:
        raise ValueError("identity='neutral' needs the ICT-FaceKit expression space (expressions='ict'); "
                         "use identity='as-scanned' without it")
    identity = ("neutral" if with_expressions else "as-scanned") if identity == "auto" else identity
    shapes = np.stack([f.vertices for f in faces])
    aligned, procrustes_info = generalised_procrustes(shapes, landmarks, mode=procrustes)
    shape_pca = pca(aligned, n_components, prior=prior)
    colour_pca = pca(np.stack([f.colours for f in faces]), n_components, prior=prior)
    neutralised = None
    if identity == "neutral":
        # the scans' expressions, estimated in the expression space of the model as scanned, removed,
        # and the neutral faces through Procrustes and PCA again (_neutralise)
        first = _model(registration, shape_pca, colour_pca, landmarks,
                       {"method": registration.name, "parameters": _parameters(registration)})
        neutral, neutralised = neutralise_scans(first, aligned, ict_dir, template_ids=template_ids,
                                                n_expression=n_expression)
        neutralised["as_scanned_lip_gap_per_sigma_mm"] = np.round(lip_gap_per_sigma(
            shape_pca.basis, shape_pca.std, landmarks), 3).tolist()
        aligned, procrustes_info = generalised_procrustes(neutral, landmarks, mode=procrustes)
        shape_pca = pca(aligned, n_components, prior=prior)
    seconds = time.perf_counter() - start
    memory = _peak_memory_mb(processes)
    provenance = _provenance(registration, scan_dir, names, faces, failures, shape_pca, colour_pca,
                             n_components=n_components, procrustes=procrustes_info, seconds=seconds,
                             memory=memory, processes=processes)
    provenance["identity"] = _identity_record(identity, neutralised, shape_pca, landmarks)
    model = _model(registration, shape_pca, colour_pca, landmarks, provenance)
    if with_expressions:
        # the NICP registration knows its crop's vertex map; the resampler's vertices need the surface transfer
        model = add_ict_expressions(model, ict_dir, template_ids=template_ids, n_components=n_expression)
        model.provenance["build_seconds"] = round(time.perf_counter() - start, 2)
    else:
        model.provenance["expressions"] = {"source": "none"}
    if return_report:
        report = BuildReport(names=names, registered=faces, aligned_shapes=aligned, seconds=seconds,
                             peak_memory_mb=memory["total_upper_bound"], failures=failures)
        return model, report
    return model


def _ict_folder(ict_dir) -> Path:
    from engine._paths import shared_dir

    return Path(ict_dir) if ict_dir is not None else shared_dir() / "models" / "ict-facekit"


def _ict_available(ict_dir) -> bool:
    return (_ict_folder(ict_dir) / "ict_face_light.npz").is_file()


def _prepare(registration: Registration, paths: list[Path], scan_dir) -> None:
    """Let ``registration`` fix its topology on a few of ``paths`` spread over the set."""
    n_prepare = getattr(registration, "prepare_scans", 10)
    n_prepare = len(paths) if n_prepare is None else max(0, min(int(n_prepare), len(paths)))
    pick = np.unique(np.linspace(0, len(paths) - 1, n_prepare).round().astype(int)) if n_prepare else []
    if getattr(registration, "reference", False) is None:  # resample: reference face from all scans' landmarks
        registration.use_reference_landmark_files([p.with_suffix(".lmk.txt") for p in list_scans(scan_dir)])
    registration.prepare([load_scan(paths[i]) for i in pick])


def _check_failures(method: str, failures: dict[str, str], n_scans: int, max_fraction: float) -> None:
    """Stop the build if more than ``max_fraction`` of the scans failed to register, else warn."""
    if not failures:
        return
    if len(failures) > max_fraction * n_scans:
        first = next(iter(failures.items()))
        raise RuntimeError(f"registration ({method}) failed for {len(failures)} of {n_scans} scans, "
                           f"e.g. {first[0]}: {first[1]}")
    warnings.warn(f"registration ({method}) failed for {sorted(failures)}; they are left out")


def _parameters(registration: Registration) -> dict:
    return registration.parameters() if hasattr(registration, "parameters") else {}


def _model(registration: Registration, shape_pca: PcaResult, colour_pca: PcaResult, landmarks,
           provenance: dict) -> MorphableModel:
    """The morphable model of the two PCAs on ``registration``'s topology."""
    return MorphableModel(
        shape_mean=shape_pca.mean, shape_basis=shape_pca.basis, shape_std=shape_pca.std,
        colour_mean=np.clip(colour_pca.mean, 0.0, 1.0), colour_basis=colour_pca.basis,
        colour_std=colour_pca.std, triangles=registration.triangles, landmarks=landmarks,
        uv=getattr(registration, "uv", None), provenance=provenance, name=f"{registration.name}")


def _identity_record(identity: str, neutralised: dict | None, shape_pca: PcaResult, landmarks) -> dict:
    """The provenance's ``identity`` record: how the identity was made and how much it still opens the lips."""
    record = {"source": identity,
              "lip_gap_per_sigma_mm": np.round(lip_gap_per_sigma(shape_pca.basis, shape_pca.std,
                                                                  landmarks), 3).tolist(),
              "mean_lip_gaps_mm": np.round(lip_gaps(shape_pca.mean, landmarks), 3).tolist()}
    if neutralised is not None:
        record["neutralised"] = neutralised
    return record


def _std_ratio(result: PcaResult) -> list[float]:
    ratio = np.divide(result.std, result.sample_std, out=np.ones_like(result.std), where=result.sample_std > 0)
    return np.round(ratio, 4).tolist()


def _provenance(registration: Registration, scan_dir, names: list[str], faces: list[RegisteredFace],
                failures: dict[str, str], shape_pca: PcaResult, colour_pca: PcaResult, *, n_components: int,
                procrustes: dict, seconds: float, memory: dict[str, float], processes: int) -> dict:
    """The model file's ``provenance`` record of a build (``docs/model.md`` lists the keys)."""
    lm_err = np.array([f.landmark_error_mm for f in faces])
    params = _parameters(registration)
    return {
        "method": registration.name,
        "parameters": params,
        "n_components_requested": int(n_components),
        "procrustes": procrustes,
        "scan_count": len(faces),
        "scans": names,
        "source_folder": str(Path(scan_dir).resolve()),
        "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "facefit_version": facefit_version(),
        "licence": LICENCE,
        "orthonormal": True,
        "shape_total_variance": shape_pca.total_variance,
        "colour_total_variance": colour_pca.total_variance,
        # the prior's std over the scans' own, per rank: what holding a scan out changes
        "prior": {"std": shape_pca.prior, "shape_ratio": _std_ratio(shape_pca), "colour_ratio": _std_ratio(colour_pca)},
        "registered_landmark_error_mm": {"mean": float(lm_err.mean()), "median": float(np.median(lm_err)),
                                         "max": float(lm_err.max())},
        "build_seconds": round(seconds, 2),
        "build_peak_memory_mb": memory["total_upper_bound"],
        "build_memory_mb": memory,
        "build_processes": int(processes),
        "failures": failures,
        "frame": "origin at the centroid of the 51 inner landmarks; x subject's left, y up, z out of the face; mm",
    }


__all__ = ["build_model", "BuildReport", "LICENCE", "IDENTITIES"]

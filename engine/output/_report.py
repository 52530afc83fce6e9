"""The JSON report of a fit (``report.json``): every number a user or a benchmark needs."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .._version import facefit_version
from ..landmarks import DETECTOR

#: Schema version of the report; bump when a key changes meaning or disappears.
REPORT_VERSION = 1

#: The top-level keys of :func:`make_report`, in order, with what they hold (docs/outputs.md).
REPORT_KEYS = {
    "report_version": "schema version of this report (int)",
    "facefit_version": "version of the facefit package that made it",
    "method": "optimiser: 'ga' (the paper's improved GA) or 'sgd' (Blanz & Vetter stochastic gradient descent)",
    "energy": "final objective value E (colour term + priors + landmark term)",
    "energy_history": "best E per GA generation or per SGD iteration (list)",
    "history": "the optimiser's per-generation / per-iteration records (dict of lists: GA best, mean, pc, pm, "
               "correlation; SGD energy, step scale)",
    "evaluations": "objective evaluations (population members or SGD batches) used",
    "seconds": "wall time of the fit (s)",
    "timings": "wall time per pipeline step (dict, s: landmarks, pose, objective, light, optimise, total, ...)",
    "stopped": "true when the callback stopped the run early",
    "options": "the fit options used (dict)",
    "alpha": "shape coefficients, in standard deviations of the model's components (list of K)",
    "expression": "{name: coefficient} of the fitted expression components (σ units; {} without an "
                  "expression space)",
    "beta": "colour coefficients, in standard deviations (list of L)",
    "camera": "R (3x3, object to camera), t (mm), focal (px), cx, cy (px), width, height; OpenCV axes; "
              "focal_source: 'given' | 'exif:<tag>' | 'prior' (estimated under the focal prior) | 'default'",
    "parameters": "every fitted pose/light parameter by name (dict, from FitResult.parameters; {} if absent)",
    "light": "direction (camera space, towards the light), ambient, diffuse (RGB), specular, shininess, gain, "
             "offset (RGB), contrast",
    "noise": "the photo term's noise estimate at the start: sigma2 (per channel), length_px, n_eff, area_px, "
             "and lambda, the weight of the priors and landmark terms relative to the photo term (MAP); "
             "'updates': the noise measured again (EM), first at the start's solved colour ('after': "
             "'initial colour'), then before every later stage (the first photo's; 'photos' has each one's)",
    "landmarks3d": "68 x 3 iBUG landmark positions on the fitted mesh, model (mesh) coordinates, mm",
    "landmarks2d": "{'input': 68 x 2 landmarks the fit used (0-based px) or null, 'fitted': 68 x 2 projections "
                   "of landmarks3d, 'source': 'given' | 'detected' (FitResult.landmarks_source) | 'none' "
                   "(photo only), 'detector': name, models and licence of the detector when detected, else null, "
                   "'convention': '2d' (jaw on the contour) | '3d' | null, 'vertices': the 68 "
                   "model vertex ids the landmarks were tied to}",
    "landmark_residuals_px": "{'per_point': 68 distances fitted-input (px) or null, 'mean', 'median', 'max'}",
    "mesh": "{'vertices', 'triangles', 'units': 'mm', 'glb_units': 'metres'}",
    "model": "provenance of the morphable model: name, method, licence, vertices, shape/colour components",
    "photos": "one entry per photo, in order (the first is the one camera, light, landmarks above describe): "
              "index (1-based), name, overlay (its overlay's file name), camera, light, parameters, expression, "
              "landmarks2d, landmark_residuals_px, focal_source, noise, energy, energy_parts, "
              "identity_excess_nats (several photos: the identity check's excess per shared coefficient), outlier, "
              "faces (detected landmarks: count, box_used, boxes [left, top, right, bottom] px largest first, "
              "scores, detector; null for given landmarks or none), "
              "identity (the identity check's decision: 'same' | 'doubtful' | 'left_out' | 'not_checked', its "
              "statistic ratio = D / E0, cut, strong, nats, expected_nats, compared_with)",
    "warnings": "what the user should know about the fit (list of str; e.g. a photo where several faces were found, "
                "a photo that may show somebody else)",
    "consistency": "photos of one moment: their comparison ('consistency': per pair compared: photos, points, "
                   "lambda, blocks, energy, energy_at_fit) and 'shared_albedo' (per pair: blocks, noise, each "
                   "photo's mean weight, weight_min, share_of_points_below_half); {} otherwise",
}


def to_jsonable(value: Any) -> Any:
    """Convert numpy arrays/scalars, dataclass-like objects and non-finite floats (→ None) for JSON."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        f = float(value)
        return f if math.isfinite(f) else None
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.ndarray):
        if value.dtype.kind in "fc":
            arr = value.astype(np.float64)
            if np.isfinite(arr).all():
                return arr.tolist()
            return to_jsonable(arr.tolist())
        return value.tolist()
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if hasattr(value, "to_dict"):
        return to_jsonable(value.to_dict())
    if hasattr(value, "__dataclass_fields__"):
        from dataclasses import asdict

        return to_jsonable(asdict(value))
    return str(value)


def _camera_dict(camera) -> dict:
    if hasattr(camera, "to_dict"):
        return to_jsonable(camera.to_dict())
    keys = ("R", "t", "focal", "cx", "cy", "width", "height")
    return {k: to_jsonable(getattr(camera, k, None)) for k in keys}


def make_report(result, model) -> dict:
    """A JSON-serialisable summary of a fit; keys are listed in :data:`REPORT_KEYS`.

    Parameters
    ----------
    result : FitResult
    model : MorphableModel

    Returns
    -------
    dict
        Plain Python types only (``json.dumps`` works without a ``default``); NaN and infinite
        values become ``None``.
    """
    vertices = np.asarray(result.vertices, dtype=np.float64)
    lm_vertices = getattr(result, "landmark_vertices", None)
    lm_vertices = np.asarray(model.landmarks if lm_vertices is None else lm_vertices)
    landmarks3d = vertices[lm_vertices]
    fitted2d = getattr(result, "landmarks2d_fitted", None)
    if fitted2d is None and getattr(result, "camera", None) is not None:
        fitted2d = result.camera.project(landmarks3d) if hasattr(result.camera, "project") else None
    input2d = getattr(result, "landmarks2d_input", None)
    residuals = getattr(result, "landmark_residuals_px", None)
    if residuals is None and input2d is not None and fitted2d is not None:
        residuals = np.linalg.norm(np.asarray(fitted2d) - np.asarray(input2d), axis=1)
    options = getattr(result, "options", None) or {}
    source = getattr(result, "landmarks_source", None)
    if source is None:
        source = "none" if input2d is None else None   # landmarks of unknown origin
    energy_history = getattr(result, "energy_history", None)
    report = {
        "report_version": REPORT_VERSION,
        "facefit_version": facefit_version(),
        "method": getattr(result, "method", None),
        "energy": getattr(result, "energy", None),
        "energy_history": energy_history if energy_history is not None else [],
        "history": getattr(result, "history", None) or {},
        "evaluations": getattr(result, "evaluations", None),
        "seconds": getattr(result, "seconds", None),
        "timings": getattr(result, "timings", None) or {},
        "stopped": bool(getattr(result, "stopped", False)),
        "options": options,
        "alpha": getattr(result, "alpha", None),
        "expression": dict(zip(getattr(result, "expression_names", ()) or (),
                               np.asarray(getattr(result, "expression", ()), np.float64).tolist())),
        "beta": getattr(result, "beta", None),
        "camera": {**_camera_dict(result.camera), "focal_source": getattr(result, "focal_source", None)},
        "parameters": getattr(result, "parameters", None) or {},
        "light": to_jsonable(getattr(result, "light", None)),
        "noise": to_jsonable(getattr(result, "noise", None) or {}),
        "landmarks3d": landmarks3d,
        "landmarks2d": {"input": input2d, "fitted": fitted2d, "source": source,
                        "convention": getattr(result, "landmark_convention", None), "vertices": lm_vertices,
                        "detector": DETECTOR if source == "detected" else None},
        "landmark_residuals_px": {
            "per_point": residuals,
            "mean": float(np.mean(residuals)) if residuals is not None else None,
            "median": float(np.median(residuals)) if residuals is not None else None,
            "max": float(np.max(residuals)) if residuals is not None else None,
        },
        "mesh": {"vertices": int(len(vertices)), "triangles": int(len(model.triangles)), "units": "mm",
                 "glb_units": "metres"},
        "model": _model_provenance(model),
        "photos": [_photo_section(v) for v in getattr(result, "views", None) or []],
        "warnings": list(getattr(result, "warnings", None) or []),
        "consistency": getattr(result, "consistency", None) or {},
    }
    return to_jsonable(report)


def _residual_stats(res) -> dict:
    res = None if res is None else np.asarray(res, np.float64)
    finite = res is not None and bool(np.isfinite(res).any())
    return {"per_point": res if finite else None, "mean": float(np.nanmean(res)) if finite else None,
            "median": float(np.nanmedian(res)) if finite else None, "max": float(np.nanmax(res)) if finite else None}


def _photo_section(v) -> dict:
    """One photo's part of the report (:class:`engine.fitting.PhotoFit`)."""
    return {"index": v.index + 1, "name": v.name, "overlay": "overlay.png" if v.index == 0 else f"overlay_{v.index + 1}.png",
            "camera": _camera_dict(v.camera), "light": to_jsonable(v.light), "parameters": v.parameters,
            "expression": v.expression,
            "landmarks2d": {"input": v.landmarks2d_input, "fitted": v.landmarks2d_fitted,
                            "source": v.landmarks_source or "none",
                            "detector": DETECTOR if v.landmarks_source == "detected" else None},
            "landmark_residuals_px": _residual_stats(v.landmark_residuals_px), "focal_source": v.focal_source,
            "noise": v.noise, "energy": v.energy, "energy_parts": v.energy_parts,
            "identity_excess_nats": v.score, "outlier": v.outlier, "faces": getattr(v, "faces", None),
            "identity": dict(v.identity)}


def _model_provenance(model) -> dict:
    prov = dict(getattr(model, "provenance", None) or {})
    out = {
        "name": getattr(model, "name", "model"),
        "method": prov.get("method", "unknown"),
        "licence": prov.get("licence", "unknown"),
        "vertices": int(model.shape_mean.shape[0]) if hasattr(model, "shape_mean") else None,
        "shape_components": int(getattr(model, "n_shape", 0)),
        "colour_components": int(getattr(model, "n_colour", 0)),
    }
    # Small provenance entries (sources, parameters) are kept; large arrays are not copied into a report.
    extra = {k: v for k, v in prov.items() if k not in ("method", "licence") and not isinstance(v, np.ndarray)}
    if extra:
        out["provenance"] = extra
    return out


__all__ = ["make_report", "REPORT_KEYS", "REPORT_VERSION", "to_jsonable", "facefit_version"]

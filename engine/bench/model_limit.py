"""The representation limit of a model: each ground truth projected onto it in 3D, with and without
its expression space.

    python -m engine.bench.model_limit --models models/default.npz models/resample.npz \\
        [--sets xpop james dev] [--limit N] [--conditions frontal expressive] [--regularisation 1]
        [--iterations 20] [--out bench/results/model_limit.json]

For every ground truth (``xpop``: one per photo, the expression changes the surface; ``james``: the
scan cropped to 95 mm around the nose tip; ``dev``: one per face), the model is fitted to the
surface (cropped like the ground truth) by :func:`engine.bench.model_quality.fit_to_surface`
(landmark similarity, then 20 rounds of closest points + regularised least squares, 1 mm² per σ²;
6 rounds, the model_quality default, stop about 0.1 mm short on james) with identity alone and with identity +
expression, and scored with the shared metric (:func:`engine.metrics.scan_to_mesh_error`). Also
the mean face (no fit); with ``--landmarks3d SD`` also the model fitted to each ground truth's exact 3D
landmarks alone (all 68, and the 51 without the jaw; noise s.d. ``SD`` mm against the prior): the best a
landmark-only fit could do. Prints one markdown table per model (mean error per set/condition, mm) and
writes the per-ground-truth figures as JSON.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from engine._paths import PROJECT_DIR
from engine.bench._sets import GroundTruth, load_set
from engine.bench.model_quality import fit_to_surface
from engine.metrics import umeyama
from engine.model import load_model


def ground_truths(sets, limit=None, conditions=None):
    """One entry per distinct ground truth: (set, condition, photo) with the photo naming it."""
    seen, out = set(), []
    for name in sets:
        for photo in load_set(name, limit=limit):
            if conditions and name == "xpop" and photo.condition not in conditions:
                continue
            key = (str(photo.gt_mesh), photo.crop)
            if key in seen:
                continue
            seen.add(key)
            condition = photo.condition if name == "xpop" else "all"
            out.append((name, condition, photo))
    return out


def fit_to_landmarks(model, landmarks3d: np.ndarray, ids, sd_mm: float, rounds: int = 10) -> np.ndarray:
    """The model fitted to 3D landmarks alone: alternately the similarity model → ground truth and the
    regularised least-squares identity (+ expression) whose landmark vertices ``ids`` (indices into the
    68) meet them, each with noise ``sd_mm`` against the N(0, 1) prior. Returns the face in model
    coordinates: the best a fit that only knew the landmarks, exactly, could do."""
    lm = np.asarray(model.landmarks)[list(ids)]
    blocks = [(model.shape_basis[:, lm] * model.shape_std[:, None, None]).reshape(model.n_shape, -1).T]
    if model.has_expressions:
        blocks.append((model.expression_basis[:, lm] * model.expression_std[:, None, None])
                      .reshape(model.n_expression, -1).T)
    B = np.hstack(blocks).astype(np.float64)
    mu = model.shape_mean[lm].astype(np.float64).ravel()
    target = np.asarray(landmarks3d, np.float64)[list(ids)]
    c = np.zeros(B.shape[1])
    for _ in range(rounds):
        s, r, t = umeyama(target, (mu + B @ c).reshape(-1, 3))      # ground truth → model frame
        y = (s * target @ r.T + t).ravel()
        c = np.linalg.solve(B.T @ B + (sd_mm * s) ** 2 * np.eye(B.shape[1]), B.T @ (y - mu))
    expression = c[model.n_shape:] if model.has_expressions else None
    return model.shape(c[:model.n_shape], expression).astype(np.float64)


def evaluate(model, entries, gt: GroundTruth, iterations: int = 20, regularisation: float = 1.0,
             landmark_sd: float | None = None) -> list[dict]:
    from engine.bench._sets import CROP_RADIUS_MM, NOSE_TIP
    from engine.io import load_scan

    rows = []
    for set_name, condition, photo in entries:
        scan = load_scan(photo.gt_mesh)
        verts, lm = gt.get(photo)
        tri = np.asarray(scan.faces, np.int64)
        if photo.crop:  # fit the surface the metric scores: the scan reaches past the face
            keep = np.linalg.norm(scan.vertices - lm[NOSE_TIP], axis=1) <= CROP_RADIUS_MM
            tri = tri[np.all(keep[tri], axis=1)]
        row = {"set": set_name, "condition": condition, "gt": photo.gt_mesh.name}
        mean = model.shape().astype(np.float64)
        row["mean_face"] = gt.error(model, mean, photo).mean
        for label, expr in (("identity", False), ("identity+expression", True)):
            if expr and not model.has_expressions:
                continue
            t = time.perf_counter()
            x = fit_to_surface(model, np.asarray(scan.vertices, np.float64), tri, lm, expressions=expr,
                               iterations=iterations, regularisation=regularisation)
            row[f"{label}_seconds"] = round(time.perf_counter() - t, 2)
            row[label] = gt.error(model, x, photo).mean
        if landmark_sd is not None:   # what exact 3D landmarks alone give (the jaw's are on the outline in 2D)
            for label, ids in (("landmarks 3D (68)", range(68)), ("landmarks 3D (51, no jaw)", range(17, 68))):
                row[label] = gt.error(model, fit_to_landmarks(model, lm, ids, landmark_sd), photo).mean
        rows.append(row)
        print(json.dumps({k: (round(v, 3) if isinstance(v, float) else v) for k, v in row.items()}), flush=True)
    return rows


def markdown(name: str, rows: list[dict]) -> str:
    groups = []
    for r in rows:
        g = (r["set"], r["condition"])
        if g not in groups:
            groups.append(g)
    cols = [c for c in ("mean_face", "identity", "identity+expression", "landmarks 3D (68)",
                        "landmarks 3D (51, no jaw)") if any(c in r for r in rows)]
    lines = [f"| {name} | " + " | ".join(f"{s} {c}" if c != "all" else s for s, c in groups) + " |",
             "|---|" + "---|" * len(groups)]
    for c in cols:
        cells = []
        for g in groups:
            vals = [r[c] for r in rows if (r["set"], r["condition"]) == g and c in r]
            cells.append(f"{np.mean(vals):.3f}" if vals else "—")
        lines.append(f"| {c} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m engine.bench.model_limit", description=__doc__.split("\n")[0])
    p.add_argument("--models", nargs="+", default=["models/default.npz"])
    p.add_argument("--sets", nargs="+", default=["xpop", "james", "dev"])
    p.add_argument("--limit", type=int, default=None, help="first N faces of each set")
    p.add_argument("--iterations", type=int, default=20, help="closest-point rounds per fit (default 20)")
    p.add_argument("--regularisation", type=float, default=1.0, help="mm² per σ² (default 1, as model_quality)")
    p.add_argument("--conditions", nargs="+", help="xpop conditions to keep (default all)")
    p.add_argument("--landmarks3d", type=float, default=None, metavar="SD_MM",
                   help="also fit each ground truth's exact 3D landmarks alone, with this noise s.d. (mm)")
    p.add_argument("--out", default=str(PROJECT_DIR / "bench" / "results" / "model_limit.json"))
    args = p.parse_args(argv)
    entries = ground_truths(args.sets, args.limit, args.conditions)
    gt = GroundTruth()
    results = {}
    for path in args.models:
        model = load_model(path)
        results[model.name] = evaluate(model, entries, gt, args.iterations, args.regularisation, args.landmarks3d)
        print(markdown(model.name, results[model.name]), flush=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(results, indent=1))
    for name, rows in results.items():
        print(markdown(name, rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

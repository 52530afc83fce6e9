"""Model quality: compactness, generalisation, specificity, mean-face error (resampling vs NICP).

    python -m engine.bench.model_quality --models models/default.npz models/nricp.npz \\
        [--registered out/registered_resample out/registered_nricp] [--samples 1000]
    python -m engine.bench.model_quality --merge bench/results/a.json bench/results/b.json

* **compactness** — fraction of the training variance explained by the first k components
  (k = 1, 5, 10, 20, 50, 99), from the model's ``shape_total_variance``;
* **generalisation** — each of the 12 ``benchmark/dev`` ground-truth faces (never in the
  training set) is fitted by the model: similarity alignment from the ground truth's 3D
  landmarks, then a few rounds of closest points on the ground-truth surface + regularised
  least-squares coefficients (:meth:`MorphableModel.project`) + similarity re-estimate; the fitted
  face is scored with the benchmark metric (:func:`engine.metrics.scan_to_mesh_error`, mm);
* **specificity** — random faces from the prior (``--samples``, truncated at 3σ): mean vertex
  distance to the nearest training face after rigid alignment (mm); needs the registered
  training faces (``facefit model build ... --registered-dir DIR``);
* **generalisation, identity + expression** — the same with the expression space fitted jointly
  (models with one): the fair measure for a neutral identity, which leaves a face's expression to it;
* **identity** — the largest inner-lip gap change per σ of an identity component, how many exceed
  0.5 mm/σ, and the mean face's lip gap (:mod:`engine.model._neutralise`);
* **mean face error** — the model's mean face against each ground truth, same metric (the shared
  README gives about 1.14 mm for the mean of the 180 scans: a check of the metric);
* registered-landmark error, build time and peak memory, from the model's provenance.

Prints one markdown table (a column per model) and writes ``bench/results/model_quality.json``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from engine._paths import PROJECT_DIR, shared_dir
from engine.io import read_landmarks3d
from engine.metrics import SurfaceQuery, scan_to_mesh_error, umeyama
from engine.model import MorphableModel

COMPACTNESS_KS = (1, 5, 10, 20, 50, 99)


def load_gt_faces(bench_dir: Path) -> list[dict]:
    """The ground-truth faces of a benchmark folder: name, vertices, triangles, 68 landmarks."""
    import trimesh

    faces = []
    for path in sorted(bench_dir.glob("face_*_gt.ply")):
        mesh = trimesh.load(path, process=False, force="mesh")
        faces.append({"name": path.name[: -len("_gt.ply")],
                      "vertices": np.asarray(mesh.vertices, np.float64),
                      "triangles": np.asarray(mesh.faces, np.int64),
                      "landmarks": read_landmarks3d(path.with_name(path.name.replace(".ply", ".lmk.txt")))})
    if not faces:
        raise FileNotFoundError(f"no face_*_gt.ply in {bench_dir}")
    return faces


def fit_to_surface(model: MorphableModel, gt_vertices: np.ndarray, gt_triangles: np.ndarray,
                   gt_landmarks: np.ndarray, *, iterations: int = 6, regularisation: float = 1.0,
                   max_distance: float = 10.0, query: SurfaceQuery | None = None,
                   expressions: bool = False) -> np.ndarray:
    """Fit ``model`` to a surface; returns the fitted face in model coordinates ``(N, 3)``.

    Alternates (1) the similarity model → ground truth (from the 68 landmarks first, then from the
    accepted closest-point pairs), (2) for every model vertex the closest point on the ground-truth
    surface (rejected if farther than ``max_distance`` mm or on the ground truth's boundary; a
    rejected vertex keeps its current position as its target), and (3) regularised least-squares
    coefficients (:meth:`MorphableModel.project`, ``regularisation`` in mm² per σ², or one value per
    iteration; with ``expressions``, identity and expression jointly by
    :meth:`MorphableModel.project_shape_expression`).
    """
    from engine.io import Scan
    from engine.registration import ScanSurface

    surface = ScanSurface(Scan("gt", gt_vertices, gt_triangles, np.zeros_like(gt_vertices), gt_landmarks),
                           query=query)
    alpha = np.zeros(model.n_shape)
    x = model.shape(alpha).astype(np.float64)
    s, r, t = umeyama(x[model.landmarks], gt_landmarks)
    schedule = np.broadcast_to(np.asarray(regularisation, np.float64), (iterations,))
    for it in range(iterations):
        regularisation = float(schedule[it])
        y = s * x @ r.T + t
        closest, dist, _, on_boundary, _, _ = surface.closest(y)
        valid = (dist < max_distance) & ~on_boundary
        target = np.where(valid[:, None], ((closest - t) @ r) / s, x)
        if expressions:
            alpha, expression = model.project_shape_expression(target, regularisation=regularisation)
            x = model.shape(alpha, expression).astype(np.float64)
        else:
            alpha, _ = model.project(target, regularisation=regularisation)
            x = model.shape(alpha).astype(np.float64)
        if valid.sum() > 100:
            s, r, t = umeyama(x[valid], closest[valid])
    return x


def compactness(model: MorphableModel, ks=COMPACTNESS_KS) -> dict[str, float | None]:
    total = model.provenance.get("shape_total_variance")
    if not total:
        return {str(k): None for k in ks}
    cum = np.cumsum(model.shape_std.astype(np.float64) ** 2) / total
    return {str(k): float(cum[min(k, len(cum)) - 1]) for k in ks}


def load_registered(folder: Path, model: MorphableModel) -> np.ndarray:
    """Registered training faces from a ``--registered-dir``, rigidly aligned to the model mean."""
    import trimesh

    paths = sorted(folder.glob("scan_*.ply"))
    if not paths:
        raise FileNotFoundError(f"no registered scan_*.ply in {folder}")
    mean = model.shape_mean.astype(np.float64)
    shapes = []
    for p in paths:
        v = np.asarray(trimesh.load(p, process=False).vertices, np.float64)
        if v.shape != mean.shape:
            raise ValueError(f"{p} has {len(v)} vertices, the model {len(mean)}: not this model's registration")
        s, r, t = umeyama(v, mean, scaling=False)
        shapes.append(v @ r.T + t)
    return np.stack(shapes)


def specificity(model: MorphableModel, training: np.ndarray, n_samples: int = 1000,
                rng: int = 0) -> dict[str, float]:
    """Mean vertex distance (mm) of prior samples to their nearest training face (after alignment)."""
    alpha, _ = model.sample(np.random.default_rng(rng), n=n_samples)
    nearest = np.full(n_samples, np.inf)
    for lo in range(0, n_samples, 50):
        samples = model.shape(alpha[lo:lo + 50]).astype(np.float64)
        for face in training:
            # rigid alignment of every sample to this training face (batched Kabsch)
            mu_s = samples.mean(1, keepdims=True)
            mu_f = face.mean(0)
            cov = np.einsum("pni,nj->pij", samples - mu_s, face - mu_f)
            u, _, vt = np.linalg.svd(cov)
            d = np.sign(np.linalg.det(u @ vt))
            u[:, :, 2] *= d[:, None]
            rot = np.transpose(u @ vt, (0, 2, 1))  # maps centred sample -> face
            moved = np.einsum("pni,pji->pnj", samples - mu_s, rot) + mu_f
            dist = np.linalg.norm(moved - face, axis=2).mean(1)
            nearest[lo:lo + 50] = np.minimum(nearest[lo:lo + 50], dist)
    return {"mean": float(nearest.mean()), "std": float(nearest.std()), "samples": int(n_samples)}


def evaluate(model: MorphableModel, gt_faces: list[dict], registered: Path | None, n_samples: int) -> dict:
    out: dict = {"name": model.name, "method": model.provenance.get("method", "unknown"),
                 "vertices": model.n_vertices, "shape_components": model.n_shape,
                 "colour_components": model.n_colour}
    out["compactness"] = compactness(model)
    from engine.model import lip_gap_per_sigma, lip_gaps

    per_sigma = np.abs(lip_gap_per_sigma(model.shape_basis, model.shape_std, model.landmarks))
    out["identity"] = {"source": (model.provenance.get("identity") or {}).get("source", "as-scanned"),
                       "lip_gap_per_sigma_max_mm": float(per_sigma.max()),
                       "components_above_half_mm": int(np.sum(per_sigma > 0.5)),
                       "mean_lip_gap_mm": float(lip_gaps(model.shape_mean, model.landmarks).mean())}
    mean_err, gen_err, gen_p90, joint_err = [], [], [], []
    start = time.perf_counter()
    for face in gt_faces:
        q = SurfaceQuery(face["vertices"], face["triangles"])
        res = scan_to_mesh_error(model.shape_mean, model.triangles, model.landmarks,
                                 face["vertices"], face["landmarks"])
        mean_err.append(res.mean)
        fitted = fit_to_surface(model, face["vertices"], face["triangles"], face["landmarks"], query=q)
        res = scan_to_mesh_error(fitted, model.triangles, model.landmarks, face["vertices"], face["landmarks"])
        gen_err.append(res.mean)
        gen_p90.append(res.p90)
        if model.has_expressions:   # a neutral identity leaves a face's expression to the expression space
            fitted = fit_to_surface(model, face["vertices"], face["triangles"], face["landmarks"], query=q,
                                    expressions=True)
            joint_err.append(scan_to_mesh_error(fitted, model.triangles, model.landmarks, face["vertices"],
                                                face["landmarks"]).mean)
    out["generalisation_seconds"] = time.perf_counter() - start
    out["mean_face_error_mm"] = {"mean": float(np.mean(mean_err)), "per_face": mean_err}
    out["generalisation_mm"] = {"mean": float(np.mean(gen_err)), "p90_mean": float(np.mean(gen_p90)),
                                "per_face": gen_err}
    if joint_err:
        out["generalisation_joint_mm"] = {"mean": float(np.mean(joint_err)), "per_face": joint_err}
    if registered is not None:
        training = load_registered(registered, model)
        out["specificity_mm"] = specificity(model, training, n_samples)
    prov = model.provenance
    out["registered_landmark_error_mm"] = prov.get("registered_landmark_error_mm")
    out["build_seconds"] = prov.get("build_seconds")
    out["build_peak_memory_mb"] = prov.get("build_peak_memory_mb")
    out["scan_count"] = prov.get("scan_count")
    return out


def _fmt(value, spec="{:.3f}") -> str:
    return "n/a" if value is None else spec.format(value)


def markdown_table(results: list[dict]) -> str:
    head = "| measure | " + " | ".join(f"{r['name']} ({r['method']})" for r in results) + " |"
    rows = [head, "|---|" + "---|" * len(results)]

    def row(label, getter, spec="{:.3f}"):
        cells = []
        for r in results:
            try:
                cells.append(_fmt(getter(r), spec))
            except (KeyError, TypeError):
                cells.append("n/a")
        rows.append(f"| {label} | " + " | ".join(cells) + " |")

    row("vertices / shape components", lambda r: f"{r['vertices']} / {r['shape_components']}", "{}")
    row("training scans", lambda r: r["scan_count"], "{}")
    for k in COMPACTNESS_KS:
        row(f"compactness: variance explained by {k}", lambda r, k=k: 100 * r["compactness"][str(k)], "{:.1f} %")
    row("generalisation: 12 dev GT faces, mean (mm)", lambda r: r["generalisation_mm"]["mean"])
    row("generalisation: mean p90 (mm)", lambda r: r["generalisation_mm"]["p90_mean"])
    row("generalisation, identity + expression, mean (mm)", lambda r: r["generalisation_joint_mm"]["mean"])
    row("specificity: 1000 samples to nearest scan (mm)", lambda r: r["specificity_mm"]["mean"])
    row("mean face vs 12 dev GT faces (mm; README ~1.14)", lambda r: r["mean_face_error_mm"]["mean"])
    row("identity: largest lip-gap change (mm per σ)", lambda r: r["identity"]["lip_gap_per_sigma_max_mm"], "{:.2f}")
    row("identity: components above 0.5 mm/σ", lambda r: r["identity"]["components_above_half_mm"], "{}")
    row("mean face's inner-lip gap (mm)", lambda r: r["identity"]["mean_lip_gap_mm"], "{:.2f}")
    row("registered landmark error, mean (mm)", lambda r: r["registered_landmark_error_mm"]["mean"])
    row("registered landmark error, max (mm)", lambda r: r["registered_landmark_error_mm"]["max"])
    row("build time (s)", lambda r: r["build_seconds"], "{:.0f}")
    row("build peak memory (MB, upper bound)", lambda r: r["build_peak_memory_mb"], "{:.0f}")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m engine.bench.model_quality", description=__doc__.split("\n\n")[0])
    parser.add_argument("--models", nargs="+", default=[], help="model files (.npz)")
    parser.add_argument("--merge", nargs="*", default=[],
                        help="earlier results JSON files whose columns are added to the table")
    parser.add_argument("--registered", nargs="*", default=None,
                        help="registered-scan folders, one per model in the same order ('-' = none)")
    parser.add_argument("--bench", default=None, help="benchmark folder (default <shared>/data/benchmark/dev)")
    parser.add_argument("--samples", type=int, default=1000, help="random samples for specificity")
    parser.add_argument("--out", default=str(PROJECT_DIR / "bench" / "results" / "model_quality.json"))
    args = parser.parse_args(argv)
    if not args.models and not args.merge:
        parser.error("give --models (and/or --merge earlier results)")
    registered = args.registered or []
    if registered and len(registered) != len(args.models):
        parser.error("--registered needs one folder (or '-') per model")
    bench_dir = Path(args.bench) if args.bench else shared_dir() / "data" / "benchmark" / "dev"
    gt_faces = load_gt_faces(bench_dir) if args.models else []
    results = []
    for path in args.merge:
        results.extend(json.loads(Path(path).read_text())["results"])
    for i, path in enumerate(args.models):
        model = MorphableModel.load(path)
        reg = registered[i] if registered else "-"
        results.append(evaluate(model, gt_faces, None if reg == "-" else Path(reg), args.samples))
    table = markdown_table(results)
    print(table)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"results": results, "table": table}, indent=2, default=float))
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

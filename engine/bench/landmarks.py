"""Benchmark of the automatic 68-point landmark detector (``python -m engine.bench.landmarks``).

For every photo with a ``.pts`` in ``<shared>/data/photos`` (real photos) and in
``<shared>/data/benchmark/dev`` (rendered benchmark photos, frontal and turned), detect the
landmarks with :func:`engine.landmarks.detect_landmarks` and compare them with the annotation:
the mean point-to-point distance normalised by the inter-ocular distance (outer eye corners,
0-based landmarks 36 and 45, of the annotation), for all 68 points, the 17 jaw points and the
51 inner points. Prints a markdown table per set and per image and writes
``bench/results/landmarks.json``.

The dev benchmark's ``.pts`` follow the AFLW2000-3D convention (far-side jaw points are the
projections of 3D jaw vertices, on the cheek), a detector puts them on the silhouette: on
turned faces the jaw error measures that difference of convention as much as detector error.

With ``--fit`` it also fits the model to every real photo: once from
the annotated landmarks and once from the detected ones, and reports the landmark reprojection
error of the fitted mesh (its 68 landmark vertices projected with the fitted camera) against the
annotation, in pixels and normalised by the inter-ocular distance, with seconds per fit, and
writes the overlay pictures to ``out/bench/photos/``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from engine._paths import PROJECT_DIR, shared_dir
from engine.io import load_image, read_pts
from engine.landmarks import NoFaceError, OUTER_EYE_CORNERS, detect_face, detect_landmarks

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".webp")


def _image_for(pts: Path) -> Path | None:
    for suffix in IMAGE_SUFFIXES:
        candidate = pts.with_suffix(suffix)
        if candidate.exists():
            return candidate
    return None


def collect_sets(shared: Path) -> dict[str, list[tuple[Path, Path]]]:
    """``{set name: [(image, pts), ...]}`` for the real photos and the dev benchmark."""
    sets: dict[str, list[tuple[Path, Path]]] = {}
    photos = [(img, pts) for pts in sorted((shared / "data" / "photos").rglob("*.pts"))
              if (img := _image_for(pts)) is not None]
    if photos:
        sets["photos (real)"] = photos
    dev = shared / "data" / "benchmark" / "dev"
    for condition in ("frontal", "turned"):
        pairs = [(img, pts) for pts in sorted(dev.glob(f"*_{condition}.pts")) if (img := _image_for(pts)) is not None]
        if pairs:
            sets[f"dev {condition}"] = pairs
    return sets


def landmark_errors(found: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """Errors normalised by the inter-ocular (outer eye corner) distance of ``truth``."""
    iod = float(np.linalg.norm(truth[OUTER_EYE_CORNERS[0]] - truth[OUTER_EYE_CORNERS[1]]))
    dist = np.linalg.norm(found - truth, axis=1) / iod
    return {"iod_px": iod, "all": float(dist.mean()), "jaw": float(dist[:17].mean()),
            "inner": float(dist[17:].mean()), "max_point": float(dist.max())}


def run(shared: Path, *, cnn_fallback: bool = True, repeat: int = 1) -> dict:
    sets = collect_sets(shared)
    if not sets:
        raise SystemExit(f"no photos with .pts found under {shared}/data; set FACEFIT_SHARED or --shared")
    # Load the models once before timing (the first call reads a 100 MB model file).
    detect_landmarks(load_image(sets[next(iter(sets))][0][0]))
    results: dict = {"sets": {}, "images": []}
    for name, pairs in sets.items():
        rows = []
        for image_path, pts_path in pairs:
            image = load_image(image_path)
            truth = read_pts(pts_path)
            seconds = []
            found = None
            failure = None
            for _ in range(repeat):
                start = time.perf_counter()
                try:
                    found = detect_face(image, cnn_fallback=cnn_fallback)
                except NoFaceError as exc:
                    failure = str(exc)
                seconds.append(time.perf_counter() - start)
            row = {"set": name, "image": str(image_path.relative_to(shared)), "width": image.shape[1],
                   "height": image.shape[0], "seconds": float(np.median(seconds)),
                   "detector": found.detector if found is not None else None,
                   "faces": found.count if found is not None else 0}
            if found is None:
                row["failure"] = failure
            else:
                row.update(landmark_errors(found.points, truth))
            rows.append(row)
        results["images"] += rows
        ok = [r for r in rows if "all" in r]
        errors = np.array([r["all"] for r in ok]) if ok else np.array([np.nan])
        results["sets"][name] = {
            "images": len(rows), "detected": len(ok),
            "mean": float(errors.mean()), "median": float(np.median(errors)), "max": float(errors.max()),
            "jaw_mean": float(np.mean([r["jaw"] for r in ok])) if ok else float("nan"),
            "inner_mean": float(np.mean([r["inner"] for r in ok])) if ok else float("nan"),
            "below_0.05": int(sum(r["all"] < 0.05 for r in ok)),
            "seconds_mean": float(np.mean([r["seconds"] for r in rows])),
            "seconds_median": float(np.median([r["seconds"] for r in rows])),
            "cnn_fallbacks": int(sum(r["detector"] == "cnn" for r in rows)),
        }
    return results


def markdown(results: dict) -> str:
    lines = ["| set | images | detected | mean NME | median NME | max NME | jaw mean | inner mean | "
             "NME < 0.05 | s/image (median) | s/image (mean) | CNN fallbacks |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, s in results["sets"].items():
        lines.append(f"| {name} | {s['images']} | {s['detected']} | {s['mean']:.3f} | {s['median']:.3f} | "
                     f"{s['max']:.3f} | {s['jaw_mean']:.3f} | {s['inner_mean']:.3f} | {s['below_0.05']} | "
                     f"{s['seconds_median']:.3f} | {s['seconds_mean']:.3f} | {s['cnn_fallbacks']} |")
    lines += ["", "NME: mean point-to-point error / inter-ocular distance (outer eye corners 36, 45).", "",
              "| image | size | detector | IOD px | NME all | jaw | inner | s |", "|---|---|---|---|---|---|---|---|"]
    for r in results["images"]:
        if "all" in r:
            lines.append(f"| {r['image']} | {r['width']}x{r['height']} | {r['detector']} | {r['iod_px']:.0f} | "
                         f"{r['all']:.3f} | {r['jaw']:.3f} | {r['inner']:.3f} | {r['seconds']:.3f} |")
        else:
            lines.append(f"| {r['image']} | {r['width']}x{r['height']} | none | — | no face | | | {r['seconds']:.3f} |")
    return "\n".join(lines)


def fit_photos(shared: Path, model_path: Path, *, method: str = "ga", modes=("given", "detected"),
               overlay_dir: Path | None = None, options: dict | None = None, seed: int = 0) -> dict:
    """Fit every real photo; landmark reprojection error against the annotation (see module doc)."""
    from engine.fitting import fit
    from engine.model import MorphableModel
    from engine.output import render_overlay

    model = MorphableModel.load(model_path)
    pairs = collect_sets(shared).get("photos (real)", [])
    rows = []
    for image_path, pts_path in pairs:
        image = load_image(image_path)
        truth = read_pts(pts_path)
        iod = float(np.linalg.norm(truth[OUTER_EYE_CORNERS[0]] - truth[OUTER_EYE_CORNERS[1]]))
        for mode in modes:
            row = {"image": str(image_path.relative_to(shared)), "mode": mode, "method": method}
            start = time.perf_counter()
            try:
                result = fit(image, model, method=method, landmarks=truth if mode == "given" else "detect",
                             options=dict(options or {}), rng=seed)
            except ValueError as exc:  # NoFaceError and friends
                row.update(failure=str(exc), seconds=time.perf_counter() - start)
                rows.append(row)
                continue
            seconds = time.perf_counter() - start
            error = np.linalg.norm(np.asarray(result.landmarks2d_fitted) - truth, axis=1)
            row.update(seconds=seconds, reprojection_px=float(error.mean()), reprojection_iod=float(error.mean() / iod),
                       inner_iod=float(error[17:].mean() / iod), jaw_iod=float(error[:17].mean() / iod),
                       energy=float(result.energy), evaluations=int(result.evaluations))
            if overlay_dir is not None:
                overlay_dir.mkdir(parents=True, exist_ok=True)
                name = image_path.relative_to(shared / "data" / "photos").with_suffix("")
                target = overlay_dir / f"{str(name).replace('/', '__')}_{mode}_{method}.png"
                target.write_bytes(render_overlay(image, result, model))
                row["overlay"] = str(target)
            rows.append(row)
            print(f"  {row['image']} [{mode}] {row['reprojection_px']:.1f} px = {row['reprojection_iod']:.3f} IOD "
                  f"in {seconds:.1f} s", flush=True)
    summary = {}
    for mode in modes:
        ok = [r for r in rows if r["mode"] == mode and "reprojection_px" in r]
        if not ok:
            continue
        summary[mode] = {"fits": len(ok), "failures": sum(r["mode"] == mode and "failure" in r for r in rows),
                         "mean_px": float(np.mean([r["reprojection_px"] for r in ok])),
                         "median_px": float(np.median([r["reprojection_px"] for r in ok])),
                         "mean_iod": float(np.mean([r["reprojection_iod"] for r in ok])),
                         "median_iod": float(np.median([r["reprojection_iod"] for r in ok])),
                         "inner_iod": float(np.mean([r["inner_iod"] for r in ok])),
                         "jaw_iod": float(np.mean([r["jaw_iod"] for r in ok])),
                         "seconds_median": float(np.median([r["seconds"] for r in ok]))}
    return {"model": str(model_path), "method": method, "summary": summary, "fits": rows}


def fit_markdown(results: dict) -> str:
    lines = [f"Fits of the real photos ({results['method']}, model {results['model']}): landmark reprojection "
             "error of the fitted mesh against the annotation", "",
             "| landmarks | fits | failures | mean px | median px | mean NME | median NME | inner NME | jaw NME | "
             "s/fit (median) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for mode, s in results["summary"].items():
        lines.append(f"| {mode} | {s['fits']} | {s['failures']} | {s['mean_px']:.1f} | {s['median_px']:.1f} | "
                     f"{s['mean_iod']:.3f} | {s['median_iod']:.3f} | {s['inner_iod']:.3f} | {s['jaw_iod']:.3f} | "
                     f"{s['seconds_median']:.1f} |")
    lines += ["", "| image | landmarks | px | NME | inner | jaw | s |", "|---|---|---|---|---|---|---|"]
    for r in results["fits"]:
        if "reprojection_px" in r:
            lines.append(f"| {r['image']} | {r['mode']} | {r['reprojection_px']:.1f} | {r['reprojection_iod']:.3f} | "
                         f"{r['inner_iod']:.3f} | {r['jaw_iod']:.3f} | {r['seconds']:.1f} |")
        else:
            lines.append(f"| {r['image']} | {r['mode']} | failed: {r['failure'][:60]} | | | | {r['seconds']:.1f} |")
    return "\n".join(lines)


def noise_samples(shared: Path) -> dict[str, list[dict]]:
    """Detector errors per source, normalised by the annotation's outer-eye-corner distance.

    Sources: the annotated real photos (2D convention: every group), ``xpop`` frontal and
    expressive renders (every group) and turned renders (jaw left out: its ``.pts`` follow the 3D
    convention, far-side jaw points on the cheek, which is the contour's business, not noise).
    """
    from engine.bench.accuracy import detected_landmarks
    from engine.bench._sets import load_set

    out: dict[str, list[dict]] = {"photos": [], "xpop": []}
    for image_path, pts_path in collect_sets(shared).get("photos (real)", []):
        image = load_image(image_path)
        try:
            found = detect_landmarks(image)
        except NoFaceError:
            continue
        out["photos"].append({"name": image_path.name, "found": found, "truth": read_pts(pts_path), "jaw": True})
    for ph in load_set("xpop", shared):
        found = detected_landmarks(ph, load_image(ph.image))
        if found is not None:
            out["xpop"].append({"name": ph.name, "found": found, "truth": read_pts(ph.pts),
                                "jaw": ph.condition != "turned"})
    return out


def definition_samples(shared: Path, model_path: Path) -> dict[str, list[dict]]:
    """Annotations against the model's landmark vertices on the best-fitting face.

    Each ground truth of ``dev``, ``xpop`` and james is projected onto the model in 3D (identity +
    expression, :func:`engine.bench.model_quality.fit_to_surface`); the model's landmark vertices,
    aligned to the ground truth's landmarks by the metric's similarity (51 inner points), are then
    compared with them in the frontal x–y plane. What remains is where the two conventions differ —
    the error even exact given landmarks have against the model.
    """
    from engine.bench._sets import GroundTruth, load_set
    from engine.bench.model_quality import fit_to_surface
    from engine.io import load_scan
    from engine.metrics import INNER_LANDMARKS, umeyama
    from engine.model import load_model

    model, gt, seen = load_model(model_path), GroundTruth(), set()
    out: dict[str, list[dict]] = {}
    for name in ("dev", "xpop", "james"):
        out[name] = []
        for ph in load_set(name, shared):
            if str(ph.gt_mesh) in seen:
                continue
            seen.add(str(ph.gt_mesh))
            _, gl = gt.get(ph)
            scan = load_scan(ph.gt_mesh)
            keep = (np.linalg.norm(scan.vertices - gl[30], axis=1) <= 95.0) if ph.crop else np.ones(len(scan.vertices), bool)
            index = np.cumsum(keep) - 1
            faces = index[scan.faces[np.all(keep[scan.faces], 1)]]
            x = fit_to_surface(model, scan.vertices[keep], faces, gl, iterations=12, expressions=model.has_expressions)
            lm = x[model.landmarks]
            sc, rot, t = umeyama(lm[INNER_LANDMARKS], gl[INNER_LANDMARKS])
            y = sc * lm @ rot.T + t
            out[name].append({"name": ph.name, "found": y[:, :2], "truth": gl[:, :2], "jaw": True})
    return out


def noise_model(samples: dict[str, list[dict]], pool_without: tuple[str, ...] = ()) -> dict:
    """Maximum-likelihood Student-t ``(s, ν)`` per landmark group and source, and pooled over the
    sources not in ``pool_without`` (fitted and listed on their own only)."""
    from engine.landmarks import GROUPS, face_size, fit_student_t

    table: dict = {}
    pooled: dict[str, list[np.ndarray]] = {g: [] for g in GROUPS}
    for source, rows in samples.items():
        per = {g: [] for g in GROUPS}
        for r in rows:
            e = (np.asarray(r["found"]) - np.asarray(r["truth"])) / face_size(r["truth"])
            for g, idx in GROUPS.items():
                if g == "jaw" and not r["jaw"]:
                    continue
                per[g].append(e[list(idx)])
        table[source] = {}
        for g, chunks in per.items():
            if chunks:
                e = np.concatenate(chunks)
                s, nu = fit_student_t(e)
                table[source][g] = {"n": len(e), "scale": s, "nu": nu,
                                    "median": float(np.median(np.linalg.norm(e, axis=1)))}
                if source not in pool_without:
                    pooled[g].append(e)
    table["pooled"] = {}
    all_e = []
    for g, chunks in pooled.items():
        e = np.concatenate(chunks)
        all_e.append(e)
        s, nu = fit_student_t(e)
        table["pooled"][g] = {"n": len(e), "scale": s, "nu": nu, "median": float(np.median(np.linalg.norm(e, axis=1)))}
    # one ν for all groups: the pooled errors, each divided by its group's scale
    z = np.concatenate([e / table["pooled"][g]["scale"] for g, e in zip(pooled, all_e)])
    table["nu_common"] = fit_student_t(z)[1]
    return table


def _similarity_2d(src: np.ndarray, dst: np.ndarray):
    """The least-squares 2D similarity taking ``src`` onto ``dst``, as a function of points."""
    a, b = src[:, 0] + 1j * src[:, 1], dst[:, 0] + 1j * dst[:, 1]
    a0, b0 = a - a.mean(), b - b.mean()
    k = np.vdot(a0, b0) / np.vdot(a0, a0)

    def apply(points):
        z = k * (points[:, 0] + 1j * points[:, 1] - a.mean()) + b.mean()
        return np.stack([z.real, z.imag], 1)
    return apply


def noise_markdown(table: dict) -> str:
    lines = ["Detector error model: isotropic 2D Student-t, scale s (fraction of the outer-eye-corner "
             "distance) and ν per group, maximum likelihood", "",
             "| source | group | points | s | ν | median |error| |", "|---|---|---|---|---|---|"]
    for source, groups in table.items():
        if source == "nu_common":
            continue
        for g, r in groups.items():
            lines.append(f"| {source} | {g} | {r['n']} | {r['scale']:.4f} | {r['nu']:.2f} | {r['median']:.4f} |")
    lines.append(f"\nν with every group's errors divided by its pooled scale: {table['nu_common']:.2f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m engine.bench.landmarks", description=__doc__.split("\n")[0])
    parser.add_argument("--shared", type=Path, default=None, help="shared data folder (default: $FACEFIT_SHARED "
                        "or ../shared)")
    parser.add_argument("--no-cnn", action="store_true", help="HOG detector only (no CNN fallback)")
    parser.add_argument("--repeat", type=int, default=3, help="detections per image for the timing (median)")
    parser.add_argument("--out", type=Path, default=PROJECT_DIR / "bench" / "results" / "landmarks.json")
    parser.add_argument("--fit", action="store_true", help="also fit the model to every real photo (slow)")
    parser.add_argument("--only-fit", action="store_true", help="only the fits, no detection benchmark")
    parser.add_argument("--model", type=Path, default=None, help="model for --fit (default: the default model)")
    parser.add_argument("--method", choices=("ga", "sgd"), default="ga")
    parser.add_argument("--modes", default="given,detected", help="landmarks for --fit: given,detected")
    parser.add_argument("--time-limit", type=float, default=None, help="time limit per fit (s)")
    parser.add_argument("--noise", action="store_true", help="fit the detector's error model (Student-t per group)")
    parser.add_argument("--overlays", type=Path, default=PROJECT_DIR / "out" / "bench" / "photos")
    args = parser.parse_args(argv)
    shared = args.shared or shared_dir()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if args.noise:
        from engine._paths import default_model_path

        table = noise_model(noise_samples(shared))
        print("Detection (detector against annotations):\n\n" + noise_markdown(table))
        # dev's annotation is the scans' own convention; a detector's or a user's is another one
        definition = noise_model(definition_samples(shared, args.model or default_model_path()), pool_without=("dev",))
        print("\nDefinition (annotations against the model's landmark vertices; pooled: the conventions other "
              "than the scans' own, xpop and james):\n\n" + noise_markdown(definition))
        args.out.with_name("landmark_noise.json").write_text(json.dumps({"detection": table,
                                                                         "definition": definition}, indent=1))
        return 0
    if not args.only_fit:
        results = run(shared, cnn_fallback=not args.no_cnn, repeat=max(1, args.repeat))
        print(markdown(results))
        args.out.write_text(json.dumps(results, indent=1))
        print(f"\nwrote {args.out}")
    if args.fit or args.only_fit:
        from engine._paths import default_model_path

        options = {"time_limit": args.time_limit} if args.time_limit else {}
        fits = fit_photos(shared, args.model or default_model_path(), method=args.method,
                          modes=tuple(m for m in args.modes.split(",") if m), overlay_dir=args.overlays,
                          options=options)
        print(fit_markdown(fits))
        target = args.out.with_name(args.out.stem + f"_fits_{args.method}.json")
        target.write_text(json.dumps(fits, indent=1))
        print(f"\nwrote {target} and the overlays in {args.overlays}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

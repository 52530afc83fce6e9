"""Accuracy benchmark (``python -m engine.bench.accuracy``): fits against the model's mean face.

On every photo of the chosen sets (``xpop``, ``james``, ``dev`` of ``../shared/data``) and for every
landmark source (``detected`` by the dlib detector, ``given`` = the set's ``.pts``) and method, the
fit's 3D error (the shared metric, ``engine.metrics.scan_to_mesh_error``) is printed beside the
error of the model's unfitted mean face on the same photo, as a ratio (and beside the face the fit's
prior is centred on, when that differs: the mean face with the mouth closed by the model's neutral
expression). Per set × condition: the mean
errors, the ratio of the means, and the worst photo's ratio (the robustness rule: no photo more than
5 % worse than its mean face). All figures also go to ``bench/results/accuracy.json``.

Detected landmarks are cached in ``bench/results/detected/`` (they do not depend on the fit). The
``focal / true`` column is the median of the fitted focal length over the photo's true one (its camera
file); ``--oracle-focal`` gives every fit that true focal, a diagnostic of what the camera costs.

``--multi`` fits several photos of one person at once (``engine.fit([...])``): james left +
right; each xpop face's frontal + turned (scored against the frontal ground truth) and all three
photos (each scored against its own ground truth with that photo's expression); and james + another
person's photo, which must be flagged while the identity stays within 10 % of the fit without it.

With ``--multi``, james's pair is also fitted as what it is, two photos of one moment (condition
``moment``: ``same_moment``, one expression, and the photos compared with each other too),
and ``--sets dev`` adds the synthesised photos of one moment of ``engine.bench._moment`` — each ``dev``
ground truth seen by a stereo pair as james's, plain (``moment``) and with a beard the colour model
cannot explain (``moment-beard``), both with the given landmarks and the detected ones, and beside them
each moment's first photo fitted alone (``moment-single``, ``moment-beard-single``).

``--seeds 1-6`` runs every fit once per seed (the GA's and the sample points' luck moves a real photo's
error by 0.1 mm between seeds): each row then gives the mean over the seeds with the standard error of
the per-seed means, and the worst photo over every seed (with that seed). ``--compare OLD.json`` pairs
every fit with the same photo, landmark source, method and seed in an earlier run's output and prints,
per row, the mean per-photo difference (each photo's mean over the seeds first), its standard error
over the photos and how many photos got better: the figure that tells a change from the seeds' luck.

``--identity`` measures the identity check on several photos (``engine.bench._identity``): on
same-person sets (james's pair, ``dev`` pairs, ``xpop`` triples) and on each with another face's
photo added, how many photos are doubtful (kept, with a warning) and left out, with D / E₀ over its
cut and its strong threshold, and what a stranger kept costs the first photo's 3D error.

``--multi-cost`` measures what several photos cost, each fit in a fresh
process: wall and CPU seconds of one 512² dev photo against two (with and without the identity
check; ``--repeats`` interleaved runs of each, medians), and the peak memory of 8 photos of 12 MP (dev photos upscaled to 4000×3000, their
``.pts`` scaled; ``--cost-options`` may shorten that fit: memory does not depend on the budget).
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from ._identity import identity_job, identity_jobs, identity_markdown, identity_rows
from ._methods import METHODS, engine_method
from ._sets import SETS, GroundTruth, load_set, true_focal

RESULTS = Path("bench/results")

_MODEL = {}


def _model(path: str):
    if path not in _MODEL:
        from engine.model import load_model

        _MODEL[path] = load_model(path)
    return _MODEL[path]


def detected_landmarks(photo, image) -> np.ndarray | None:
    """The detector's 68 landmarks for a photo (cached on disk), or None when no face is found."""
    from engine.landmarks import NoFaceError, detect_landmarks

    cache = RESULTS / "detected" / f"{photo.set}_{photo.name}.json"
    if cache.exists():
        data = json.loads(cache.read_text())
        return None if data is None else np.asarray(data, np.float64)
    try:
        lm = np.asarray(detect_landmarks(image), np.float64)
    except NoFaceError:
        lm = None
    cache.parent.mkdir(parents=True, exist_ok=True)
    cache.write_text(json.dumps(None if lm is None else lm.tolist()))
    return lm


def _job(args):
    """One fit (runs in a worker process): returns the per-photo record (with ``error`` if it failed)."""
    try:
        return _fit_and_score(*args)
    except Exception as exc:  # a failed fit is a result of the benchmark, reported, not a crash
        photo, source, method = args[:3]
        return {"set": photo.set, "photo": photo.name, "condition": photo.condition, "source": source,
                "method": method, "error": f"{type(exc).__name__}: {exc}"}


def _fit_and_score(photo, source, method, model_path, options, seed, oracle_focal=False):
    """Fit one photo and score it and the mean face with the shared metric (``oracle_focal``: with the
    photo's true focal length given, a diagnostic of what the camera costs)."""
    from engine.fitting import fit
    from engine.io import load_image, read_pts

    model = _model(model_path)
    image = load_image(photo.image)
    if source == "given":
        lm = read_pts(photo.pts)         # the sets' .pts are vertex projections: the 3D convention
    else:
        lm = "detect" if detected_landmarks(photo, image) is not None else None
    rec = {"set": photo.set, "photo": photo.name, "condition": photo.condition, "source": source,
           "method": method}
    if lm is None:
        rec["error"] = "no face detected"
        return rec
    opts = dict(options or {})
    focal_true = true_focal(photo)
    if oracle_focal:
        if focal_true is None:
            rec["error"] = "no true focal length for this photo"
            return rec
        opts.update(focal=focal_true, focal_source="given")
    method, opts = engine_method(method, opts)
    t = time.perf_counter()
    res = fit(image, model, method=method, landmarks=lm, options=opts, rng=seed)
    rec["seconds"] = time.perf_counter() - t
    gt = GroundTruth()
    rec["fit_mm"] = gt.error(model, res.vertices, photo).mean
    rec["mean_face_mm"] = gt.error(model, model.shape(np.zeros(model.n_shape)).astype(np.float64), photo).mean
    rec["ratio"] = rec["fit_mm"] / rec["mean_face_mm"]
    # the face the fit's prior is centred on, when that is not the mean face (the mouth closed)
    centre = model.neutral_expression() if getattr(model, "n_expression", 0) else np.zeros(0)
    rec["prior_face_mm"] = (gt.error(model, model.shape(None, centre).astype(np.float64), photo).mean
                            if np.any(centre) else rec["mean_face_mm"])
    rec["focal_px"] = float(res.camera.focal)
    rec["true_focal_px"] = focal_true
    rec["lm_residual_px"] = float(np.nanmedian(res.landmark_residuals_px))
    rec["focal_source"] = getattr(res, "focal_source", None)
    return rec


def _multi_job(args):
    try:
        return _multi_fit_and_score(*args)
    except Exception as exc:  # reported, not a crash
        kind, photos, source, method = args[:4]
        return {"set": photos[0].set, "photo": "+".join(p.name for p in photos), "condition": kind,
                "source": source, "method": method, "error": f"{type(exc).__name__}: {exc}"}


def _multi_fit_and_score(kind, photos, source, method, model_path, options, seed):
    """One multi-photo fit; ``kind``: ``pair`` (photo 1's mesh, with its expression, against its ground truth),
    ``moment`` (the same, the photos taken at one instant; for a ``dev`` photo the synthesised pair of
    its ground truth, ``moment-beard`` with a beard), ``all`` (each photo's mesh, with its expression,
    against its own ground truth) or ``stranger`` (the last photo is somebody else: also fit without it,
    compare the identities)."""
    from engine.fitting import fit
    from engine.io import load_image, read_pts

    model = _model(model_path)
    if kind.startswith("moment") and photos[0].set == "dev":     # synthesised photos of one moment
        from ._moment import render_moment

        images, given = render_moment(photos[0], beard=kind.startswith("moment-beard"))
        lms = given if source == "given" else ["detect"] * len(images)
        if kind.endswith("-single"):                  # the moment's first photo alone, for comparison
            images, lms = images[:1], lms[:1]
        photos = [photos[0]] * len(images)            # one ground truth
    else:
        images = [load_image(p.image) for p in photos]
        if source == "given":
            lms = [read_pts(p.pts) for p in photos]
        else:
            lms = ["detect" if detected_landmarks(p, im) is not None else None for p, im in zip(photos, images)]
    if kind.startswith("moment"):        # one instant: one expression, and the photos compared with each other
        options = {**(options or {}), "same_moment": True}
    rec = {"set": photos[0].set, "photo": "+".join(dict.fromkeys(p.name for p in photos)), "condition": kind,
           "source": source, "method": method}
    method, options = engine_method(method, options)
    t = time.perf_counter()
    res = fit(images, model, method=method, landmarks=lms, options=options, rng=seed)
    rec["seconds"] = time.perf_counter() - t
    gt = GroundTruth()
    mean = model.shape(np.zeros(model.n_shape)).astype(np.float64)
    rec["warnings"] = res.warnings
    rec["flagged"] = [pf.outlier for pf in res.views]
    rec["z"] = [pf.score for pf in res.views]
    rec["identity_ratio"] = [pf.energy_parts.get("identity_ratio", float("nan")) for pf in res.views]
    if kind == "all":
        errs = [gt.error(model, pf.vertices, ph).mean for pf, ph in zip(res.views, photos)]
        means = [gt.error(model, mean, ph).mean for ph in photos]
        rec["per_photo_mm"] = errs
        rec["per_photo_mean_face_mm"] = means
        rec["fit_mm"], rec["mean_face_mm"] = float(np.mean(errs)), float(np.mean(means))
        rec["worst_photo_ratio"] = float(max(e / m for e, m in zip(errs, means)))
    else:
        # photo 1's mesh, with its fitted expression, as a single photo's fit is scored
        neutral = model.shape(res.alpha).astype(np.float64)
        rec["fit_mm"] = gt.error(model, res.vertices, photos[0]).mean
        rec["neutral_mm"] = gt.error(model, neutral, photos[0]).mean
        rec["mean_face_mm"] = gt.error(model, mean, photos[0]).mean
    if kind == "stranger":
        alone = fit(images[:-1], model, method=method, landmarks=lms[:-1], options=options, rng=seed)
        base = model.shape(alone.alpha).astype(np.float64)
        rec["without_mm"] = gt.error(model, alone.vertices, photos[0]).mean
        rec["error_change"] = rec["fit_mm"] / rec["without_mm"] - 1.0
        # identity change relative to how far the fit without it moved from the mean face
        rec["identity_change"] = float(np.linalg.norm(neutral - base) / np.linalg.norm(base - mean))
        rec["stranger_flagged"] = bool(res.views[-1].outlier)
        rec["others_flagged"] = bool(any(pf.outlier for pf in res.views[:-1]))
    rec["ratio"] = rec["fit_mm"] / rec["mean_face_mm"]
    return rec


def multi_jobs(sets, landmarks, methods, model_path, options, seed, limit=None, strangers=1):
    """The multi-photo fits of ``--multi`` (see the module docstring); ``strangers``: how many xpop
    faces (frontal) are each mixed into james as somebody else."""
    jobs = []
    for src in landmarks:
        for m in methods:
            if "james" in sets:
                james = load_set("james")
                jobs.append(("pair", james, src, m, model_path, options, seed))
                jobs.append(("moment", james, src, m, model_path, options, seed))
                for stranger in load_set("xpop", conditions=["frontal"], limit=strangers):
                    jobs.append(("stranger", james + [stranger], src, m, model_path, options, seed))
            if "xpop" in sets:
                by_face: dict[str, dict] = {}
                for ph in load_set("xpop", limit=limit):
                    by_face.setdefault(ph.face, {})[ph.condition] = ph
                for face, d in sorted(by_face.items()):
                    if "frontal" in d and "turned" in d:
                        jobs.append(("pair", [d["frontal"], d["turned"]], src, m, model_path, options, seed))
                    if len(d) == 3:
                        jobs.append(("all", [d["frontal"], d["turned"], d["expressive"]], src, m, model_path,
                                     options, seed))
            if "dev" in sets:
                for ph in load_set("dev", conditions=["frontal"], limit=limit):
                    for kind in ("moment", "moment-beard", "moment-single", "moment-beard-single"):
                        jobs.append((kind, [ph], src, m, model_path, options, seed))
    return jobs


def _cost_job(args):
    """One fit in a fresh process: seconds, CPU seconds, peak RSS (MB) before and after it."""
    import resource

    from engine.fitting import fit
    from engine.io import load_image, read_pts

    names, scale, model_path, options, seed = args
    dev = {p.name: p for p in load_set("dev")}
    model = _model(model_path)
    images, marks = [], []
    for n in names:
        im = load_image(dev[n].image)
        lm = np.asarray(read_pts(dev[n].pts), np.float64)
        if scale != 1.0:
            import cv2

            h, w = im.shape[:2]
            size = (int(round(w * scale[0])), int(round(h * scale[1])))
            im = cv2.resize(im, size, interpolation=cv2.INTER_CUBIC)
            lm = (lm + 0.5) * np.array(scale) - 0.5
        images.append(im)
        marks.append(lm)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    t, c = time.perf_counter(), time.process_time()
    res = fit(images, model, landmarks=marks, options=options, rng=seed)     # one photo: the list of one
    return {"photos": names, "pixels": int(images[0].shape[0] * images[0].shape[1]), "options": options,
            "seconds": time.perf_counter() - t, "cpu_seconds": time.process_time() - c,
            "peak_rss_mb_before": rss0, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "timings": {k: round(float(v), 2) for k, v in res.timings.items()}}


def multi_cost(model_path, options, seed, cost_options, repeats: int = 3) -> list[dict]:
    """Time (one vs two 512² photos) and memory (8 photos of 12 MP), one fresh process per fit.

    The three timed cases run ``repeats`` times, interleaved (one, two, two without the check, one,
    …), so that a machine whose speed drifts affects them alike; each row gives the medians (wall
    and CPU seconds) and every run's figures. The 12 MP case, for its memory, runs once.
    """
    pair = ["face_00_frontal", "face_00_turned"]
    off = {**(options or {}), "identity_check": False}
    eight = pair * 4                            # 8 photos of one person (each its own upscaled copy)
    twelve = (4000 / 512, 3000 / 512)          # 512² → 4000 × 3000 = 12 MP (non-uniform: what a camera gives)
    cases = [(pair[:1], 1.0, model_path, options, seed), (pair, 1.0, model_path, options, seed),
             (pair, 1.0, model_path, off, seed),
             (eight, twelve, model_path, {**(options or {}), **(cost_options or {})}, seed)]
    def run(case):                              # one at a time: the timings do not share the cores
        with ProcessPoolExecutor(1, max_tasks_per_child=1) as pool:
            return pool.submit(_cost_job, case).result()

    runs = [[] for _ in cases]
    for _ in range(max(1, int(repeats))):
        for i, case in enumerate(cases[:3]):
            runs[i].append(run(case))
    runs[3].append(run(cases[3]))
    out = []
    for rs in runs:
        row = dict(rs[-1])
        row["seconds"] = float(np.median([r["seconds"] for r in rs]))
        row["cpu_seconds"] = float(np.median([r["cpu_seconds"] for r in rs]))
        row["peak_rss_mb"] = max(r["peak_rss_mb"] for r in rs)
        row["runs"] = [{"seconds": r["seconds"], "cpu_seconds": r["cpu_seconds"]} for r in rs]
        out.append(row)
    return out


def summarise(records: list[dict]) -> list[dict]:
    """Per set × condition × source × method: mean errors, ratio of means, worst photo (over every
    seed), and with several seeds the standard error of the per-seed mean errors."""
    groups: dict[tuple, list[dict]] = {}
    for r in records:
        if "fit_mm" in r:
            groups.setdefault((r["set"], r["condition"], r["source"], r["method"]), []).append(r)
    rows = []
    for (s, c, src, m), rs in sorted(groups.items()):
        fit_mm = float(np.mean([r["fit_mm"] for r in rs]))
        mean_mm = float(np.mean([r["mean_face_mm"] for r in rs]))
        prior_mm = float(np.mean([r.get("prior_face_mm", r["mean_face_mm"]) for r in rs]))
        worst = max(rs, key=lambda r: r.get("worst_photo_ratio", r["ratio"]))   # "all": its worst photo
        per_seed: dict = {}
        for r in rs:
            per_seed.setdefault(r.get("seed"), []).append(r["fit_mm"])
        seed_means = np.array([np.mean(v) for v in per_seed.values()])
        rows.append({"set": s, "condition": c, "landmarks": src, "method": m, "n": len(rs),
                     "seeds": len(per_seed), "mean_face_mm": mean_mm, "fit_mm": fit_mm,
                     "fit_mm_se": (float(seed_means.std(ddof=1) / np.sqrt(len(seed_means)))
                                   if len(seed_means) > 1 else None),
                     "ratio": fit_mm / mean_mm,
                     "prior_face_mm": prior_mm, "prior_ratio": fit_mm / prior_mm,
                     "worst_ratio": worst.get("worst_photo_ratio", worst["ratio"]), "worst_photo": worst["photo"],
                     "worst_seed": worst.get("seed"),
                     "seconds": float(np.median([r["seconds"] for r in rs]))})
        focal = [r["focal_px"] / r["true_focal_px"] for r in rs if r.get("true_focal_px") and r.get("focal_px")]
        if focal:      # the fitted camera against the true one
            rows[-1]["focal_ratio_median"] = float(np.median(focal))
    return rows


def compare(records: list[dict], before: list[dict]) -> list[dict]:
    """Paired per-photo differences (mm) of ``records`` against ``before`` (an earlier run's records).

    Fits are paired by set, photo, condition, landmark source, method and seed; each photo's
    difference is its mean over the paired seeds, and a row gives the mean over the photos, its
    standard error (over the photos; for a set of one photo, over its seeds) and how many photos
    got better (a smaller error).
    """
    def key(r):
        return r["set"], r["photo"], r["condition"], r["source"], r["method"], r.get("seed")

    old = {key(r): r for r in before if "fit_mm" in r}
    photos: dict[tuple, dict[str, list[float]]] = {}
    for r in records:
        o = old.get(key(r))
        if "fit_mm" in r and o is not None:
            group = photos.setdefault((r["set"], r["condition"], r["source"], r["method"]), {})
            group.setdefault(r["photo"], []).append(r["fit_mm"] - o["fit_mm"])
    rows = []
    for (s, c, src, m), by_photo in sorted(photos.items()):
        d = np.array([np.mean(v) for v in by_photo.values()])
        # one photo (james): the spread is the seeds'
        spread = d if len(d) > 1 else np.array(next(iter(by_photo.values())))
        rows.append({"set": s, "condition": c, "landmarks": src, "method": m, "photos": len(d),
                     "fits": sum(len(v) for v in by_photo.values()), "diff_mm": float(d.mean()),
                     "diff_mm_se": float(spread.std(ddof=1) / np.sqrt(len(spread))) if len(spread) > 1 else None,
                     "se_over": "photos" if len(d) > 1 else "seeds", "better": int(np.sum(d < 0))})
    return rows


def compare_markdown(rows: list[dict]) -> str:
    lines = ["| set | condition | landmarks | method | photos (fits) | fit − before (mm, mean ± s.e.) "
             "| photos better |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        se = f" ± {r['diff_mm_se']:.3f} (over {r['se_over']})" if r["diff_mm_se"] is not None else ""
        lines.append(f"| {r['set']} | {r['condition']} | {r['landmarks']} | {r['method']} | {r['photos']} "
                     f"({r['fits']}) | {r['diff_mm']:+.3f}{se} | {r['better']} of {r['photos']} |")
    return "\n".join(lines)


def parse_seeds(text: str) -> list[int]:
    """``"1-6"``, ``"1,3,5"`` or a mix (``"1-3,7"``) → the seeds, in order, each once."""
    seeds: list[int] = []
    for part in text.split(","):
        part = part.strip()
        lo, sep, hi = part.partition("-")
        try:
            values = range(int(lo), int(hi) + 1) if sep else [int(part)]
        except ValueError:
            raise ValueError(f"bad seeds {text!r}: give e.g. 1-6 or 1,3,5") from None
        if sep and int(hi) < int(lo):
            raise ValueError(f"bad seeds {text!r}: {part} runs backwards")
        seeds.extend(v for v in values if v not in seeds)
    return seeds


def markdown(rows: list[dict]) -> str:
    head = ("| set | condition | landmarks | method | n (seeds) | mean face (mm) | fit (mm) | ratio | worst photo "
            "(ratio, seed) | prior's face (mm) | fit / it | focal / true | s / fit |\n"
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    lines = [head]
    for r in rows:
        prior = r.get("prior_face_mm", r["mean_face_mm"])
        focal = f"{r['focal_ratio_median']:.2f}" if "focal_ratio_median" in r else "–"
        se = f" ± {r['fit_mm_se']:.3f}" if r.get("fit_mm_se") is not None else ""
        lines.append(f"| {r['set']} | {r['condition']} | {r['landmarks']} | {r['method']} | {r['n']} ({r.get('seeds', 1)}) | "
                     f"{r['mean_face_mm']:.3f} | {r['fit_mm']:.3f}{se} | {r['ratio']:.3f} | "
                     f"{r['worst_photo']} ({r['worst_ratio']:.3f}, {r.get('worst_seed')}) | {prior:.3f} | {r['fit_mm'] / prior:.3f} | "
                     f"{focal} | {r['seconds']:.1f} |")
    return "\n".join(lines)


def identity_bench(args, model_path: str, seeds: list[int]) -> int:
    """``--identity``: every fit of :func:`identity_jobs` per seed, the table, the records to ``--out``."""
    jobs = [j for seed in seeds for j in identity_jobs(args.sets, args.landmarks, args.methods, model_path,
                                                       args.options, seed, args.limit)]
    t0 = time.perf_counter()
    if args.processes > 1:
        with ProcessPoolExecutor(args.processes) as pool:
            records = list(pool.map(identity_job, jobs))
    else:
        records = []
        for j in jobs:
            records.append(identity_job(j))
            if args.verbose:
                r = records[-1]
                print(r["photo"], r["seed"], r.get("error") or [(p["decision"], round(p["ratio"] / p["cut"], 3))
                                                                for p in r["photos"]], flush=True)
    rows = identity_rows(records)
    print(identity_markdown(rows))
    for r in records:
        if "error" in r:
            print(f"FAILED {r['photo']} {r['source']} {r['method']} seed {r['seed']}: {r['error']}")
    print(f"\n{len(records)} fits in {time.perf_counter() - t0:.0f} s; seeds {args.seeds or args.seed}; "
          f"landmarks {args.landmarks}; options {args.options}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"options": args.options, "model": model_path, "seeds": seeds, "rows": rows,
                               "records": records}, indent=1))
    return 0


def main(argv=None) -> int:
    from engine._paths import default_model_path

    p = argparse.ArgumentParser(prog="python -m engine.bench.accuracy", description=__doc__.split("\n")[0])
    p.add_argument("--sets", nargs="+", default=["xpop", "james"], choices=SETS)
    p.add_argument("--conditions", nargs="+", default=None)
    p.add_argument("--landmarks", nargs="+", default=["detected", "given"], choices=["detected", "given"])
    p.add_argument("--methods", nargs="+", default=["ga"], choices=list(METHODS),
                   help="ga-paper: the paper's GA exactly; sgd-plain: Blanz & Vetter's plain SGD steps")
    p.add_argument("--limit", type=int, default=None, help="first N faces of each set")
    p.add_argument("--model", default=None)
    p.add_argument("--options", type=json.loads, default=None, help="FitOptions as JSON")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--seeds", default=None, help="several seeds, e.g. 1-6 or 1,3,5 (instead of --seed)")
    p.add_argument("--compare", default=None, metavar="OLD.json",
                   help="pair every fit with the same one (photo, landmarks, method, seed) in an earlier output")
    p.add_argument("--processes", type=int, default=2)
    p.add_argument("--out", default=str(RESULTS / "accuracy.json"))
    p.add_argument("-v", "--verbose", action="store_true", help="print every photo")
    p.add_argument("--multi", action="store_true", help="several photos of one person per fit")
    p.add_argument("--strangers", type=int, default=1, help="--multi: xpop faces mixed into james, one per fit")
    p.add_argument("--identity", action="store_true",
                   help="the identity check's decisions on same-person sets and with a stranger added")
    p.add_argument("--multi-cost", action="store_true", help="time and memory of several photos")
    p.add_argument("--cost-options", type=json.loads, default=None, help="FitOptions of the 8 x 12 MP fit")
    p.add_argument("--repeats", type=int, default=3, help="--multi-cost: runs of each timed case, interleaved")
    p.add_argument("--oracle-focal", action="store_true",
                   help="give every fit its photo's true focal length (a diagnostic: what the camera costs)")
    args = p.parse_args(argv)
    try:
        seeds = parse_seeds(args.seeds) if args.seeds is not None else [args.seed]
    except ValueError as exc:
        p.error(str(exc))
    before = None
    if args.compare is not None:
        try:
            before = json.loads(Path(args.compare).read_text())["records"]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            p.error(f"--compare {args.compare}: not an output of this bench ({type(exc).__name__}: {exc})")
    if args.oracle_focal and (args.multi or args.multi_cost):
        p.error("--oracle-focal is for single-photo fits (not with --multi or --multi-cost)")
    model_path = args.model or str(default_model_path())
    if args.multi_cost:
        rows = multi_cost(model_path, args.options, args.seed, args.cost_options, args.repeats)
        one = rows[0]
        print("| photos | pixels | options | runs | s (median) | CPU s (median) | ratio to one photo (wall / CPU) "
              "| CPU s of each run | peak RSS (MB) |")
        print("|---|---|---|---|---|---|---|---|---|")
        for r in rows:
            each = " ".join(f"{x['cpu_seconds']:.2f}" for x in r["runs"])
            print(f"| {len(r['photos'])} | {r['pixels'] / 1e6:.2f} MP | {r['options']} | {len(r['runs'])} | "
                  f"{r['seconds']:.1f} | {r['cpu_seconds']:.1f} | {r['seconds'] / one['seconds']:.2f} / "
                  f"{r['cpu_seconds'] / one['cpu_seconds']:.2f} | {each} | {r['peak_rss_mb']:.0f} "
                  f"(before the fit {r['peak_rss_mb_before']:.0f}) |")
        for r in rows:
            print(len(r["photos"]), "photos:", r["timings"])
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({"cost": rows, "options": args.options}, indent=1))
        return 0
    if args.identity:
        return identity_bench(args, model_path, seeds)
    if args.multi:
        job, jobs = _multi_job, [j for seed in seeds
                                 for j in multi_jobs(args.sets, args.landmarks, args.methods, model_path, args.options,
                                                     seed, args.limit, args.strangers)]
    else:
        job, jobs = _job, [(ph, src, m, model_path, args.options, seed, args.oracle_focal) for seed in seeds
                           for s in args.sets for ph in load_set(s, conditions=args.conditions, limit=args.limit)
                           for src in args.landmarks for m in args.methods]
    t0 = time.perf_counter()
    if args.processes > 1:
        with ProcessPoolExecutor(args.processes) as pool:
            records = list(pool.map(job, jobs))
    else:
        records = [job(j) for j in jobs]
    for j, r in zip(jobs, records):
        r["seed"] = j[-2] if job is _job else j[-1]      # the jobs' tuples end (…, seed, oracle) / (…, seed)
    if args.verbose:
        for r in records:
            print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()}))
    rows = summarise(records)
    print(markdown(rows))
    paired = compare(records, before) if before is not None else None
    if paired is not None:
        print(f"\nagainst {args.compare}:")
        print(compare_markdown(paired) if paired else "no fit in common (same photos, landmarks, method and seeds?)")
    for r in records:
        if r.get("condition") == "stranger" and "fit_mm" in r:
            print(f"stranger {r['photo']} ({r['source']}): flagged {r['stranger_flagged']}, others flagged "
                  f"{r['others_flagged']}, D/E0 {[round(z, 2) for z in r['identity_ratio']]}; identity change "
                  f"{r['identity_change']:.3f}, error {r['without_mm']:.3f} -> {r['fit_mm']:.3f} mm")
    same = [z for r in records if r.get("condition") in ("pair", "all") for z in r.get("identity_ratio", [])]
    if same:
        flagged = sum(sum(r.get("flagged", [])) for r in records if r.get("condition") in ("pair", "all"))
        print(f"same-person photos: {len(same)}, D/E0 {np.nanmin(same):.2f}-{np.nanmax(same):.2f}, left out {flagged}")
    failed = [r for r in records if "error" in r]
    for r in failed:
        print(f"FAILED {r['set']} {r['photo']} {r['source']} {r['method']}: {r['error']}")
    print(f"\n{len(records)} fits in {time.perf_counter() - t0:.0f} s; seeds {args.seeds or args.seed}; options {args.options}"
          + ("; the true focal length given" if args.oracle_focal else ""))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"options": args.options, "model": model_path, "seeds": seeds,
                               "oracle_focal": args.oracle_focal, "rows": rows, "records": records,
                               "compared_with": args.compare, "paired": paired}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

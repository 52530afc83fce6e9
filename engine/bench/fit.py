"""Fitting benchmark (``python -m engine.bench.fit``): GA vs SGD on the dev benchmark.

Experiments (each printed as a markdown table; all figures also written to
``bench/results/fit.json``):

* ``table`` — per method × condition (frontal / turned) × landmarks (with / without): mean and
  median 3D error (the benchmark's scan-to-mesh metric, ``engine.metrics.scan_to_mesh_error``,
  mean over images of the per-image mean / median), 2D landmark error (px, against the benchmark's
  ``.pts``), seconds per fit, evaluations; with the mean face's error as the reference row.
* ``seeds`` — GA and SGD from the same ten random initialisations (``init="random"``) on one image:
  spread (std over runs) of the first ten shape coefficients, as the paper's Table 2, final E,
  3D error, and how often each ends below the mean face's error.
* ``equal-time`` — GA and SGD with the same wall-time budget on the same images: final E.
* ``--speed`` — the batched objective's evaluations per second (K = 2000 points) against the
  GEMM bound measured on this machine now, beside the 29,000/s measured before the
  shape-dependent normals (their third GEMM) and the 16,900/s after them.
* ``--e2e`` — ``facefit fit PHOTO --out DIR`` with detected landmarks, each in a fresh process:
  median wall and CPU time (the process and its children: the landmark detection runs in one)
  over ``--e2e-photos`` photos of each of ``--e2e-sets``, the fit's step timings from
  ``report.json``, and the load average around every run (wall times count on a quiet machine).
* ``--multi`` / ``--multi-cost`` — several photos of one person per fit: the accuracy
  bench's ``python -m engine.bench.accuracy --multi`` / ``--multi-cost``, with its arguments.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

import numpy as np

from ._methods import METHODS, engine_method


def _load_model(path: str | None):
    from engine._paths import default_model_path, model_dir
    from engine.model import load_model

    candidates = [Path(path)] if path else [default_model_path(), model_dir() / "nricp.npz"]
    for p in candidates:
        if p.exists():
            return load_model(p), str(p)
    raise SystemExit(f"no model found (tried {', '.join(map(str, candidates))}); build one with "
                     "`make model` or pass --model PATH")


def _entries(bench_dir: Path, conditions, limit):
    manifest = json.loads((bench_dir / "manifest.json").read_text())
    faces = sorted({e["ground_truth_mesh"] for e in manifest})
    if limit:
        faces = faces[:limit]
    return [e for e in manifest if e["condition"] in conditions and e["ground_truth_mesh"] in faces]


class _GT:
    """Ground-truth meshes with a cached metric query structure."""

    def __init__(self, bench_dir: Path):
        self.dir = bench_dir
        self.cache = {}

    def get(self, entry):
        from engine.io import load_scan, read_landmarks3d

        key = entry["ground_truth_mesh"]
        if key not in self.cache:
            scan = load_scan(self.dir / key, landmarks=self.dir / entry["ground_truth_landmarks"])
            self.cache[key] = (scan.vertices, read_landmarks3d(self.dir / entry["ground_truth_landmarks"]))
        return self.cache[key]


def _error(model, vertices, gt):
    from engine.metrics import scan_to_mesh_error

    gv, gl = gt
    return scan_to_mesh_error(vertices, model.triangles, vertices[model.landmarks], gv, gl)


def _fit_one(entry, bench_dir, model, method, with_lm, options, seed):
    from engine.fitting import fit
    from engine.io import load_image, read_pts

    if method == "init":  # the initial estimate only (pose + linear landmark shape + LS light)
        options = dict(options or {}, generations=2, population=4, blur=[0.0])
        method = "ga"
    if method == "ga-no-linear":  # GA without the linear landmark shape fit as start (α from 0)
        options = dict(options or {}, shape_from_landmarks=False)
        method = "ga"
    method, options = engine_method(method, options)   # ga-paper, sgd-plain: the published baselines exactly
    img = load_image(bench_dir / entry["image"])
    pts = read_pts(bench_dir / entry["landmarks"])
    t = time.perf_counter()
    res = fit(img, model, method=method, landmarks=pts if with_lm else None, options=options, rng=seed)
    sec = time.perf_counter() - t
    lm_err = float(np.mean(np.linalg.norm(res.landmarks2d_fitted - pts, axis=1)))
    return res, sec, lm_err


def _md(rows, header):
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in rows:
        out.append("| " + " | ".join(str(c) for c in r) + " |")
    return "\n".join(out)


def run_table(args, model, bench_dir, results):
    gt = _GT(bench_dir)
    entries = _entries(bench_dir, args.conditions, args.limit)
    ref, by_face = {}, {}
    for e in entries:  # the mean face's error depends only on the GT face: compute once per face
        key = e["ground_truth_mesh"]
        if key not in by_face:
            err = _error(model, model.shape_mean.astype(np.float64), gt.get(e))
            by_face[key] = (err.mean, err.median)
        ref.setdefault(e["condition"], []).append(by_face[key])
    rows = []
    for cond in args.conditions:
        r = np.array(ref.get(cond, [(np.nan, np.nan)]))
        rows.append(["mean face", cond, "-", f"{r[:, 0].mean():.3f}", f"{r[:, 1].mean():.3f}", "-", "-", "-", "-"])
    records = []
    for method in args.methods:
        for cond in args.conditions:
            for lmode in args.landmarks:
                errs, meds, lms, secs, evals, cpus = [], [], [], [], [], []
                for e in [x for x in entries if x["condition"] == cond]:
                    res, sec, lm_err = _fit_one(e, bench_dir, model, method, lmode == "with",
                                                args.options, args.seed)
                    err = _error(model, res.vertices, gt.get(e))
                    errs.append(err.mean)
                    meds.append(err.median)
                    lms.append(lm_err)
                    secs.append(sec)
                    cpus.append(res.timings.get("cpu_total", np.nan))
                    evals.append(res.evaluations)
                    records.append(dict(method=method, condition=cond, landmarks=lmode, image=e["image"],
                                        mean_mm=err.mean, median_mm=err.median, p90_mm=err.p90,
                                        landmark_px=lm_err, seconds=sec, evaluations=res.evaluations,
                                        energy=res.energy, timings=res.timings))
                    if args.verbose:
                        print(f"  {method} {cond} {lmode} {e['image']}: {err.mean:.3f} mm, "
                              f"lm {lm_err:.2f} px, {sec:.2f} s (CPU {cpus[-1]:.2f}), "
                              f"E {res.energy:.5f}", flush=True)
                rows.append([method, cond, lmode, f"{np.mean(errs):.3f}", f"{np.mean(meds):.3f}",
                             f"{np.mean(lms):.2f}", f"{np.median(secs):.2f}", f"{np.median(cpus):.2f}",
                             f"{int(np.mean(evals))}"])
    table = _md(rows, ["method", "condition", "landmarks", "3D mean (mm)", "3D median (mm)",
                       "2D landmarks (px)", "wall s / fit (median)", "CPU s / fit (median)",
                       "evaluations"])
    print(f"\n### 3D error on the dev benchmark (load average {open('/proc/loadavg').read().split()[:3]})\n")
    print(table, flush=True)
    results["table"] = {"rows": rows, "records": records,
                        "mean_face": {c: np.array(v).mean(0).tolist() for c, v in ref.items()}}


def run_seeds(args, model, bench_dir, results):
    gt = _GT(bench_dir)
    entry = [e for e in _entries(bench_dir, ["frontal"], None) if e["image"] == args.seed_image][0]
    ref = _error(model, model.shape_mean.astype(np.float64), gt.get(entry)).mean
    with_lm = args.seed_landmarks == "with"
    opts = dict(args.options or {})
    opts["init"] = "random"
    rows, per = [], {}
    for method in args.methods:
        alphas, errs, energies, secs = [], [], [], []
        for s in range(args.seeds):
            res, sec, _ = _fit_one(entry, bench_dir, model, method, with_lm, opts, 1000 + s)
            alphas.append(res.alpha[:10])
            errs.append(_error(model, res.vertices, gt.get(entry)).mean)
            energies.append(res.energy)
            secs.append(sec)
            if args.verbose:
                print(f"  {method} seed {s}: E {res.energy:.5f}, {errs[-1]:.3f} mm", flush=True)
        A = np.array(alphas)
        per[method] = dict(alpha_std=A.std(0).tolist(), alpha_mean=A.mean(0).tolist(), errors=errs,
                           energies=energies, seconds=secs)
        rows.append([method, " ".join(f"{v:.2f}" for v in A.std(0)), f"{np.mean(energies):.5f}",
                     f"{np.max(energies):.5f}", f"{np.mean(errs):.3f}",
                     f"{sum(e < ref for e in errs)}/{len(errs)}", f"{np.median(secs):.2f}"])
    print(f"\n### {args.seeds} random initialisations on {entry['image']} "
          f"(landmarks {args.seed_landmarks}; mean face {ref:.3f} mm)\n")
    print(_md(rows, ["method", "std of α1..α10 over runs", "mean E", "worst E", "3D mean (mm)",
                     "below mean face", "s / fit"]), flush=True)
    results["seeds"] = {"image": entry["image"], "mean_face_mm": ref, "per_method": per, "rows": rows}


def run_equal_time(args, model, bench_dir, results):
    """GA with its normal schedule (options as given); SGD then gets exactly the GA's optimiser time.

    (A GA given a huge generation count and a time limit would never shrink its mutation range,
    so the budget is set by the GA's own run.)
    """
    entries = _entries(bench_dir, args.conditions, args.equal_time_limit)
    rows, recs = [], []
    for e in entries:
        ga, _, _ = _fit_one(e, bench_dir, model, "ga", True, args.options, args.seed)
        budget = ga.timings["optimise"]
        opts = dict(args.options or {})
        opts.update(time_limit=budget, iterations=1000000)
        sgd, _, _ = _fit_one(e, bench_dir, model, "sgd", True, opts, args.seed)
        rows.append([e["image"], f"{budget:.2f}", f"{ga.energy:.5f}", f"{ga.evaluations}",
                     f"{sgd.energy:.5f}", f"{sgd.evaluations}", "GA" if ga.energy < sgd.energy else "SGD"])
        recs.append(dict(image=e["image"], budget_s=budget, ga=ga.energy, sgd=sgd.energy,
                         ga_evaluations=ga.evaluations, sgd_evaluations=sgd.evaluations))
        if args.verbose:
            print("  " + " | ".join(rows[-1]), flush=True)
    print("\n### GA vs SGD at equal wall time (SGD gets the GA's optimiser seconds; with landmarks)\n")
    print(_md(rows, ["image", "optimiser s", "GA E", "GA evaluations", "SGD E", "SGD evaluations",
                     "lower E"]), flush=True)
    results["equal_time"] = {"records": recs}


def run_speed(args, model, results):
    """Evaluations per second of the batched objective vs the GEMM bound, now, on this machine."""
    from threadpoolctl import threadpool_limits

    from engine.model import synthetic_model
    from engine.objective import Objective, ParameterLayout
    from engine.render import Camera, Light, render

    if model is None or model.n_shape < 99 or model.n_colour < 99:
        model = synthetic_model(99, 99, resolution=120)
    m = model.truncated(99, 99)
    size = 512
    mean = m.shape_mean.astype(np.float64)
    c = mean.mean(0)
    R = np.diag([1.0, -1.0, -1.0])
    cam = Camera(R, np.array([0, 0, 1000.0]) - R @ c, 1200.0, 255.5, 255.5, size, size)
    img = render(mean, m.colour_mean, m.triangles, cam, Light(),
                 background=np.array([0.3, 0.4, 0.5])).to_uint8()
    lay = ParameterLayout(99, 99)
    obj = Objective(m, img, lay, cam, cam.project(mean[m.landmarks]), n_points=2000, rng=0)
    lo, hi = lay.free_bounds()
    rng = np.random.default_rng(0)
    x0 = lay.to_free(lay.x_init)
    rows, rec = [], []
    import numba

    from engine.objective import set_population_threads

    # "2": BLAS and numba on two threads each; "1+1": one each, the population halved between this
    # thread and a helper (set_population_threads(2), what `facefit fit` uses on a free machine)
    for label, threads, halves in (("1", 1, 1), ("1+1", 1, 2), ("2", 2, 1)):
        numba.set_num_threads(threads)
        set_population_threads(halves)
        with threadpool_limits(threads):
            A = rng.standard_normal((100, 99)).astype(np.float32)
            for _ in range(3):
                A @ obj.s_basis32
            reps = []
            for _ in range(5):
                t = time.perf_counter()
                for _ in range(20):      # the objective's three products: shape, colour, normals
                    A @ obj.s_basis32
                    A @ obj.c_basis32
                    A @ obj._n_aug32[:-1]
                reps.append((time.perf_counter() - t) / 20)
            bound = 100 / min(reps)
            for P in (50, 100, 200):
                X = np.clip(x0 + 0.05 * rng.standard_normal((P, len(lo))) * (hi - lo), lo, hi)
                for kernel in (True, False):
                    if halves > 1 and not kernel:
                        continue                  # the halves need the numba kernel
                    obj.use_kernel = kernel
                    obj(X)
                    best = best_cpu = 0.0
                    for _ in range(5):
                        n, t, c = 0, time.perf_counter(), time.process_time()
                        while time.perf_counter() - t < 0.3:
                            obj(X)
                            n += P
                        best = max(best, n / (time.perf_counter() - t))
                        best_cpu = max(best_cpu, n / max(time.process_time() - c, 1e-9))
                    rows.append([label, P, "numba" if kernel else "numpy", f"{best:,.0f}", f"{best_cpu:,.0f}",
                                 f"{bound:,.0f}", f"{best / bound:.0%}", f"{best / EVALS_BEFORE_NORMALS:.0%}",
                                 f"{best / EVALS_WITH_NORMALS:.0%}"])
                    rec.append(dict(threads=label, population=P, kernel=kernel, evals_per_s=best,
                                    evals_per_cpu_s=best_cpu, gemm_bound=bound))
    obj.use_kernel = True
    set_population_threads(1)
    # the gradient path (SGD): 100 points
    pts = np.arange(100)
    t = time.perf_counter()
    n = 0
    while time.perf_counter() - t < 1.0:
        obj.energy_and_gradient(lay.x_init, pts)
        n += 1
    grad_rate = n / (time.perf_counter() - t)
    print("\n### Batched objective speed (K = 2000 points, 99 + 99 components, 512x512 photo)\n")
    print(_md(rows, ["threads", "P", "kernel", "evals / s", "evals / CPU s", "GEMM bound now (evals / s)",
                     "fraction of bound now", f"vs {EVALS_BEFORE_NORMALS:,} (2 GEMMs)",
                     f"vs {EVALS_WITH_NORMALS:,} (3 GEMMs, before)"]))
    print(f"\nGradient (SGD, 100 points): {grad_rate:,.0f} evaluations+gradients / s. "
          f"Load average: {open('/proc/loadavg').read().split()[:3]}", flush=True)
    results["speed"] = {"records": rec, "gradient_per_s": grad_rate,
                        "loadavg": open("/proc/loadavg").read().split()[:3]}


#: Evaluations per second of the batched objective at P = 100 before the shape-dependent normals
#: (two GEMMs) and with them (three), single thread, quiet machine (docs/speed.md).
EVALS_BEFORE_NORMALS, EVALS_WITH_NORMALS = 29_000, 16_900


def _e2e_photos(set_name: str, n: int) -> list:
    """``n`` photos of a set, alternating its conditions (frontal, turned, expressive, ...)."""
    from engine.bench._sets import load_set

    photos = load_set(set_name)
    by_condition: dict = {}
    for p in photos:
        by_condition.setdefault(p.condition, []).append(p)
    picked, i = [], 0
    while len(picked) < min(n, len(photos)):
        for cond in sorted(by_condition):
            if i < len(by_condition[cond]) and len(picked) < n:
                picked.append(by_condition[cond][i])
        i += 1
    return picked


def _e2e_run(photo, out_dir: Path, seed: int, model: str | None) -> dict:
    """One ``facefit fit`` in a fresh interpreter: wall, CPU (with children), load, step timings."""
    import os
    import subprocess

    cmd = [sys.executable, "-m", "facefit.cli", "fit", str(photo.image), "--out", str(out_dir), "--quiet",
           "--seed", str(seed)] + (["--model", model] if model else [])
    load0 = os.getloadavg()[0]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if done.returncode != 0:
        raise SystemExit(f"facefit fit {photo.image} failed:\n{done.stderr[-2000:]}")
    report = json.loads((out_dir / "report.json").read_text())
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return dict(photo=photo.name, set=photo.set, wall=wall, cpu=cpu, load=[load0, os.getloadavg()[0]],
                timings=report["timings"], energy=report["energy"], evaluations=report["evaluations"])


def run_e2e(args, results):
    """End to end with detection, a fresh process per photo (start-up, model load and outputs included)."""
    import tempfile

    rows, recs = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for set_name in args.e2e_sets:
            set_recs = []
            for photo in _e2e_photos(set_name, args.e2e_photos):
                rec = _e2e_run(photo, Path(tmp) / photo.name, args.seed, args.model)
                set_recs.append(rec)
                if args.verbose:
                    tm = rec["timings"]
                    print(f"  {set_name} {rec['photo']}: wall {rec['wall']:.2f} s, CPU {rec['cpu']:.2f} s, load "
                          f"{rec['load'][0]:.2f}-{rec['load'][1]:.2f}; fit {tm['total']:.2f} (landmarks "
                          f"{tm.get('landmarks', 0):.2f}, pose {tm.get('pose', 0):.2f}, optimise "
                          f"{tm.get('optimise', 0):.2f}), E {rec['energy']:.6g}", flush=True)
            recs += set_recs
            med = lambda key, sub=None: float(np.median([r[key] if sub is None else r[key].get(sub, np.nan)  # noqa: E731
                                                       for r in set_recs]))
            loads = [v for r in set_recs for v in r["load"]]
            rows.append([set_name, len(set_recs), f"{med('wall'):.2f}", f"{med('cpu'):.2f}",
                         f"{med('timings', 'total'):.2f}", f"{med('timings', 'landmarks'):.2f}",
                         f"{med('timings', 'pose'):.2f}", f"{med('timings', 'optimise'):.2f}",
                         f"{min(loads):.2f}-{max(loads):.2f}"])
    print("\n### End to end: `facefit fit PHOTO --out DIR` (detected landmarks, fresh process each)\n")
    print(_md(rows, ["set", "photos", "wall s (median)", "CPU s (median, with children)", "fit s", "landmarks s",
                     "pose s", "optimise s", "load average"]), flush=True)
    results["e2e"] = {"rows": rows, "records": recs}


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    if "--multi" in argv or "--multi-cost" in argv:
        # the several-photo bench runs on the accuracy bench's sets (xpop, james, strangers)
        from .accuracy import main as accuracy_main
        return accuracy_main(argv)
    p = argparse.ArgumentParser(prog="python -m engine.bench.fit", description=__doc__.split("\n")[0])
    p.add_argument("--multi", action="store_true",
                   help="several photos of one person per fit: `python -m engine.bench.accuracy --multi`, "
                        "which takes the rest of the arguments (--sets, --landmarks, --strangers, ...)")
    p.add_argument("--multi-cost", action="store_true",
                   help="time and memory of several photos: `python -m engine.bench.accuracy --multi-cost`")
    p.add_argument("--methods", nargs="+", default=["ga", "sgd"], choices=[*METHODS, "init", "ga-no-linear"],
                   help="ga-paper: the paper's GA exactly; sgd-plain: Blanz & Vetter's plain SGD steps; init: the "
                        "initial estimate only; ga-no-linear: GA without the linear landmark shape start")
    p.add_argument("--conditions", nargs="+", default=["frontal", "turned"], choices=["frontal", "turned"])
    p.add_argument("--landmarks", nargs="+", default=["with", "without"], choices=["with", "without"])
    p.add_argument("--limit", type=int, default=None, help="first N faces only")
    p.add_argument("--seeds", type=int, default=10, help="random initialisations for the seeds experiment")
    p.add_argument("--seed-image", default="face_00_frontal.jpg")
    p.add_argument("--seed-landmarks", default="with", choices=["with", "without"])
    p.add_argument("--experiments", nargs="+", default=["table", "seeds", "equal-time"],
                   choices=["table", "seeds", "equal-time", "none"])
    p.add_argument("--equal-time-limit", type=int, default=3, help="faces in the equal-time experiment")
    p.add_argument("--speed", action="store_true", help="also run the objective micro-benchmark")
    p.add_argument("--e2e", action="store_true", help="also time `facefit fit` end to end (fresh processes)")
    p.add_argument("--e2e-sets", nargs="+", default=["dev", "xpop"], choices=["dev", "xpop", "james"])
    p.add_argument("--e2e-photos", type=int, default=5, help="photos per set for --e2e")
    p.add_argument("--model", default=None)
    p.add_argument("--options", type=json.loads, default=None, help="FitOptions as JSON")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--bench-dir", default=None)
    p.add_argument("--out", default="bench/results/fit.json")
    p.add_argument("-v", "--verbose", action="store_true")
    args = p.parse_args(argv)

    from engine._paths import shared_dir

    bench_dir = Path(args.bench_dir) if args.bench_dir else shared_dir() / "data" / "benchmark" / "dev"
    results: dict = {"args": {k: v for k, v in vars(args).items()}}
    model = None
    if set(args.experiments) - {"none"}:
        model, path = _load_model(args.model)
        results["model"] = path
        print(f"model: {path} ({model.n_vertices} vertices, {model.n_shape}+{model.n_colour} components)")
    if "table" in args.experiments:
        run_table(args, model, bench_dir, results)
    if "seeds" in args.experiments:
        run_seeds(args, model, bench_dir, results)
    if "equal-time" in args.experiments:
        run_equal_time(args, model, bench_dir, results)
    if args.speed:
        if model is None:
            try:
                model, _ = _load_model(args.model)
            except SystemExit:
                model = None
        run_speed(args, model, results)
    if args.e2e:
        run_e2e(args, results)
    results["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"\npeak RSS {results['peak_rss_mb']:.0f} MB")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=1, default=lambda o: np.asarray(o).tolist()))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()

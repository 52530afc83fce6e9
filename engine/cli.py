"""``facefit fit`` (one photo or several of one person → mesh.glb, report.json, overlay.png, neutral.glb and
overlay_2.png, … for further photos) and ``facefit bench ...``.

Registered into the ``facefit`` command by :mod:`facefit.cli` through :func:`register`.
Errors the user can fix (a missing or non-image file, a photo without a face, a bad model file,
bad landmarks or options) print one line ``facefit fit: error: ...`` and exit with code 2.
"""

from __future__ import annotations

import argparse
import gc
import importlib
import os
import sys
from pathlib import Path

#: ``facefit bench NAME`` → module with ``main(argv) -> int``.
BENCHMARKS = {
    "fit": "engine.bench.fit",
    "landmarks": "engine.bench.landmarks",
    "model": "engine.bench.model_quality",
}

EXIT_USAGE = 2


class CommandError(Exception):
    """A problem the user can fix; printed as one line, exit code 2."""


def register(subparsers) -> None:
    """Add the ``fit`` and ``bench`` sub-commands to the ``facefit`` parser."""
    from engine._paths import default_model_path

    fit = subparsers.add_parser(
        "fit", help="fit the morphable model to a photo: writes mesh.glb, report.json, overlay.png, neutral.glb",
        description="Fit the 3D morphable model to a face photo, or to several photos of one person. Writes "
                    "OUT/mesh.glb (binary glTF, metres), OUT/report.json, OUT/overlay.png and OUT/neutral.glb "
                    "(the identity without expression); OUT/overlay_2.png, ... for further photos.")
    fit.add_argument("photo", type=Path, nargs="+",
                     help="the photo (JPEG, PNG or WebP); several photos of one person make one fit (one "
                          "identity; overlay.png for the first photo, overlay_2.png, ... for the others)")
    marks = fit.add_mutually_exclusive_group()
    marks.add_argument("--landmarks", type=Path, metavar="PTS|JSON", nargs="+",
                       help="68 iBUG landmarks: a .pts file (1-based) or a JSON array of 68 [x, y] (0-based "
                            "pixels), one per photo in the photos' order ('detect' for a photo to detect "
                            "them, 'none' for none); default: detect them automatically")
    marks.add_argument("--no-landmarks", action="store_true",
                       help="photo only, no landmark term (the paper's setting)")
    fit.add_argument("--method", choices=("ga", "sgd"), default="ga",
                     help="optimiser: the paper's improved GA (default) or Blanz & Vetter SGD")
    fit.add_argument("--model", type=Path, default=None,
                     help=f"morphable model .npz (default: {default_model_path()}; $FACEFIT_MODEL)")
    fit.add_argument("--seed", type=int, default=None, help="random seed (default: the fit options' seed)")
    fit.add_argument("--population", type=int, default=None, help="GA population size")
    fit.add_argument("--generations", type=int, default=None, help="GA generations")
    fit.add_argument("--iterations", type=int, default=None, help="SGD iterations")
    fit.add_argument("--time-limit", type=float, default=None, metavar="S", help="stop the optimiser after S seconds")
    fit.add_argument("--max-pixels", type=int, default=None, help="refuse photos with more pixels than this")
    fit.add_argument("--focal", type=float, default=None, metavar="PX",
                     help="the camera's focal length in pixels (default: from the photo's EXIF, else "
                          "estimated under a prior over real cameras)")
    fit.add_argument("--landmark-convention", choices=("2d", "3d"), default=None,
                     help="2d: jaw points on the face's outline (a detector, a person annotating the photo); "
                          "3d: projections of fixed 3D points (the benchmarks' .pts). Default: detected 2d, "
                          "given 3d")
    fit.add_argument("--same-moment", action="store_true",
                     help="several photos taken at one moment (a stereo pair, a camera rig): one expression "
                          "for all of them, and the photos compared with each other through the shape "
                          "(default: each photo its own expression)")
    fit.add_argument("--keep-all-photos", action="store_true",
                     help="several photos: keep every photo in the shared identity, the identity check off "
                          "(default: a photo that shows somebody else on strong evidence is left out, with a "
                          "warning; on weaker evidence it is kept, with a warning)")
    fit.add_argument("--texture", choices=("photo", "model"), default="photo",
                     help="mesh.glb's texture: the photo's own, shading undone (default), or the colour model's")
    fit.add_argument("--threads", type=int, choices=(1, 2), default=None,
                     help="threads evaluating the optimiser's population (the fit's results do not depend on it; "
                          "its other steps stay on one thread). Default: 2 on a machine with 2 or more CPUs that "
                          "are not busy (1-minute load average below CPUs - 0.5), else 1")
    fit.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder (created if needed)")
    fit.add_argument("--quiet", action="store_true", help="no progress bar")
    fit.set_defaults(func=run_fit)

    bench = subparsers.add_parser(
        "bench", help="run a benchmark (fit, landmarks, model)",
        description="Run a benchmark module; the remaining arguments go to it (e.g. facefit bench landmarks --help). "
                    "Without a name, every benchmark runs with its defaults.")
    bench.add_argument("name", nargs="?", choices=sorted(BENCHMARKS), help="which benchmark (default: all)")
    bench.add_argument("args", nargs=argparse.REMAINDER, help="arguments for the benchmark")
    bench.set_defaults(func=run_bench)


def run_bench(args: argparse.Namespace) -> int:
    if args.name is not None:
        module = importlib.import_module(BENCHMARKS[args.name])
        return int(module.main(list(args.args)) or 0)
    status = 0
    for name, module_name in BENCHMARKS.items():
        print(f"## facefit bench {name}\n", flush=True)
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name and module_name.startswith(exc.name):
                print(f"({module_name} is not there; skipped)\n")
                continue
            raise
        status = max(status, int(module.main([]) or 0))
        print()
    return status


def run_fit(args: argparse.Namespace) -> int:
    # The fit and the outputs use BLAS on one thread (FitOptions.threads, export_artefacts); said
    # before numpy loads OpenBLAS, its idle second thread does not spin against the detection child.
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    gc.disable()     # the imports make many objects and little garbage: no collections until the fit
    try:
        return _run_fit(args)
    except CommandError as exc:
        print(f"facefit fit: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    finally:
        gc.enable()
        if "engine.landmarks._detect" in sys.modules:    # a detection the fit did not take (it failed first)
            sys.modules["engine.landmarks._detect"].discard_prefetches()


def _load_model(path: Path):
    from engine.model import ModelFormatError, MorphableModel

    if not path.exists():
        raise CommandError(f"no model file at {path}; build one (facefit model build ...) or pass --model PATH")
    try:
        return MorphableModel.load(path)
    except ModelFormatError as exc:
        raise CommandError(f"bad model file {path}: {exc}") from None
    except (OSError, ValueError, KeyError) as exc:
        raise CommandError(f"cannot read the model file {path} ({type(exc).__name__}: {exc}); "
                           "is it a facefit .npz model?") from None


def _run_fit(args: argparse.Namespace) -> int:
    children = _start_detection(args)     # before anything heavy is imported here
    import numpy as np

    from engine._paths import default_model_path
    from engine.io import ImageError, load_image
    from engine.landmarks import NoFaceError, parse_landmarks
    from engine.landmarks import adopt_prefetch

    for child in children:
        adopt_prefetch(child)

    photos = list(args.photo)
    images = []
    for photo in photos:
        try:
            images.append(load_image(photo, max_pixels=args.max_pixels))
        except ImageError as exc:
            message = str(exc)
            raise CommandError(message if str(photo) in message else f"{photo}: {message}") from None
    model = _load_model(args.model or default_model_path())
    if args.landmarks is not None:
        if len(args.landmarks) != len(photos):
            raise CommandError(f"{len(args.landmarks)} landmark files for {len(photos)} photos: give one per "
                               "photo, in the same order ('detect' or 'none' for a photo without a file)")
        landmarks = []
        for path, image in zip(args.landmarks, images):
            if str(path) in ("detect", "none"):
                landmarks.append("detect" if str(path) == "detect" else None)
                continue
            if not path.exists():
                raise CommandError(f"no such landmarks file: {path}")
            try:
                landmarks.append(parse_landmarks(path, image.shape))
            except ValueError as exc:
                raise CommandError(f"{path}: {exc}") from None
    elif args.no_landmarks:
        landmarks = [None] * len(photos)
    else:
        landmarks = ["detect"] * len(photos)
    options = {key: value for key, value in (("population", args.population), ("generations", args.generations),
                                            ("iterations", args.iterations), ("time_limit", args.time_limit),
                                            ("seed", args.seed), ("landmark_convention", args.landmark_convention))
               if value is not None}
    if args.same_moment:
        options["same_moment"] = True
    if args.keep_all_photos:
        options["identity_check"] = False
    if args.focal is not None:
        options.update(focal=args.focal, focal_source="given")
    else:
        from engine.io import exif_focal_for_photos
        options.update(exif_focal_for_photos([p.read_bytes() for p in photos], [im.shape for im in images]))
    rng = np.random.default_rng(args.seed) if args.seed is not None else None

    from engine.fitting import FitError, FitOptions, fit
    from engine._threads import free_cpus
    from engine.objective import preload_kernels, set_population_threads
    from engine.pose import preload_kernels as preload_pose_kernels
    from engine.output import write_outputs

    preload_kernels()   # numba's kernels load while the landmarks are detected in the other process
    preload_pose_kernels()
    threads_before = set_population_threads(args.threads or free_cpus(1 + _detecting()))
    gc.freeze()  # the collector need not re-scan the imported modules (numba's are large) ...
    gc.enable()

    try:
        fit_options = FitOptions.from_dict(options)
        fit_options.validate()
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    # the model's texture layout: now if the landmark child is still detecting (this process would
    # wait for it anyway), else on the other core once the optimiser runs, under the fit's BLAS limit
    prepare = _prepare_bake(model) if args.texture == "photo" else None
    if prepare is not None and _detecting():
        prepare, _ = None, prepare()
    layout = _Background(prepare)
    progress = ProgressBar(enabled=not args.quiet, method=args.method, on_first=layout.start)
    try:
        result = fit(images, model, method=args.method, landmarks=landmarks, options=fit_options, rng=rng,
                     callback=progress, names=[str(p) for p in photos])
    except NoFaceError as exc:
        raise CommandError(str(exc)) from None
    except FitError as exc:  # input the fit cannot use; anything else is a bug and keeps its traceback
        raise CommandError(str(exc)) from None
    finally:
        progress.close()
        layout.join()
        set_population_threads(threads_before)
    paths = write_outputs(result, model, images, args.out, texture=args.texture)
    energy = getattr(result, "energy", float("nan"))
    for warning in getattr(result, "warnings", []):
        print(f"facefit fit: warning: {warning}", file=sys.stderr)
    print(f"fitted {' + '.join(map(str, photos))} with {args.method} in {getattr(result, 'seconds', float('nan')):.2f} s "
          f"(E = {energy:.6g}, {getattr(result, 'evaluations', '?')} evaluations)")
    for name, path in paths.items():
        print(f"  {name:12s} {path}")
    gc.freeze()      # ... nor the fit's objects as the interpreter exits
    return 0


def _start_detection(args: argparse.Namespace) -> list:
    """Start detecting the landmarks of the photos that need them, one child process per photo
    that reads the photo itself, while this one imports the fitting code and loads the model; the
    fit then takes a child's landmarks for the image with its pixels (digest), so they are the ones
    ``detect_landmarks`` finds here (:func:`engine.landmarks._detect.adopt_prefetch`). Uses no
    numpy: the children start before this process has imported anything heavy."""
    import subprocess

    if args.no_landmarks:
        return []
    wanted = ([str(p) == "detect" for p in args.landmarks] if args.landmarks is not None
              else [True] * len(args.photo))
    env = dict(os.environ)
    package_root = str(Path(__file__).resolve().parents[1])
    env["PYTHONPATH"] = os.pathsep.join(p for p in (package_root, env.get("PYTHONPATH")) if p)
    code = "from engine.landmarks import prefetch_file_child; prefetch_file_child()"  # child_command()
    children = []
    for photo, detect in zip(args.photo, wanted):
        if detect:
            try:
                children.append(subprocess.Popen(
                    [sys.executable, "-c", code, str(photo), str(args.max_pixels or "none")],
                    stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=env))
            except OSError:  # then the fit detects it itself
                pass
    return children


def _detecting() -> bool:
    detect = sys.modules.get("engine.landmarks._detect")
    return detect is not None and detect.prefetch_pending()


def _prepare_bake(model):
    def prepare() -> None:
        from engine.output import one_blas_thread, prepare_bake

        with one_blas_thread():   # as the outputs would make it
            prepare_bake(model)
    return prepare


class _Background:
    """``work()`` on a thread from :meth:`start` (once); :meth:`join` waits for it. An error there only
    loses the head start: the outputs then do the work themselves."""

    def __init__(self, work) -> None:
        self.work, self.thread = work, None

    def start(self) -> None:
        if self.work is not None and self.thread is None:
            import threading
            self.thread = threading.Thread(target=self._run, name="facefit-prepare", daemon=True)
            self.thread.start()

    def _run(self) -> None:
        try:
            self.work()
        except Exception:  # pragma: no cover - redone (and reported) by the outputs
            pass

    def join(self) -> None:
        if self.thread is not None:
            self.thread.join()


class ProgressBar:
    """tqdm progress bar driven by the fit callback (``FitProgress``: fraction, best_energy, ...);
    ``on_first()`` runs at the first report (the optimiser has started). ``facefit fit --server``
    drives it from the service's status documents."""

    def __init__(self, enabled: bool, method: str, on_first=None) -> None:
        self.on_first = on_first
        self.method = method
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=1000, desc=f"fit ({method})", unit="‰", leave=False, file=sys.stderr,
                            bar_format="{desc}: {percentage:3.0f}%|{bar}| {elapsed}<{remaining}{postfix}")
        self.done = 0

    def state(self, text: str | None) -> None:
        """Say what the fit is doing besides progressing (``"queued"``), or nothing (None)."""
        if self.bar is not None:
            self.bar.set_description_str(f"fit ({self.method}{', ' + text if text else ''})", refresh=True)

    def __call__(self, progress) -> None:
        if self.on_first is not None:
            start, self.on_first = self.on_first, None
            start()
        if self.bar is None:
            return None
        fraction = min(max(float(getattr(progress, "fraction", 0.0) or 0.0), 0.0), 1.0)
        step = int(round(fraction * 1000)) - self.done
        if step > 0:
            self.bar.update(step)
            self.done += step
        best = getattr(progress, "best_energy", None)
        if best is not None:
            self.bar.set_postfix_str(f"E={best:.4g} it={getattr(progress, 'iteration', '?')}", refresh=False)
        return None  # never stops the fit

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None

"""``facefit model ...``: build, inspect and import morphable models.

    facefit model build SCANS --out PATH [--registered-dir DIR] [--components 99]
                        [--method resample|nricp] [--limit N] [--processes 2]
    facefit model info PATH [--json]
    facefit model import-ict DIR --out PATH
    facefit model import-sfm DIR --out PATH
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

#: component counts for which ``info`` reports the variance explained
VARIANCE_KS = (1, 10, 50, 99)


#: command → (importer function name, what it converts, the folder argument's help)
_IMPORTERS = {
    "import-ict": ("import_ict", "ICT-FaceKit", "folder with ict_face_light.npz"),
    "import-sfm": ("import_sfm", "the Surrey Face Model", "folder with sfm_shape_3448.bin and ibug_to_sfm.txt"),
}


def register(subparsers) -> None:
    """Add the ``model`` command and its sub-commands to the ``facefit`` parser."""
    model = subparsers.add_parser("model", help="build, inspect and import morphable models",
                                  description="Build, inspect and import morphable models (.npz).")
    sub = model.add_subparsers(dest="model_command", metavar="SUBCOMMAND", required=True)

    build = sub.add_parser("build", help="build a model from prototype scans",
                           description="Register the scans into one topology, remove their pose "
                                       "(Procrustes) and do PCA of shape and colour.")
    build.add_argument("scans", help="folder of scan_XXX.ply with scan_XXX.lmk.txt beside them")
    build.add_argument("--out", required=True, help="model file to write (.npz)")
    build.add_argument("--registered-dir", help="also write every registered scan there (PLY)")
    build.add_argument("--components", type=int, default=99, help="components to keep (default 99)")
    build.add_argument("--method", choices=["resample", "nricp"], default="resample",
                       help="registration: the paper's patch resampling (default) or the NICP baseline")
    build.add_argument("--limit", type=int, help="use only the first N scans")
    build.add_argument("--processes", type=int, default=2, help="worker processes (default 2)")
    build.add_argument("--procrustes", choices=["rigid", "similarity"], default="rigid",
                       help="pose removal before PCA (default rigid: keeps face size)")
    build.add_argument("--quiet", action="store_true", help="no progress bar")
    build.set_defaults(func=_cmd_build)

    info = sub.add_parser("info", help="print a model's sizes, variance explained and provenance")
    info.add_argument("path", help="model file (.npz)")
    info.add_argument("--json", action="store_true", help="print JSON instead of text")
    info.set_defaults(func=_cmd_info)

    for command, (_, label, folder_help) in _IMPORTERS.items():
        importer = sub.add_parser(command, help=f"convert {label} (shape only) to a facefit model")
        importer.add_argument("folder", help=folder_help)
        importer.add_argument("--out", required=True, help="model file to write (.npz)")
        importer.set_defaults(func=_cmd_import)


def _fail(command: str, exc: BaseException) -> int:
    print(f"facefit model {command}: error: {exc}", file=sys.stderr)
    return 2


def _cmd_build(args: argparse.Namespace) -> int:
    from engine.registration import RegistrationUnavailable

    from ._build import build_model

    try:
        model = build_model(args.scans, method=args.method, n_components=args.components,
                            limit=args.limit, registered_dir=args.registered_dir,
                            processes=args.processes, progress=not args.quiet,
                            procrustes=args.procrustes)
    except (RegistrationUnavailable, ValueError, FileNotFoundError, RuntimeError) as exc:
        return _fail("build", exc)
    model.save(args.out)
    prov = model.provenance
    print(f"wrote {args.out}: {model.n_vertices} vertices, {model.n_shape} shape + {model.n_colour} colour "
          f"components from {prov['scan_count']} scans ({prov['method']}) in {prov['build_seconds']:.1f} s, "
          f"peak memory {prov['build_peak_memory_mb']:.0f} MB, registered landmark error "
          f"{prov['registered_landmark_error_mm']['mean']:.2f} mm")
    return 0


def variance_explained(std: np.ndarray, total: float | None, ks=VARIANCE_KS) -> dict[int, float | None]:
    """Fraction of ``total`` variance explained by the first k components, for each k."""
    if not total or len(std) == 0:
        return {k: None for k in ks}
    cum = np.cumsum(np.asarray(std, np.float64) ** 2) / total
    return {k: float(cum[min(k, len(cum)) - 1]) for k in ks}


def describe(model) -> dict:
    """``model.info()`` plus variance explained at 1/10/50/99 components (JSON-serialisable)."""
    info = model.info()
    prov = model.provenance
    info["shape_only"] = not model.has_colour
    for key, std in (("shape", model.shape_std), ("colour", model.colour_std)):
        info[f"{key}_variance_explained_by"] = {
            str(k): v for k, v in variance_explained(std, prov.get(f"{key}_total_variance")).items()}
    return info


def _cmd_info(args: argparse.Namespace) -> int:
    from ._format import ModelFormatError, MorphableModel

    try:
        model = MorphableModel.load(args.path)
    except (ModelFormatError, FileNotFoundError) as exc:
        return _fail("info", exc)
    info = describe(model)
    if args.json:
        print(json.dumps(info, indent=2, sort_keys=True, default=str))
        return 0
    prov = info.pop("provenance")
    print(f"{args.path}")
    print(f"  method:      {info['method']}" + ("   [SHAPE ONLY: no colour model]" if info["shape_only"] else ""))
    print(f"  licence:     {info['licence']}")
    print(f"  vertices:    {info['vertices']}   triangles: {info['triangles']}   units: {info['units']}")
    print(f"  components:  shape {info['shape_components']}, colour {info['colour_components']}")
    for key in ("shape", "colour"):
        ve = info[f"{key}_variance_explained_by"]
        if all(v is None for v in ve.values()):
            if info[f"{key}_components"]:
                print(f"  {key} variance explained: unknown (no total variance in the provenance)")
            continue
        cells = "  ".join(f"{k}: {100 * v:.1f}%" for k, v in ve.items())
        print(f"  {key} variance explained by k components:  {cells}")
    if prov.get("orthonormal") is False:
        print("  note: the shape basis is not orthonormal (imported); variance explained is approximate")
    print("  provenance:")
    for key in sorted(prov):
        value = prov[key]
        if key == "scans" and isinstance(value, list) and len(value) > 6:
            value = f"{len(value)} scans: {', '.join(value[:3])} ... {value[-1]}"
        text = json.dumps(value, default=str) if not isinstance(value, str) else value
        if len(text) > 200:
            text = text[:197] + "..."
        print(f"    {key}: {text}")
    return 0


def _cmd_import(args: argparse.Namespace) -> int:
    from . import _importers as importers

    function_name, label, _ = _IMPORTERS[args.model_command]
    try:
        model = getattr(importers, function_name)(args.folder)
    except (ValueError, FileNotFoundError) as exc:
        return _fail(args.model_command, exc)
    model.save(args.out)
    licence = model.provenance.get("licence", "see provenance")
    print(f"wrote {args.out}: {label}, {model.n_vertices} vertices, {model.n_shape} shape components "
          f"(shape only; licence: {licence})")
    return 0


__all__ = ["register", "describe", "variance_explained"]

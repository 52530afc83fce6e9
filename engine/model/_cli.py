"""``facefit model ...``: build, inspect and import morphable models.

    facefit model build SCANS --out PATH [--registered-dir DIR] [--components 99]
                        [--method resample|nricp] [--limit N] [--processes 2]
                        [--expressions ict|none] [--expression-components 20] [--ict DIR]
    facefit model add-expressions IN OUT [--expression-components 20] [--ict DIR]
                        [--transfer correspondence|surface]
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
    build.add_argument("--prior", choices=["sample", "out-of-sample"], default="sample",
                       help="each component's std: the scans' own spread, or a held-out scan's (leave-one-out)")
    build.add_argument("--identity", choices=["neutral", "as-scanned"], default=None,
                       help="neutral (default with expressions): each scan's expression removed before PCA, "
                            "so that identity components do not open the mouth; as-scanned: the scans as they are")
    build.add_argument("--expressions", choices=["ict", "none"], default=None,
                       help="add the ICT-FaceKit expression space (default: ict when its folder is present)")
    _expression_options(build)
    build.set_defaults(func=_cmd_build)

    add = sub.add_parser("add-expressions", help="add the ICT-FaceKit expression space to a model file",
                         description="Transfer the 53 ICT-FaceKit expression shapes to the model's vertices "
                                     "and keep the PCA of them under a blendshape-weight prior (docs/model.md, "
                                     "'Expressions'). The identity and colour arrays are copied unchanged.")
    add.add_argument("input", help="model file (.npz, version 1 or 2)")
    add.add_argument("output", help="model file to write (.npz, version 2; may be the input)")
    add.add_argument("--transfer", choices=["correspondence", "surface"], default=None,
                     help="how shapes reach the vertices (default: correspondence for NICP models, else surface)")
    _expression_options(add)
    add.set_defaults(func=_cmd_add_expressions)

    info = sub.add_parser("info", help="print a model's sizes, variance explained and provenance")
    info.add_argument("path", help="model file (.npz)")
    info.add_argument("--json", action="store_true", help="print JSON instead of text")
    info.set_defaults(func=_cmd_info)

    for command, (_, label, folder_help) in _IMPORTERS.items():
        importer = sub.add_parser(command, help=f"convert {label} (shape only) to a facefit model")
        importer.add_argument("folder", help=folder_help)
        importer.add_argument("--out", required=True, help="model file to write (.npz)")
        importer.set_defaults(func=_cmd_import)


def _expression_options(parser) -> None:
    from ._expressions import DEFAULT_COMPONENTS

    parser.add_argument("--expression-components", type=int, default=DEFAULT_COMPONENTS,
                        help=f"expression components to keep (default {DEFAULT_COMPONENTS})")
    parser.add_argument("--ict", help="ICT-FaceKit folder (default <shared>/models/ict-facekit)")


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
                            procrustes=args.procrustes, expressions=args.expressions or "auto",
                            n_expression=args.expression_components, ict_dir=args.ict, prior=args.prior,
                            identity=args.identity or "auto")
    except (RegistrationUnavailable, ValueError, FileNotFoundError, RuntimeError) as exc:
        return _fail("build", exc)
    model.save(args.out)
    prov = model.provenance
    print(f"wrote {args.out}: {model.n_vertices} vertices, {model.n_shape} shape + {model.n_colour} colour "
          f"components from {prov['scan_count']} scans ({prov['method']}) in {prov['build_seconds']:.1f} s, "
          f"peak memory {prov['build_peak_memory_mb']:.0f} MB, registered landmark error "
          f"{prov['registered_landmark_error_mm']['mean']:.2f} mm")
    print(f"  {_expression_summary(model)}")
    print(f"  {_identity_summary(model)}")
    return 0


def _identity_summary(model) -> str:
    """The identity's source and how far its components and mean open the inner lips."""
    from ._neutralise import lip_gap_per_sigma, lip_gaps

    record = model.provenance.get("identity") or {}
    per_sigma = np.abs(lip_gap_per_sigma(model.shape_basis, model.shape_std, model.landmarks)) \
        if len(model.landmarks) == 68 and model.n_shape else np.zeros(0)
    if not len(per_sigma):
        return f"identity: {record.get('source', 'as-scanned')}"
    top = np.argsort(per_sigma)[::-1][:3]
    worst = ", ".join(f"#{k + 1} {per_sigma[k]:.2f}" for k in top)
    gap = lip_gaps(model.shape_mean, model.landmarks).mean()
    return (f"identity: {record.get('source', 'as-scanned')}; inner-lip gap change per σ, largest: {worst} mm; "
            f"{int(np.sum(per_sigma > 0.5))} of {len(per_sigma)} components above 0.5 mm/σ; "
            f"mean face's gap {gap:.2f} mm")


def _expression_summary(model) -> str:
    if not model.has_expressions:
        return "expressions: none"
    ex = model.provenance.get("expressions", {})
    explained = ex.get("variance_explained") or [None]
    share = f", {100 * explained[-1]:.1f}% of the prior's variance" if explained[-1] is not None else ""
    return (f"expressions: {model.n_expression} components ({ex.get('transfer', {}).get('method', '?')} transfer "
            f"of ICT-FaceKit{share}, {ex.get('seconds', '?')} s)")


def _cmd_add_expressions(args: argparse.Namespace) -> int:
    from ._expressions import add_ict_expressions
    from ._format import ModelFormatError, MorphableModel

    try:
        model = MorphableModel.load(args.input)
        model = add_ict_expressions(model, args.ict, n_components=args.expression_components,
                                    method=args.transfer)
    except (ModelFormatError, ValueError, FileNotFoundError) as exc:
        return _fail("add-expressions", exc)
    model.save(args.output)  # save() writes a temporary file and renames it: OUT may be IN
    print(f"wrote {args.output}: {_expression_summary(model)}")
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
    print(f"  components:  shape {info['shape_components']}, colour {info['colour_components']}, "
          f"expression {info['expression_components']}")
    print(f"  {_identity_summary(model)}")
    if model.has_expressions:
        print(f"  {_expression_summary(model)}")
        print(f"  expression components: {', '.join(model.expression_names)}")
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
        if key == "expressions" and isinstance(value, dict):  # the weight table is long: its gist
            value = {k: v for k, v in value.items() if k in ("source", "transfer", "components", "seconds")}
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

"""Photo vs model texture: how well the textured mesh, rendered back, reproduces the photo.

For each photo of a benchmark folder (default ``../shared/data/benchmark/dev``, given ``.pts``):
fit (default GA, seed 0), bake the ``photo`` texture (:func:`engine.output.bake_photo_texture`)
and the ``model`` texture (the vertex colours, :func:`engine.output.bake_texture`), render the mesh
with each texture and the fitted camera and light, and compare with the photo over the pixels the
fitted face covers: mean absolute difference per channel and RMS, in 8-bit levels.

``python -m engine.bench.texture [--limit N] [--size 512] [--pictures DIR]`` prints a markdown
table and writes ``bench/results/texture.json``; ``--pictures`` writes photo | photo texture |
model texture strips (built from the shared data: never commit them). ``--synthetic PNG`` draws the
same strip for a face rendered from the procedural synthetic model (committable).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def render_textured(vertices, triangles, uv, texture, camera, light, background=None):
    """Render a UV-textured mesh: the per-pixel albedo is read from ``texture`` (bilinear), then
    shaded like :func:`engine.render.render`. Returns ``(image float32 [0, 1], mask)``."""
    from engine.output import bilinear
    from engine.render import render, shade, vertex_normals

    base = render(vertices, None, triangles, camera, None, background=background)
    image, mask = base.image, base.mask
    if not mask.any():
        return image, mask
    tri = np.asarray(triangles)
    corners = tri[base.triangle_ids[mask]]
    b = base.barycentric[mask].astype(np.float64)
    st = np.einsum("mk,mkc->mc", b, np.asarray(uv, np.float64)[corners])
    size_v, size_u = texture.shape[:2]
    # texel centres: u·S − 0.5 across, (1 − v)·S − 0.5 down (row 0 is v = 1), as the bake
    albedo = bilinear(texture.astype(np.float64) / 255.0, st[:, 0] * size_u - 0.5, (1 - st[:, 1]) * size_v - 0.5)
    xc = camera.to_camera(np.asarray(vertices, np.float64))
    n = np.einsum("mk,mkc->mc", b, vertex_normals(xc, tri)[corners])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    p = np.einsum("mk,mkc->mc", b, xc[corners])
    view = -p / np.maximum(np.linalg.norm(p, axis=1, keepdims=True), 1e-12)
    image[mask] = np.clip(shade(albedo, n, view, light), 0.0, 1.0)
    return image, mask


def compare(photo, result, model, size=512):
    """Per-texture colour differences (8-bit levels) over the fitted face; and the renders."""
    from engine.output import PhotoView, bake_photo_texture, bake_texture, disc_uv

    uv = model.uv if model.uv is not None else disc_uv(model.shape_mean, model.triangles)
    t0 = time.perf_counter()
    baked = bake_photo_texture(result.vertices, result.colours, model.triangles, uv,
                               [PhotoView(photo, result.camera, result.light)], size=size)
    bake_s = time.perf_counter() - t0
    textures = {"photo": baked.image, "model": bake_texture(uv, result.colours, model.triangles, size)}
    target = photo.astype(np.float64) / 255.0
    row, renders = {"bake_s": bake_s, "photo_fraction": baked.photo_fraction}, {}
    for name, tex in textures.items():
        image, mask = render_textured(result.vertices, model.triangles, uv, tex, result.camera, result.light,
                                      background=photo)
        diff = (image[mask] - target[mask]) * 255.0
        row[f"{name}_mae"] = float(np.abs(diff).mean())
        row[f"{name}_rms"] = float(np.sqrt((diff ** 2).mean()))
        renders[name] = image
    row["pixels"] = int(mask.sum())
    return row, renders


def _strip(photo, renders) -> np.ndarray:
    return np.concatenate([photo] + [np.round(renders[k] * 255).astype(np.uint8) for k in ("photo", "model")], 1)


def _synthetic_strip(path: Path, size: int) -> None:
    """The strip for a face rendered from the procedural synthetic model, fitted with it."""
    import cv2

    from engine import fit
    from engine.model import synthetic_model
    from engine.render import Camera, Light, render

    model = synthetic_model()
    rng = np.random.default_rng(11)
    vertices = model.shape(rng.normal(0, 0.6, model.n_shape))
    camera = Camera(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, 600.0], 500.0, 127.5, 127.5, 256, 256)
    # a photo with detail the colour model cannot express: a stripe pattern on the albedo
    albedo = np.clip(model.colour(rng.normal(0, 0.8, model.n_colour)), 0, 1)
    albedo = albedo * (0.85 + 0.15 * np.sign(np.sin(vertices[:, 0] / 6.0)))[:, None]
    photo = render(vertices, albedo, model.triangles, camera, Light(direction=[0.3, -0.3, -1.0]),
                   background=(0.35, 0.4, 0.45)).to_uint8()
    result = fit(photo, model, method="ga", landmarks=camera.project(vertices[model.landmarks]), rng=0)
    row, renders = compare(photo, result, model, size)
    cv2.imwrite(str(path), _strip(photo, renders)[..., ::-1])
    print(f"wrote {path} (photo | photo texture | model texture; MAE {row['photo_mae']:.1f} vs "
          f"{row['model_mae']:.1f} levels)")


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m engine.bench.texture", description=__doc__.split("\n")[0])
    p.add_argument("--bench-dir", default=None)
    p.add_argument("--model", default=None)
    p.add_argument("--limit", type=int, default=None, help="first N photos only")
    p.add_argument("--size", type=int, default=512, help="texture size (texels)")
    p.add_argument("--pictures", default=None, metavar="DIR", help="write photo | photo texture | model texture strips")
    p.add_argument("--synthetic", default=None, metavar="PNG", help="only draw the synthetic-model strip")
    p.add_argument("--out", default="bench/results/texture.json")
    args = p.parse_args(argv)
    if args.synthetic:
        _synthetic_strip(Path(args.synthetic), args.size)
        return 0

    import cv2

    from engine import fit, load_image, read_pts
    from engine._paths import default_model_path, shared_dir
    from engine.model import load_model

    folder = Path(args.bench_dir) if args.bench_dir else shared_dir() / "data" / "benchmark" / "dev"
    model = load_model(args.model or default_model_path())
    photos = sorted(folder.glob("face_*_*.jpg"))[:args.limit]
    rows = []
    for path in photos:
        image = load_image(path)
        result = fit(image, model, method="ga", landmarks=read_pts(path.with_suffix(".pts")), rng=0)
        row, renders = compare(image, result, model, args.size)
        row["image"] = path.name
        rows.append(row)
        print(f"{path.name}: photo {row['photo_mae']:.2f} / model {row['model_mae']:.2f} levels "
              f"(photo fraction {row['photo_fraction']:.2f}, bake {row['bake_s']:.2f} s)", flush=True)
        if args.pictures:
            Path(args.pictures).mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(Path(args.pictures) / path.with_suffix(".png").name), _strip(image, renders)[..., ::-1])
    print("\n| condition | photos | photo texture MAE / RMS (levels) | model texture MAE / RMS (levels) | "
          "texels from the photo | bake s (median) |\n|---|---|---|---|---|---|")
    for cond in ("frontal", "turned", "all"):
        sel = [r for r in rows if cond == "all" or f"_{cond}" in r["image"]]
        if not sel:
            continue
        m = {k: float(np.mean([r[k] for r in sel])) for k in ("photo_mae", "photo_rms", "model_mae", "model_rms",
                                                             "photo_fraction")}
        print(f"| {cond} | {len(sel)} | {m['photo_mae']:.2f} / {m['photo_rms']:.2f} | {m['model_mae']:.2f} / "
              f"{m['model_rms']:.2f} | {m['photo_fraction']:.0%} | {np.median([r['bake_s'] for r in sel]):.2f} |")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"rows": rows, "size": args.size, "model": str(args.model or default_model_path()),
                               "loadavg": open("/proc/loadavg").read().split()[:3]}, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

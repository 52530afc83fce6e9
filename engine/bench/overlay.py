"""What ``overlay.png`` costs: :func:`engine.output.render_overlay` on a photo's own size and on 12 MP.

A short seeded GA fit (``models/default.npz``, ``face_00_frontal`` of ``../shared/data/benchmark/dev`` with
its ``.pts``); the same fit is then seen by a camera scaled to 4000 × 3000 (the photo enlarged with it, so the
face covers the same share of the picture) and drawn at the default ``OVERLAY_MAX_PIXELS`` and at full size.

``python -m engine.bench.overlay [--repeats 5]`` prints a markdown table (wall and CPU ms, medians; PNG bytes)
and writes ``bench/results/overlay.json``.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np


def enlarged(photo, view, width: int, height: int):
    """The photo and the fit's view at ``width × height`` (aspect kept, the photo centred)."""
    import cv2

    s = min(width / photo.shape[1], height / photo.shape[0])
    shift = np.array([(width - photo.shape[1] * s) / 2, (height - photo.shape[0] * s) / 2])
    cam = view.camera
    camera = replace(cam, focal=cam.focal * s, cx=(cam.cx + 0.5) * s - 0.5 + shift[0],
                     cy=(cam.cy + 0.5) * s - 0.5 + shift[1], width=width, height=height)
    moved = lambda p: None if p is None else (np.asarray(p) + 0.5) * s - 0.5 + shift   # noqa: E731
    canvas = cv2.resize(photo, (round(photo.shape[1] * s), round(photo.shape[0] * s)), interpolation=cv2.INTER_LINEAR)
    big = np.zeros((height, width, 3), np.uint8)
    x0, y0 = np.round(shift).astype(int)
    big[y0:y0 + canvas.shape[0], x0:x0 + canvas.shape[1]] = canvas[:height - y0, :width - x0]
    return big, replace(view, camera=camera, landmarks2d_input=moved(view.landmarks2d_input),
                        landmarks2d_fitted=moved(view.landmarks2d_fitted))


def timed(fn, repeats: int) -> dict:
    """Median wall and CPU milliseconds of ``fn()`` over ``repeats`` calls (after one warm-up), its last value."""
    value = fn()
    wall, cpu = [], []
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        value = fn()
        wall.append(time.perf_counter() - w)
        cpu.append(time.process_time() - c)
    return {"wall_ms": 1000 * float(np.median(wall)), "cpu_ms": 1000 * float(np.median(cpu)), "value": value}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m engine.bench.overlay", description=__doc__.split("\n")[0])
    p.add_argument("--model", default=None)
    p.add_argument("--photo", default=None, help="default: face_00_frontal.jpg of the dev benchmark (with its .pts)")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--out", default="bench/results/overlay.json")
    args = p.parse_args(argv)

    import os

    from engine import fit, load_image, read_pts
    from engine._paths import default_model_path, shared_dir
    from engine.model import load_model
    from engine.output import OVERLAY_MAX_PIXELS, overlay_size, render_overlay

    photo_path = Path(args.photo or shared_dir() / "data" / "benchmark" / "dev" / "face_00_frontal.jpg")
    model = load_model(args.model or default_model_path())
    photo = load_image(photo_path)
    result = fit(photo, model, landmarks=read_pts(photo_path.with_suffix(".pts")),
                 options={"seed": 1, "time_limit": 2})
    big, big_view = enlarged(photo, result.views[0], 4000, 3000)
    cases = [(f"{photo.shape[1]} × {photo.shape[0]}", photo, result.views[0], OVERLAY_MAX_PIXELS),
             ("4000 × 3000", big, big_view, OVERLAY_MAX_PIXELS), ("4000 × 3000, full size", big, big_view, 12_000_000)]
    rows = []
    print(f"overlay.png of {photo_path.name}, {model.n_triangles} triangles, {os.cpu_count()} CPUs, "
          f"load {os.getloadavg()[0]:.1f}\n")
    print("| photo | overlay | wall ms | CPU ms | PNG bytes |\n|---|---|---|---|---|")
    for label, image, view, max_pixels in cases:
        t = timed(lambda: render_overlay(image, view, model, max_pixels=max_pixels), args.repeats)
        w, h = overlay_size(view.camera.width, view.camera.height, max_pixels)
        rows.append({"photo": label, "overlay": [w, h], "wall_ms": t["wall_ms"], "cpu_ms": t["cpu_ms"],
                     "png_bytes": len(t["value"])})
        print(f"| {label} | {w} × {h} | {t['wall_ms']:.0f} | {t['cpu_ms']:.0f} | {len(t['value']):,} |")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"photo": photo_path.name, "load": os.getloadavg()[0], "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

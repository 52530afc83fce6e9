"""Benchmark of the patch-resampling correspondence (``python -m engine.bench.resample_quality``).

Registers scans with :class:`engine.registration.resample.PatchResampler`, reports seconds per scan, the
registered-landmark error against the annotated landmarks, the vertex / triangle counts, and renders the
mean of the registered scans (after similarity Procrustes) frontally and in profile to ``out/``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def _vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    face_normals = np.cross(vertices[triangles[:, 1]] - vertices[triangles[:, 0]],
                            vertices[triangles[:, 2]] - vertices[triangles[:, 0]])
    normals = np.zeros_like(vertices)
    for corner in range(3):
        np.add.at(normals, triangles[:, corner], face_normals)
    return normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)


def render_orthographic(vertices: np.ndarray, triangles: np.ndarray, colours: np.ndarray | None = None,
                        *, view: str = "front", size: int = 512, samples_per_pixel: float = 12.0,
                        rng: np.random.Generator | None = None) -> np.ndarray:
    """Render a mesh orthographically with Lambert shading; returns an RGB uint8 image.

    The triangles are splatted as random barycentric samples (about ``samples_per_pixel`` per covered
    pixel) into a z-buffer, so no rasteriser is needed. ``view`` is ``"front"`` (looking down -z) or
    ``"profile"`` (the subject's right side, seen from -x).
    """
    rng = np.random.default_rng(0) if rng is None else rng
    vertices = np.asarray(vertices, np.float64)
    if view == "profile":
        # rotate so that the subject's right cheek (-x) faces the camera (+z)
        rotation = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
        vertices = vertices @ rotation.T
    elif view != "front":
        raise ValueError(f"view must be 'front' or 'profile', not {view!r}")
    normals = _vertex_normals(vertices, triangles)
    lo, hi = vertices[:, :2].min(0), vertices[:, :2].max(0)
    scale = 0.92 * size / (hi - lo).max()
    centre = (lo + hi) / 2
    pix = (vertices[:, :2] - centre) * scale + size / 2
    pix[:, 1] = size - 1 - pix[:, 1]  # image y down
    tri_pix = pix[triangles]
    e1, e2 = tri_pix[:, 1] - tri_pix[:, 0], tri_pix[:, 2] - tri_pix[:, 0]
    area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    counts = np.maximum(1, np.ceil(area * samples_per_pixel)).astype(np.int64)
    tri_ids = np.repeat(np.arange(len(triangles)), counts)
    r1, r2 = rng.random(len(tri_ids)), rng.random(len(tri_ids))
    flip = r1 + r2 > 1
    r1[flip], r2[flip] = 1 - r1[flip], 1 - r2[flip]
    bary = np.stack([1 - r1 - r2, r1, r2], 1)
    corners = triangles[tri_ids]
    p2 = np.einsum("nk,nkd->nd", bary, pix[corners])
    depth = np.einsum("nk,nk->n", bary, vertices[corners, 2])
    normal = np.einsum("nk,nkd->nd", bary, normals[corners])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    if colours is None:
        albedo = np.full((len(tri_ids), 3), 0.8)
    else:
        albedo = np.einsum("nk,nkd->nd", bary, np.asarray(colours, np.float64)[corners])
    light = np.array([0.3, 0.4, 1.0]) / np.linalg.norm([0.3, 0.4, 1.0])
    shade = 0.15 + 0.85 * np.clip(np.abs(normal @ light), 0, 1)
    rgb = np.clip(albedo * shade[:, None], 0, 1)
    ix = np.clip(np.round(p2).astype(np.int64), 0, size - 1)
    flat = ix[:, 1] * size + ix[:, 0]
    order = np.lexsort((-depth, flat))  # per pixel, the nearest (largest z) sample first
    flat_sorted = flat[order]
    first = np.r_[True, flat_sorted[1:] != flat_sorted[:-1]]
    image = np.full((size * size, 3), 1.0)
    image[flat_sorted[first]] = rgb[order[first]]
    return (image.reshape(size, size, 3) * 255).round().astype(np.uint8)


def save_png(path: str | Path, image_rgb: np.ndarray) -> None:
    import cv2

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), image_rgb[:, :, ::-1])


def draw_layout(path: str | Path, layout, size: int = 800) -> None:
    """The patch layout on its chart: corners (blue, named), edges (red where landmarks lie on them)."""
    import cv2

    reference = layout.reference
    img = np.full((size, size, 3), 255, np.uint8)
    scale = size / 180.0

    def px(p):
        return int(size / 2 + p[0] * scale), int(size * 0.52 - p[1] * scale)

    for e, (a, b) in enumerate(layout.edges):
        pts = ([layout.node_chart[a]] + [reference[w, :2] for w in layout.edge_waypoints[e]]
               + [layout.node_chart[b]])
        colour = (0, 0, 220) if layout.edge_waypoints[e] else (0, 0, 0)
        for p, q in zip(pts[:-1], pts[1:]):
            cv2.line(img, px(p), px(q), colour, 1, cv2.LINE_AA)
    for p in reference:
        cv2.circle(img, px(p), 2, (0, 0, 220), -1)
    for i, name in enumerate(layout.node_names):
        cv2.circle(img, px(layout.node_chart[i]), 3, (200, 0, 0), -1)
        cv2.putText(img, str(name), px(layout.node_chart[i] + [1, 1]), cv2.FONT_HERSHEY_SIMPLEX, 0.3,
                    (0, 110, 0), 1, cv2.LINE_AA)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img)


def similarity_transform(source: np.ndarray, target: np.ndarray):
    """Umeyama: ``scale, rotation, translation`` with ``scale * source @ rotation.T + translation ≈ target``."""
    mu_s, mu_t = source.mean(0), target.mean(0)
    s0, t0 = source - mu_s, target - mu_t
    u, sv, vt = np.linalg.svd(s0.T @ t0)
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    rotation = (u @ d @ vt).T
    scale = float((sv * np.diag(d)).sum() / (s0 ** 2).sum())
    return scale, rotation, mu_t - scale * rotation @ mu_s


def mean_face(faces, landmark_ids: np.ndarray, reference: np.ndarray, iterations: int = 3):
    """Generalised Procrustes (similarity, on all vertices, started from the landmarks): the mean
    shape and mean colour of registered faces, in the reference frame."""
    aligned = []
    for f in faces:
        s, r, t = similarity_transform(f.vertices[landmark_ids], reference)
        aligned.append(s * f.vertices @ r.T + t)
    aligned = np.stack(aligned)
    mean = aligned.mean(0)
    for _ in range(iterations):
        for i in range(len(aligned)):
            s, r, t = similarity_transform(aligned[i], mean)
            aligned[i] = s * aligned[i] @ r.T + t
        mean = aligned.mean(0)
    colours = np.mean([f.colours for f in faces], 0)
    return mean, colours, aligned


def folded_triangles(resampler, scan, face) -> int:
    """Triangles of surface patches whose normal opposes the scan's at the closest point (grid folds)."""
    from engine.registration.resample import SurfaceProjector

    tri, v = resampler.triangles, face.vertices
    normal = np.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]])
    _, face_ids, _ = SurfaceProjector(scan.vertices, scan.faces, k=2).closest(v[tri].mean(1))
    sv, sf = scan.vertices, scan.faces[face_ids]
    scan_normal = np.cross(sv[sf[:, 1]] - sv[sf[:, 0]], sv[sf[:, 2]] - sv[sf[:, 0]])
    on_surface = resampler._surface_mask[-1][tri].all(1)
    return int(((np.einsum("ij,ij->i", normal, scan_normal) < 0) & on_surface).sum())


def _register_worker(args):
    resampler, path = args
    from engine.io import load_scan

    scan = load_scan(path)
    face = resampler.register(scan)
    face.extra["folded_triangles"] = folded_triangles(resampler, scan, face)
    return face


def main(argv=None) -> dict:
    from engine._paths import shared_dir
    from engine.io import list_scans, load_scan
    from engine.registration.resample import PatchResampler

    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--scans", default=str(shared_dir() / "data" / "scans"))
    parser.add_argument("--limit", type=int, default=40)
    parser.add_argument("--processes", type=int, default=2)
    parser.add_argument("--out", default="out", help="folder for the PNG renders")
    parser.add_argument("--results", default="bench/results")
    args = parser.parse_args(argv)

    paths = list_scans(args.scans)
    chosen = paths if args.limit is None or args.limit <= 0 else paths[:: max(1, len(paths) // args.limit)][: args.limit]
    resampler = PatchResampler()
    # the reference face the layout is built on: all scans' landmarks (as build_model does)
    resampler.use_reference_landmark_files([p.with_suffix(".lmk.txt") for p in paths])
    t0 = time.perf_counter()
    prepare_paths = paths[:: max(1, len(paths) // resampler.prepare_scans)][: resampler.prepare_scans]
    resampler.prepare([load_scan(p) for p in prepare_paths])
    prepare_seconds = time.perf_counter() - t0
    t0 = time.perf_counter()
    if args.processes > 1:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(args.processes) as pool:
            faces = pool.map(_register_worker, [(resampler, p) for p in chosen], chunksize=2)
    else:
        faces = [_register_worker((resampler, p)) for p in chosen]
    wall = time.perf_counter() - t0
    per_scan = np.array([f.extra["seconds"] for f in faces])
    per_scan_cpu = np.array([f.extra.get("cpu_seconds", np.nan) for f in faces])
    folds = np.array([f.extra["folded_triangles"] for f in faces])
    errors = np.stack([np.linalg.norm(f.vertices[resampler.landmarks] - load_scan(p).landmarks, axis=1)
                       for f, p in zip(faces, chosen)])
    mean, colours, _ = mean_face(faces, resampler.landmarks, resampler.reference_)
    out = Path(args.out)
    renders, panels = {}, []
    for kind, col in (("shape", None), ("colour", colours)):
        for view in ("front", "profile"):
            path = out / f"resample_mean_{kind}_{view}.png"
            image = render_orthographic(mean, resampler.triangles, col, view=view, size=640)
            save_png(path, image)
            renders[f"{kind}_{view}"] = str(path)
            panels.append(image)
    save_png(out / "resample_mean.png", np.hstack(panels))  # the four views side by side
    renders["mean"] = str(out / "resample_mean.png")
    # examples: the widest-open and the most closed mouth, registered (layout edges in red) beside the scan
    gaps = [np.linalg.norm(np.diff(load_scan(p).landmarks[[62, 66]], axis=0)) for p in chosen]
    tiles = []
    for i in dict.fromkeys([int(np.argmax(gaps)), int(np.argmin(gaps))]):
        scan = load_scan(chosen[i])
        s, r, t = similarity_transform(scan.landmarks, resampler.reference_)
        colours_i = faces[i].colours.copy()
        for ids in resampler._levels[-1].edge_ids:
            colours_i[ids] = [0.9, 0.0, 0.0]
        tiles.append(render_orthographic(s * faces[i].vertices @ r.T + t, resampler.triangles, colours_i, size=400))
        tiles.append(render_orthographic(s * scan.vertices @ r.T + t, scan.faces, scan.colours, size=400))
    save_png(out / "resample_examples.png", np.hstack(tiles))
    renders["examples"] = str(out / "resample_examples.png")
    draw_layout(out / "resample_layout.png", resampler.layout)
    renders["layout"] = str(out / "resample_layout.png")
    inner = errors[:, 17:]
    result = {
        "scans": len(faces), "processes": args.processes, "prepare_seconds": prepare_seconds,
        "wall_seconds": wall, "seconds_per_scan_mean": float(per_scan.mean()),
        "seconds_per_scan_max": float(per_scan.max()),
        "cpu_seconds_per_scan_mean": float(np.nanmean(per_scan_cpu)),
        "vertices": int(resampler.n_vertices), "triangles": int(len(resampler.triangles)),
        "spacing_mm": resampler.spacing_,
        "landmark_error_mean_mm": float(errors.mean()), "landmark_error_max_mm": float(errors.max()),
        "landmark_error_p95_mm": float(np.percentile(errors, 95)),
        "inner_landmark_error_mean_mm": float(inner.mean()),
        "worst_landmarks": [int(i) for i in np.argsort(errors.mean(0))[::-1][:5]],
        "folded_triangles_median": float(np.median(folds)), "folded_triangles_max": int(folds.max()),
        "most_folded_scan": faces[int(np.argmax(folds))].name,
        "renders": renders,
    }
    print("| measure | value |\n|---|---|")
    for key, value in result.items():
        if key != "renders":
            print(f"| {key} | {value if not isinstance(value, float) else round(value, 3)} |")
    for key, value in renders.items():
        print(f"| render {key} | {value} |")
    Path(args.results).mkdir(parents=True, exist_ok=True)
    with open(Path(args.results) / "resample_quality.json", "w") as fh:
        json.dump(result, fh, indent=2)
    return result


if __name__ == "__main__":
    main()

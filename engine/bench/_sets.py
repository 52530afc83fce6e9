"""The benchmark photo sets of ``../shared/data``: dev, xpop, james; one loader for every bench.

Each set is a list of :class:`Photo` (image path, given ``.pts``, condition, face id) with a lazily
loaded ground truth, cropped as ``../shared/README.md`` says (james: 95 mm around the nose tip;
xpop's ground truth is already cropped; dev is not cropped).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

#: NoW's crop radius around the nose tip (iBUG 31, 0-based 30), as ``../shared/README.md`` says.
CROP_RADIUS_MM = 95.0
NOSE_TIP = 30

SETS = ("xpop", "james", "dev")


@dataclass
class Photo:
    """One benchmark photo and where its ground truth is."""

    set: str
    face: str
    condition: str
    image: Path
    pts: Path
    gt_mesh: Path
    gt_landmarks: Path
    crop: bool = False
    info: dict = field(default_factory=dict)

    @property
    def name(self) -> str:
        return self.image.stem


def _shared(shared: Path | None) -> Path:
    from engine._paths import shared_dir

    return Path(shared) if shared is not None else shared_dir()


def load_set(name: str, shared: Path | None = None, conditions=None, limit: int | None = None) -> list[Photo]:
    """The photos of one set (``"dev"``, ``"xpop"`` or ``"james"``), optionally filtered."""
    root = _shared(shared) / "data"
    if name in ("dev", "xpop"):
        d = root / "benchmark" / name
        photos = []
        for e in json.loads((d / "manifest.json").read_text()):
            face = Path(e["ground_truth_mesh"]).stem.replace("_gt", "")
            for c in ("_frontal", "_turned", "_expressive"):
                face = face.replace(c, "")
            photos.append(Photo(name, face, e["condition"], d / e["image"], d / e["landmarks"],
                                d / e["ground_truth_mesh"], d / e["ground_truth_landmarks"],
                                crop=False, info=e))
    elif name == "james":
        d = root / "real" / "james"
        photos = [Photo("james", "james", side, d / f"james_{side}.jpg", d / f"james_{side}.pts",
                        d / "james_gt.ply", d / "james_gt.lmk.txt", crop=True)
                  for side in ("left", "right")]
    else:
        raise ValueError(f"unknown set {name!r}; known: {SETS}")
    if conditions:
        photos = [p for p in photos if p.condition in conditions]
    if limit:
        faces = sorted({p.face for p in photos})[:limit]
        photos = [p for p in photos if p.face in faces]
    return photos


def true_focal(photo: Photo) -> float | None:
    """The photo's true focal length (px) from its camera file (``dev``/``xpop``: ``NAME.camera.json``;
    james: ``cameras.json``), or None where there is none."""
    if photo.set == "james":
        path, key = photo.image.parent / "cameras.json", photo.condition
    else:
        path, key = photo.image.with_name(photo.image.stem + ".camera.json"), None
    if not path.exists():
        return None
    data = json.loads(path.read_text())
    data = data.get(key, {}) if key else data
    return float(data["K"][0][0]) if "K" in data else None


class GroundTruth:
    """Ground-truth meshes (cropped where the set says) with a cache."""

    def __init__(self) -> None:
        self._cache: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}

    def get(self, photo: Photo) -> tuple[np.ndarray, np.ndarray]:
        from engine.io import load_scan, read_landmarks3d

        key = (str(photo.gt_mesh), photo.crop)
        if key not in self._cache:
            lm = read_landmarks3d(photo.gt_landmarks)
            verts = load_scan(photo.gt_mesh).vertices
            if photo.crop:
                verts = verts[np.linalg.norm(verts - lm[NOSE_TIP], axis=1) <= CROP_RADIUS_MM]
            self._cache[key] = (np.asarray(verts, np.float64), lm)
        return self._cache[key]

    def error(self, model, vertices: np.ndarray, photo: Photo):
        """The shared metric (``engine.metrics.scan_to_mesh_error``) of a reconstruction."""
        from engine.metrics import scan_to_mesh_error

        gv, gl = self.get(photo)
        return scan_to_mesh_error(vertices, model.triangles, vertices[model.landmarks], gv, gl)

"""Coloured 3D face scans (PLY with per-vertex RGB) and their 68 annotated 3D landmarks."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(eq=False)
class Scan:
    """One prototype face: its own topology, colours and 68 iBUG landmarks (mm, scan coordinates)."""

    name: str
    vertices: np.ndarray   # (V, 3) float64, mm
    faces: np.ndarray      # (F, 3) int64
    colours: np.ndarray    # (V, 3) float64 RGB in [0, 1]
    landmarks: np.ndarray  # (68, 3) float64, mm

    def to_trimesh(self):
        import trimesh

        rgba = np.concatenate([np.round(self.colours * 255), np.full((len(self.vertices), 1), 255)], 1)
        return trimesh.Trimesh(self.vertices, self.faces, vertex_colors=rgba.astype(np.uint8),
                               process=False)


def read_landmarks3d(path: str | Path) -> np.ndarray:
    """Read a ``.lmk.txt`` file: 68 lines of ``x y z`` (``#`` comments allowed)."""
    pts = np.loadtxt(path, comments="#", dtype=np.float64)
    if pts.shape != (68, 3) or not np.all(np.isfinite(pts)):
        raise ValueError(f"{path}: expected 68 finite 3D landmarks, got array of shape {pts.shape}")
    return pts


def load_scan(path: str | Path, landmarks: str | Path | None = None) -> Scan:
    """Load ``scan_XXX.ply`` and, by default, the ``scan_XXX.lmk.txt`` beside it."""
    import trimesh

    path = Path(path)
    mesh = trimesh.load(path, process=False, force="mesh")
    colours = getattr(mesh.visual, "vertex_colors", None)
    if colours is None or len(colours) != len(mesh.vertices):
        colours = np.full((len(mesh.vertices), 4), 255, np.uint8)
    if landmarks is None:
        landmarks = path.with_name(path.name[: -len(path.suffix)] + ".lmk.txt")
    return Scan(
        name=path.stem,
        vertices=np.asarray(mesh.vertices, np.float64),
        faces=np.asarray(mesh.faces, np.int64),
        colours=np.asarray(colours[:, :3], np.float64) / 255.0,
        landmarks=read_landmarks3d(landmarks),
    )


def list_scans(directory: str | Path, limit: int | None = None) -> list[Path]:
    """The ``*.ply`` scans of a folder that have a ``.lmk.txt`` beside them, sorted by name."""
    directory = Path(directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"scan folder {directory} does not exist")
    paths = sorted(p for p in directory.glob("*.ply") if p.with_suffix(".lmk.txt").exists())
    if not paths:
        raise FileNotFoundError(f"no *.ply scans with .lmk.txt landmarks in {directory}")
    return paths[:limit] if limit else paths

"""Importers: the two public shape models in ``../shared/models`` as :class:`MorphableModel`.

Both are **shape only**: they get a constant skin-grey colour mean and no colour components
(``info()["has_colour"]`` is False, ``facefit model info`` flags them).

* :func:`import_ict` — ICT-FaceKit (MIT): 100 identity modes, each the +1σ displacement, so
  ``basis = mode / ‖mode‖`` and ``std = ‖mode‖`` (cm → mm). On the face subset the modes are not
  mutually orthogonal (the ICT README measures max |cos| ≈ 0.47), so the provenance says
  ``orthonormal: false``; :meth:`MorphableModel.project` solves least squares and is still right.
* :func:`import_sfm` — the Surrey Face Model 3448 (non-commercial): parsed from eos's cereal
  binary with NumPy exactly as its README documents; 63 orthonormal components, std = √eigenvalue.
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np

from ._format import MorphableModel

#: constant colour given to shape-only models (a light skin grey, sRGB in [0, 1])
SKIN_GREY = (0.72, 0.62, 0.57)

ICT_AREAS = {"face": ("face_area_count", 18460), "narrow": ("narrow_face_count", 13120)}


def _shape_only_model(mean, basis, std, triangles, landmarks, uv, provenance: dict, name: str) -> MorphableModel:
    """A model with a constant skin-grey colour and no colour components; ``provenance`` says so."""
    n = len(mean)
    provenance = {**provenance, "shape_only": True,
                  "colour": f"constant {list(SKIN_GREY)}, no colour components"}
    return MorphableModel(mean, basis, std, np.tile(np.array(SKIN_GREY, np.float32), (n, 1)),
                          np.zeros((0, n, 3), np.float32), np.zeros(0, np.float32), triangles, landmarks,
                          uv=uv, provenance=provenance, name=name)


def import_ict(folder: str | Path, *, area: str = "face") -> MorphableModel:
    """ICT-FaceKit's identity model (shape only) as a facefit model.

    Parameters
    ----------
    folder : path
        Folder with ``ict_face_light.npz`` (``../shared/models/ict-facekit``).
    area : {"face", "narrow"}
        The full face area (vertices ``[:9409]``) or the narrow one (``[:6706]``).
    """
    folder = Path(folder)
    path = folder / "ict_face_light.npz"
    if not path.exists():
        raise FileNotFoundError(f"{path} not found: give the ict-facekit folder (holding ict_face_light.npz)")
    if area not in ICT_AREAS:
        raise ValueError(f"area must be one of {sorted(ICT_AREAS)}, got {area!r}")
    count_key, n_tri = ICT_AREAS[area]
    with np.load(path, allow_pickle=False) as data:
        missing = [k for k in ("neutral", "identity_modes", "faces", "landmarks68", count_key) if k not in data.files]
        if missing:
            raise ValueError(f"{path} is not the ICT face arrays described in its README (missing {missing})")
        n = int(data[count_key])
        neutral = data["neutral"][:n].astype(np.float64) * 10.0   # cm -> mm
        modes = data["identity_modes"][:, :n].astype(np.float64) * 10.0
        triangles = data["faces"][:n_tri].astype(np.int64)
        landmarks = data["landmarks68"].astype(np.int64)
        uv = data["vertex_uv_firstcorner"][:n] if "vertex_uv_firstcorner" in data.files else None
    if triangles.max() >= n:
        raise ValueError("ICT triangles refer to vertices outside the chosen area")
    norms = np.linalg.norm(modes.reshape(len(modes), -1), axis=1)
    basis = modes / norms[:, None, None]
    if uv is not None and not (np.all(uv >= 0) and np.all(uv <= 1)):
        uv = None  # a few seam vertices sit in the head tile (u > 1): no valid per-vertex UV
    provenance = {
        "method": "import-ict",
        "source": str(folder.resolve()),
        "source_detail": "ICT-FaceKit ICT Face Model Light, commit da5f95a6 (see the folder's README.md)",
        "licence": "MIT (ICT-FaceKit, Copyright (c) 2020 USC Institute for Creative Technologies)",
        "area": area,
        "orthonormal": False,
        "basis": "identity mode i (the +1σ displacement) / its norm; std = its norm (mm)",
        # the published model's variance over its 100 components, on this subset (approximate:
        # the modes are not orthogonal here)
        "shape_total_variance": float(np.sum(norms ** 2)),
        "units": "mm (converted from cm)",
        "expressions": "not imported (53 ARKit blendshapes in the source)",
    }
    return _shape_only_model(neutral, basis, norms, triangles, landmarks, uv, provenance, "ict")


class _Reader:
    """Sequential little-endian reader of a cereal BinaryOutputArchive."""

    def __init__(self, data: bytes, label: str):
        self.data = data
        self.pos = 0
        self.label = label

    def take(self, dtype: str, count: int) -> np.ndarray:
        size = np.dtype(dtype).itemsize * count
        if self.pos + size > len(self.data):
            raise ValueError(f"{self.label}: truncated (wanted {size} bytes at offset {self.pos})")
        out = np.frombuffer(self.data, dtype, count, self.pos)
        self.pos += size
        return out

    def scalar(self, dtype: str) -> int:
        return int(self.take(dtype, 1)[0])

    def eigen_matrix(self) -> np.ndarray:
        rows, cols = self.scalar("<i4"), self.scalar("<i4")
        if rows < 0 or cols < 0:
            raise ValueError(f"{self.label}: bad matrix size {rows}×{cols} at offset {self.pos - 8}")
        return self.take("<f4", rows * cols).reshape(cols, rows).T  # column-major

    def pca_model(self):
        mean = self.eigen_matrix()
        basis = self.eigen_matrix()
        eigenvalues = self.eigen_matrix()
        n_tri = self.scalar("<u8")
        triangles = self.take("<i4", n_tri * 3).reshape(-1, 3)
        return mean.ravel(), basis, eigenvalues.ravel(), triangles


def read_eos_model(path: str | Path) -> dict:
    """Parse an eos ``MorphableModel`` (cereal binary, class version 1) with NumPy.

    Returns a dict with ``mean (3N,)``, ``basis (3N, K)`` orthonormal columns, ``eigenvalues (K,)``
    (mm²), ``triangles (F, 3)`` and ``uv (N, 2)``.
    """
    path = Path(path)
    data = path.read_bytes()
    r = _Reader(data, str(path))
    version = r.scalar("<u4")
    if version != 1:
        raise ValueError(f"{path}: eos MorphableModel class version {version}; only version 1 "
                         f"(shape, colour, texture coordinates) is supported")
    mean, basis, eigenvalues, triangles = r.pca_model()
    r.pca_model()  # colour model (empty in the SFM shape-only file)
    n_uv = r.scalar("<u8")
    uv = r.take("<f8", n_uv * 2).reshape(-1, 2)
    if r.pos != len(data):
        raise ValueError(f"{path}: {len(data) - r.pos} unread bytes after the texture coordinates")
    if basis.shape != (len(mean), len(eigenvalues)) or len(mean) % 3:
        raise ValueError(f"{path}: inconsistent sizes (mean {mean.shape}, basis {basis.shape}, "
                         f"eigenvalues {eigenvalues.shape})")
    return {"mean": mean, "basis": basis, "eigenvalues": eigenvalues, "triangles": triangles, "uv": uv}


def _sfm_landmarks(folder: Path, mean: np.ndarray) -> tuple[np.ndarray, dict]:
    """68 iBUG landmark vertex ids from ``ibug_to_sfm.txt``, completing the unmapped ones."""
    with open(folder / "ibug_to_sfm.txt", "rb") as fh:
        mapping = tomllib.load(fh)["landmark_mappings"]
    landmarks = np.full(68, -1, np.int64)
    for key, vertex in mapping.items():
        landmarks[int(key) - 1] = int(vertex)  # iBUG ids are 1-based, SFM vertices 0-based
    notes = {}

    def nearest_vertex(point):
        return int(np.argmin(np.sum((mean - point) ** 2, axis=1)))

    # Jaw (iBUG 1-8, 10-17): eos treats them as sliding contour landmarks; give each a fixed vertex
    # on eos's model contour, at uniform arc length between the height of the outer eye corner
    # and the chin (iBUG 9), like the AFLW2000-3D fixed jaw vertices.
    contour_path = folder / "sfm_model_contours.json"
    chin = mean[landmarks[8]]
    if contour_path.exists() and landmarks[8] >= 0:
        contours = json.loads(contour_path.read_text())["model_contour"]
        for side, ids, eye in (("right", range(0, 8), 36), ("left", range(16, 8, -1), 45)):
            polyline = mean[contours[f"{side}_contour"]]
            eye_y = mean[landmarks[eye]][1] if landmarks[eye] >= 0 else polyline[0, 1]
            polyline = polyline[polyline[:, 1] <= eye_y]
            polyline = np.concatenate([polyline, chin[None]])
            seg = np.linalg.norm(np.diff(polyline, axis=0), axis=1)
            arc = np.concatenate([[0.0], np.cumsum(seg)])
            for rank, k in enumerate(ids):  # rank 0 = top (iBUG 1 / 17), 8 would be the chin
                s = arc[-1] * rank / 8.0
                j = min(np.searchsorted(arc, s, side="right") - 1, len(seg) - 1)
                t = (s - arc[j]) / seg[j] if seg[j] > 0 else 0.0
                landmarks[k] = nearest_vertex(polyline[j] + t * (polyline[j + 1] - polyline[j]))
        notes["jaw"] = ("iBUG 1-8 and 10-17 are contour landmarks in eos (unmapped): each was set to the "
                        "vertex nearest to the point at uniform arc length along sfm_model_contours.json's "
                        "contour, from the outer-eye-corner height down to the chin (iBUG 9)")
    # Inner mouth corners (iBUG 61, 65) are undefined: the SFM mouth is closed, so use the vertex
    # nearest to a point just inside the outer corner, towards the inner-lip midpoints.
    for k, outer in ((60, 48), (64, 54)):
        if landmarks[k] < 0 and landmarks[outer] >= 0:
            inner_mid = mean[[landmarks[i] for i in (62, 66) if landmarks[i] >= 0]].mean(0)
            landmarks[k] = nearest_vertex(0.85 * mean[landmarks[outer]] + 0.15 * inner_mid)
    notes["inner_mouth_corners"] = ("iBUG 61 and 65 are undefined in ibug_to_sfm.txt: set to the vertex nearest "
                                    "to 0.85 x outer corner (iBUG 49 / 55) + 0.15 x inner-lip midpoint "
                                    "(mean of iBUG 63 and 67)")
    missing = np.flatnonzero(landmarks < 0)
    if len(missing):
        raise ValueError(f"could not define iBUG landmarks {list(missing + 1)} on the SFM")
    return landmarks, notes


def import_sfm(folder: str | Path) -> MorphableModel:
    """The Surrey Face Model (3448 vertices, 63 components, shape only) as a facefit model.

    Parameters
    ----------
    folder : path
        Folder with ``sfm_shape_3448.bin``, ``ibug_to_sfm.txt`` and ``sfm_model_contours.json``
        (``../shared/models/sfm``).
    """
    folder = Path(folder)
    path = folder / "sfm_shape_3448.bin"
    if not path.exists():
        raise FileNotFoundError(f"{path} not found: give the sfm folder (holding sfm_shape_3448.bin)")
    if not (folder / "ibug_to_sfm.txt").exists():
        raise FileNotFoundError(f"{folder / 'ibug_to_sfm.txt'} not found (the iBUG landmark mapping)")
    eos = read_eos_model(path)
    n = len(eos["mean"]) // 3
    mean = eos["mean"].reshape(n, 3).astype(np.float64)
    k = len(eos["eigenvalues"])
    basis = eos["basis"].T.reshape(k, n, 3).astype(np.float64)
    eigenvalues = np.clip(eos["eigenvalues"].astype(np.float64), 0, None)
    landmarks, notes = _sfm_landmarks(folder, mean)
    uv = eos["uv"] if len(eos["uv"]) == n and np.all((eos["uv"] >= 0) & (eos["uv"] <= 1)) else None
    provenance = {
        "method": "import-sfm",
        "source": str(folder.resolve()),
        "source_detail": "Surrey Face Model sfm_shape_3448.bin from patrikhuber/eos share/ (see the folder's README.md)",
        "licence": "non-commercial use only (Surrey Face Model; commercial licences from the University of "
                   "Surrey, CVSSP, http://www.cvssp.org/facemodel)",
        "orthonormal": True,
        "basis": "eos orthonormal PCA basis; std = sqrt(eigenvalue) (mm)",
        "shape_total_variance": float(np.sum(eigenvalues)),  # over the 63 published components
        "landmarks": "ibug_to_sfm.txt (50 mappings) completed as described in landmark_notes",
        "landmark_notes": notes,
        "units": "mm",
        "expressions": "not imported (6 blendshapes in expression_blendshapes_3448.bin)",
    }
    return _shape_only_model(mean, basis, np.sqrt(eigenvalues), eos["triangles"], landmarks, uv, provenance, "sfm")


__all__ = ["import_ict", "import_sfm", "read_eos_model", "SKIN_GREY"]

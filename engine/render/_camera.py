"""Camera (perspective, OpenCV axes) and light (Phong + Blanz & Vetter colour transform)."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

# Rec. 601 luminance weights used by the contrast part of the colour transform (Blanz & Vetter 1999)
LUMINANCE = np.array([0.3, 0.59, 0.11])


@dataclass
class Camera:
    """A pinhole camera with OpenCV axes (x right, y down, z forward).

    A point ``X`` in model/object coordinates (mm) maps to camera coordinates ``R @ X + t`` and to
    pixels ``(focal * x / z + cx, focal * y / z + cy)`` (0-based, integer = pixel centre).

    Parameters
    ----------
    R : (3, 3) array
        Rotation object → camera.
    t : (3,) array
        Translation object → camera, mm.
    focal : float
        Focal length in pixels (square pixels, no skew).
    cx, cy : float
        Principal point in pixels.
    width, height : int
        Image size in pixels.
    """

    R: np.ndarray
    t: np.ndarray
    focal: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        self.R = np.asarray(self.R, dtype=np.float64).reshape(3, 3)
        self.t = np.asarray(self.t, dtype=np.float64).reshape(3)
        self.focal = float(self.focal)
        self.cx, self.cy = float(self.cx), float(self.cy)
        self.width, self.height = int(self.width), int(self.height)
        if not np.all(np.isfinite(self.R)) or not np.all(np.isfinite(self.t)):
            raise ValueError("camera R and t must be finite")
        if not self.focal > 0:
            raise ValueError(f"camera focal must be positive, got {self.focal}")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"camera image size must be positive, got {self.width}x{self.height}")

    @property
    def K(self) -> np.ndarray:
        """The 3×3 intrinsic matrix."""
        return np.array([[self.focal, 0, self.cx], [0, self.focal, self.cy], [0, 0, 1.0]])

    @property
    def image_size(self) -> tuple[int, int]:
        """``(height, width)``."""
        return self.height, self.width

    def to_camera(self, vertices: np.ndarray) -> np.ndarray:
        """Object → camera coordinates for ``(..., 3)`` points."""
        v = np.asarray(vertices, dtype=np.float64)
        return v @ self.R.T + self.t

    def project(self, vertices: np.ndarray) -> np.ndarray:
        """Pixels ``(..., 2)`` of ``(..., 3)`` object points."""
        return project(vertices, self)

    def to_dict(self) -> dict[str, Any]:
        return {"R": self.R.tolist(), "t": self.t.tolist(), "focal": self.focal, "cx": self.cx,
                "cy": self.cy, "width": self.width, "height": self.height}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Camera":
        return cls(d["R"], d["t"], d["focal"], d["cx"], d["cy"], d["width"], d["height"])

    @classmethod
    def from_benchmark_json(cls, path_or_dict: str | os.PathLike | dict, width: int = 512,
                            height: int = 512) -> "Camera":
        """The camera of a benchmark ``.camera.json`` (``K``, ``R_object_to_camera``, ``t_object_to_camera_mm``)."""
        d = path_or_dict if isinstance(path_or_dict, dict) else json.loads(Path(path_or_dict).read_text())
        K = np.asarray(d["K"], dtype=np.float64)
        return cls(d["R_object_to_camera"], d["t_object_to_camera_mm"], K[0, 0], K[0, 2], K[1, 2],
                   width, height)


@dataclass
class Light:
    """Phong illumination in camera space and the colour transform of Blanz & Vetter.

    The radiance of a surface point with albedo ``c`` (RGB, [0, 1]), unit normal ``n`` and unit
    direction to the viewer ``v`` (all camera space) is::

        L = c * (ambient + diffuse * max(0, n·d)) + specular * diffuse * max(0, r·v) ** shininess,
        r = 2 (n·d) n − d

    and the pixel value is ``I = contrast * G + (1 − contrast) * (LUMINANCE · G) + offset`` with
    ``G = gain * L`` (per channel).

    Parameters
    ----------
    direction : (3,) array
        Unit vector towards the light, camera space (``(0, 0, -1)`` = light at the camera).
    ambient, diffuse : (3,) array
        RGB intensities of the ambient and the directional light.
    specular : float
        Specular reflectance ``k_s`` (0 = matte).
    shininess : float
        Phong exponent ``ν``.
    gain, offset : (3,) array
        Per-channel colour gain and offset.
    contrast : float
        Colour contrast (1 = unchanged, 0 = grey).
    """

    direction: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, -1.0]))
    ambient: np.ndarray = field(default_factory=lambda: np.full(3, 0.6))
    diffuse: np.ndarray = field(default_factory=lambda: np.full(3, 0.4))
    specular: float = 0.0
    shininess: float = 20.0
    gain: np.ndarray = field(default_factory=lambda: np.ones(3))
    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    contrast: float = 1.0

    def __post_init__(self) -> None:
        d = np.asarray(self.direction, dtype=np.float64).reshape(3)
        norm = np.linalg.norm(d)
        if not norm > 0:
            raise ValueError("light direction must be a non-zero vector")
        self.direction = d / norm
        self.ambient = np.broadcast_to(np.asarray(self.ambient, np.float64), (3,)).copy()
        self.diffuse = np.broadcast_to(np.asarray(self.diffuse, np.float64), (3,)).copy()
        self.gain = np.broadcast_to(np.asarray(self.gain, np.float64), (3,)).copy()
        self.offset = np.broadcast_to(np.asarray(self.offset, np.float64), (3,)).copy()
        self.specular, self.shininess = float(self.specular), float(self.shininess)
        self.contrast = float(self.contrast)

    def to_dict(self) -> dict[str, Any]:
        return {"direction": self.direction.tolist(), "ambient": self.ambient.tolist(),
                "diffuse": self.diffuse.tolist(), "specular": self.specular,
                "shininess": self.shininess, "gain": self.gain.tolist(),
                "offset": self.offset.tolist(), "contrast": self.contrast}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Light":
        keys = ("direction", "ambient", "diffuse", "specular", "shininess", "gain", "offset", "contrast")
        return cls(**{k: d[k] for k in keys if k in d})

    @classmethod
    def from_benchmark_json(cls, path_or_dict: str | os.PathLike | dict) -> "Light":
        """The light of a benchmark ``.camera.json`` (``light_camera_space``)."""
        d = path_or_dict if isinstance(path_or_dict, dict) else json.loads(Path(path_or_dict).read_text())
        return cls.from_dict(d["light_camera_space"])


def shade(albedo: np.ndarray, normals: np.ndarray, view: np.ndarray, light: Light) -> np.ndarray:
    """Phong shading plus colour transform (see :class:`Light`) for ``(..., 3)`` arrays.

    ``normals`` and ``view`` (towards the viewer) are unit vectors in camera space.
    """
    d = light.direction
    ndotl = np.sum(normals * d, axis=-1, keepdims=True)
    lam = np.maximum(ndotl, 0.0)
    out = albedo * (light.ambient + light.diffuse * lam)
    if light.specular != 0.0:
        refl = 2.0 * ndotl * normals - d
        rv = np.maximum(np.sum(refl * view, axis=-1, keepdims=True), 0.0)
        out = out + light.specular * light.diffuse * rv ** light.shininess
    return colour_transform(out, light)


def colour_transform(radiance: np.ndarray, light: Light) -> np.ndarray:
    """``contrast * G + (1 − contrast) * lum(G) + offset`` with ``G = gain * radiance``."""
    g = radiance * light.gain
    if light.contrast != 1.0:
        lum = g @ LUMINANCE
        g = light.contrast * g + (1.0 - light.contrast) * lum[..., None]
    return g + light.offset


def project(vertices: np.ndarray, camera: Camera) -> np.ndarray:
    """Project object points ``(N, 3)`` or a batch ``(P, N, 3)`` to pixels ``(..., N, 2)``.

    Points behind the camera (z ≤ 0) get NaN.
    """
    xc = camera.to_camera(vertices)
    z = xc[..., 2:3]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = camera.focal * xc[..., :2] / z
    uv[..., 0] += camera.cx
    uv[..., 1] += camera.cy
    uv[np.broadcast_to(z <= 0, uv.shape)] = np.nan
    return uv

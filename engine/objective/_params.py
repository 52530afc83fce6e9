"""The parameter vector ``x = [α, β, ρ]`` of a fit: names, defaults, bounds and which are free.

``α`` (``n_shape``) and ``β`` (``n_colour``) are model coefficients in σ units, bounded at ±3σ.
``ρ`` (rendering parameters, 24 of them) is, in this order:

=================  ==========================================================  ==================
name               meaning                                                      default bounds
=================  ==========================================================  ==================
rot_x/rot_y/rot_z  rotation offsets (rad) from the initial pose: the object      ±0.25 rad
                   rotation is ``Rz·Ry·Rx·R0`` about the model's centroid
trans_x/y/z        translation offsets (mm, camera axes) from the initial pose   ±15 / ±15 / ±60 mm
log_focal          focal length ``f = f0·exp(log_focal)``                       ±0.3
ambient_r/g/b      ambient light RGB                                             [0, 1.5]
diffuse_r/g/b      directional light RGB                                         [0, 1.5]
light_azimuth      direction towards the light: ``(sin a cos e, −sin e,         ±1.2 rad
light_elevation    −cos a cos e)`` in camera space (0, 0 = from the camera)      ±1.2 rad
specular           Phong specular reflectance k_s                                [0, 0.5]
shininess          Phong exponent ν                                              [2, 60] (fixed 20)
gain_r/g/b         colour gain (Blanz & Vetter)                                  [0.5, 1.5] (fixed 1)
offset_r/g/b       colour offset                                                 ±0.2 (fixed 0)
contrast           colour contrast, 1 = unchanged                                [0, 1.5] (fixed 1)
=================  ==========================================================  ==================

A parameter is *fixed* when it is not in the free mask: it keeps its value in ``x_init`` and the
optimisers never see it. By default the colour transform (gain, offset, contrast) and the
shininess are fixed, because the ambient/diffuse colours already absorb a colour gain.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

RHO_NAMES = ["rot_x", "rot_y", "rot_z", "trans_x", "trans_y", "trans_z", "log_focal",
             "ambient_r", "ambient_g", "ambient_b", "diffuse_r", "diffuse_g", "diffuse_b",
             "light_azimuth", "light_elevation", "specular", "shininess",
             "gain_r", "gain_g", "gain_b", "offset_r", "offset_g", "offset_b", "contrast"]
N_RHO = len(RHO_NAMES)
RHO = {name: i for i, name in enumerate(RHO_NAMES)}

RHO_DEFAULT = np.array([0, 0, 0, 0, 0, 0, 0, 0.6, 0.6, 0.6, 0.4, 0.4, 0.4, 0, 0, 0.0, 20.0,
                        1, 1, 1, 0, 0, 0, 1.0])
RHO_LOWER = np.array([-0.25, -0.25, -0.25, -15, -15, -60, -0.3, 0, 0, 0, 0, 0, 0, -1.2, -1.2, 0, 2,
                      0.5, 0.5, 0.5, -0.2, -0.2, -0.2, 0.0])
RHO_UPPER = np.array([0.25, 0.25, 0.25, 15, 15, 60, 0.3, 1.5, 1.5, 1.5, 1.5, 1.5, 1.5, 1.2, 1.2, 0.5, 60,
                      1.5, 1.5, 1.5, 0.2, 0.2, 0.2, 1.5])
RHO_FIXED_BY_DEFAULT = ("shininess", "gain_r", "gain_g", "gain_b", "offset_r", "offset_g", "offset_b",
                        "contrast")

POSE_NAMES = RHO_NAMES[:7]
LIGHT_NAMES = RHO_NAMES[7:17]


def light_direction(azimuth, elevation):
    """Unit vector(s) towards the light for azimuth/elevation (rad); shape ``(..., 3)``."""
    a, e = np.asarray(azimuth, np.float64), np.asarray(elevation, np.float64)
    return np.stack([np.sin(a) * np.cos(e), -np.sin(e), -np.cos(a) * np.cos(e)], -1)


def direction_angles(direction) -> tuple[float, float]:
    """Inverse of :func:`light_direction` for one unit vector."""
    d = np.asarray(direction, np.float64)
    d = d / np.linalg.norm(d)
    e = float(np.arcsin(np.clip(-d[1], -1, 1)))
    a = float(np.arctan2(d[0], -d[2]))
    return a, e


class FreeVector:
    """The free/full vector plumbing shared by every layout (``x_init``, ``lower``, ``upper``,
    ``free`` arrays and a ``size``): the optimisers see only the free entries."""

    @property
    def free_index(self) -> np.ndarray:
        return np.flatnonzero(self.free)

    @property
    def n_free(self) -> int:
        return int(self.free.sum())

    def free_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        idx = self.free_index
        return self.lower[idx].copy(), self.upper[idx].copy()

    def to_full(self, x_free: np.ndarray) -> np.ndarray:
        """Free vector(s) ``(..., n_free)`` → full vector(s) ``(..., D)``."""
        x_free = np.asarray(x_free, np.float64)
        out = np.broadcast_to(self.x_init, x_free.shape[:-1] + (self.size,)).copy()
        out[..., self.free_index] = x_free
        return out

    def to_free(self, x_full: np.ndarray) -> np.ndarray:
        return np.asarray(x_full, np.float64)[..., self.free_index].copy()

    def clip(self, x_full: np.ndarray) -> np.ndarray:
        return np.clip(x_full, self.lower, self.upper)


@dataclass
class ParameterLayout(FreeVector):
    """Names, initial values, bounds and the free mask of a full parameter vector.

    Parameters
    ----------
    n_shape, n_colour : int
        Numbers of model coefficients in the fit.
    x_init : (D,) array
        Full initial vector (fixed parameters keep these values).
    lower, upper : (D,) arrays
        Bounds of the full vector.
    free : (D,) bool array
        Which parameters the optimiser varies.
    """

    n_shape: int
    n_colour: int
    x_init: np.ndarray = None
    lower: np.ndarray = None
    upper: np.ndarray = None
    free: np.ndarray = None
    names: list = field(default_factory=list)

    def __post_init__(self) -> None:
        ns, nc = self.n_shape, self.n_colour
        d = ns + nc + N_RHO
        if self.x_init is None:
            self.x_init = np.concatenate([np.zeros(ns + nc), RHO_DEFAULT])
        if self.lower is None:
            self.lower = np.concatenate([np.full(ns + nc, -3.0), RHO_LOWER])
        if self.upper is None:
            self.upper = np.concatenate([np.full(ns + nc, 3.0), RHO_UPPER])
        if self.free is None:
            self.free = np.ones(d, bool)
            for name in RHO_FIXED_BY_DEFAULT:
                self.free[ns + nc + RHO[name]] = False
        self.x_init = np.asarray(self.x_init, np.float64).copy()
        self.lower = np.asarray(self.lower, np.float64).copy()
        self.upper = np.asarray(self.upper, np.float64).copy()
        self.free = np.asarray(self.free, bool).copy()
        self.names = ([f"alpha_{i}" for i in range(ns)] + [f"beta_{i}" for i in range(nc)]
                      + list(RHO_NAMES))
        for arr, what in ((self.x_init, "x_init"), (self.lower, "lower"), (self.upper, "upper"),
                          (self.free, "free")):
            if arr.shape != (d,):
                raise ValueError(f"{what} must have {d} entries, got {arr.shape}")

    # ------------------------------------------------------------ indexing
    @property
    def size(self) -> int:
        return self.n_shape + self.n_colour + N_RHO

    @property
    def rho0(self) -> int:
        """Index of the first ρ entry."""
        return self.n_shape + self.n_colour

    def index(self, name: str) -> int:
        if name in RHO:
            return self.rho0 + RHO[name]
        return self.names.index(name)

    def set(self, name: str, value: float, *, free: bool | None = None, lower=None, upper=None) -> None:
        i = self.index(name)
        self.x_init[i] = value
        if lower is not None:
            self.lower[i] = lower
        if upper is not None:
            self.upper[i] = upper
        if free is not None:
            self.free[i] = free
        # keep the bounds around the value
        self.lower[i] = min(self.lower[i], value)
        self.upper[i] = max(self.upper[i], value)

    def vector(self, alpha=None, beta=None, light=None) -> np.ndarray:
        """``x_init`` with these coefficients and this :class:`~engine.render.Light` (ambient, diffuse,
        direction, specular, shininess) filled in; the pose offsets stay as they are."""
        x = self.x_init.copy()
        if alpha is not None:
            x[:self.n_shape] = alpha
        if beta is not None:
            x[self.n_shape:self.n_shape + self.n_colour] = beta
        if light is not None:
            r0 = self.rho0
            x[r0 + RHO["ambient_r"]:r0 + RHO["ambient_r"] + 3] = light.ambient
            x[r0 + RHO["diffuse_r"]:r0 + RHO["diffuse_r"] + 3] = light.diffuse
            x[r0 + RHO["light_azimuth"]], x[r0 + RHO["light_elevation"]] = direction_angles(light.direction)
            x[r0 + RHO["specular"]], x[r0 + RHO["shininess"]] = light.specular, light.shininess
        return x

    def fix(self, names) -> None:
        for n in names:
            self.free[self.index(n)] = False


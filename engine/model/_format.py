"""The morphable model type and its versioned ``.npz`` schema.

A model is ``S = S̄ + Σ αᵢ σᵢ sᵢ`` (shape, mm) and ``T = T̄ + Σ βᵢ τᵢ tᵢ`` (colour, RGB in [0, 1])
where ``sᵢ``/``tᵢ`` are unit-norm basis vectors and ``σᵢ``/``τᵢ`` their standard deviations.
Coefficients are therefore in **standard-deviation units**: ``α ~ N(0, 1)`` under the model's
prior, and the paper's bounds "mean ± 3σ" are simply ``[-3, 3]`` for every coefficient.

An optional **expression** space adds ``Σ eⱼ εⱼ xⱼ`` to the shape: ``xⱼ`` unit-norm expression
components, ``εⱼ`` their standard deviations, coefficients ``e`` also in σ units (``e ~ N(0, 1)``,
bounds ``[-3, 3]``), zero = the model's mean expression (``docs/model.md``, "Expressions").

Schema ``facefit.morphable-model`` version 2 (all arrays, ``allow_pickle=False``); version 1 is the
same without the three expression arrays. A model without expressions is written as version 1
(older readers keep reading it); one with expressions as version 2, which requires all three:

========================  ==============  ======================================================
key                       shape, dtype    meaning
========================  ==============  ======================================================
``schema``                () str          ``"facefit.morphable-model"``
``schema_version``        () int64        ``1`` or ``2`` (``2`` = with the expression arrays)
``shape_mean``            (N, 3) float32  mean shape, mm
``shape_basis``           (K, N, 3) f32   unit-norm shape components (orthonormal for PCA builds)
``shape_std``             (K,) float32    standard deviation of each shape component, mm
``colour_mean``           (N, 3) float32  mean per-vertex RGB in [0, 1] (sRGB values)
``colour_basis``          (L, N, 3) f32   unit-norm colour components; L may be 0 (shape-only)
``colour_std``            (L,) float32    standard deviation of each colour component
``triangles``             (F, 3) int32    0-based, counter-clockwise seen from outside
``landmarks``             (68,) int32     vertex ids of the 68 iBUG landmarks (0-based order)
``uv``                    (N, 2) float32  optional per-vertex texture coordinates in [0, 1]
``expression_basis``      (E, N, 3) f32   v2: unit-norm expression components (displacements)
``expression_std``        (E,) float32    v2: standard deviation of each expression component, mm
``expression_names``      (E,) str        v2: a unique, non-empty name per expression component
``units``                 () str          ``"mm"``
``provenance``            () str          JSON: method, build parameters, sources, licence, date
========================  ==============  ======================================================
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Union

import numpy as np

SCHEMA = "facefit.morphable-model"
SCHEMA_VERSION = 2
#: the first schema version with the expression arrays
EXPRESSION_VERSION = 2
N_LANDMARKS = 68

PathOrFile = Union[str, os.PathLike, IO[bytes]]

#: Arrays every model file has (``uv``, ``units`` and ``provenance`` are optional), and their kinds.
REQUIRED_ARRAYS = ("shape_mean", "shape_basis", "shape_std", "colour_mean", "colour_basis", "colour_std",
                   "triangles", "landmarks")
INT_ARRAYS = ("triangles", "landmarks")
#: The expression arrays: absent in version 1, all three required in version 2.
EXPRESSION_ARRAYS = ("expression_basis", "expression_std", "expression_names")


class ModelFormatError(ValueError):
    """A file is not a valid facefit morphable model (malformed, foreign or inconsistent)."""


@dataclass(eq=False)
class MorphableModel:
    """A 3D morphable model of face shape and colour with a fixed mesh topology.

    Parameters
    ----------
    shape_mean : (N, 3) array
        Mean shape in mm.
    shape_basis : (K, N, 3) array
        Unit-norm shape components.
    shape_std : (K,) array
        Standard deviation of each shape component (mm).
    colour_mean : (N, 3) array
        Mean per-vertex colour, RGB in [0, 1].
    colour_basis : (L, N, 3) array
        Unit-norm colour components (``L = 0`` for a shape-only model).
    colour_std : (L,) array
        Standard deviation of each colour component.
    triangles : (F, 3) int array
        Triangle vertex ids.
    landmarks : (68,) int array
        Vertex ids of the 68 iBUG landmarks.
    uv : (N, 2) array or None
        Optional per-vertex texture coordinates.
    provenance : dict
        How the model was made (method, parameters, sources, licence).
    name : str
        A short name (the file stem when loaded from disk).
    units : str
        ``"mm"``.
    expression_basis : (E, N, 3) array or None
        Unit-norm expression components (displacements from the mean); ``None`` = no expressions
        (stored as ``(0, N, 3)``).
    expression_std : (E,) array or None
        Standard deviation of each expression component (mm).
    expression_names : sequence of E str or None
        A unique, non-empty name per expression component.
    """

    shape_mean: np.ndarray
    shape_basis: np.ndarray
    shape_std: np.ndarray
    colour_mean: np.ndarray
    colour_basis: np.ndarray
    colour_std: np.ndarray
    triangles: np.ndarray
    landmarks: np.ndarray
    uv: np.ndarray | None = None
    provenance: dict[str, Any] = field(default_factory=dict)
    name: str = "model"
    units: str = "mm"
    expression_basis: np.ndarray | None = None
    expression_std: np.ndarray | None = None
    expression_names: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        self.shape_mean = np.ascontiguousarray(self.shape_mean, dtype=np.float32)
        self.shape_basis = np.ascontiguousarray(self.shape_basis, dtype=np.float32)
        self.shape_std = np.ascontiguousarray(self.shape_std, dtype=np.float32)
        self.colour_mean = np.ascontiguousarray(self.colour_mean, dtype=np.float32)
        self.colour_basis = np.ascontiguousarray(self.colour_basis, dtype=np.float32)
        self.colour_std = np.ascontiguousarray(self.colour_std, dtype=np.float32)
        self.triangles = np.ascontiguousarray(self.triangles, dtype=np.int32)
        self.landmarks = np.ascontiguousarray(self.landmarks, dtype=np.int32)
        if self.uv is not None:
            self.uv = np.ascontiguousarray(self.uv, dtype=np.float32)
        self._init_expressions()
        _validate(self)

    def _init_expressions(self) -> None:
        given = [x is not None for x in (self.expression_basis, self.expression_std, self.expression_names)]
        if any(given) and not all(given):
            raise ModelFormatError("expression_basis, expression_std and expression_names go together: "
                                   "give all three or none")
        n = self.shape_mean.shape[0] if self.shape_mean.ndim == 2 else 0
        if not any(given):  # no expressions: empty arrays, so callers can concatenate without a branch
            self.expression_basis = np.zeros((0, n, 3), np.float32)
            self.expression_std = np.zeros(0, np.float32)
            self.expression_names = ()
            return
        self.expression_basis = np.ascontiguousarray(self.expression_basis, dtype=np.float32)
        self.expression_std = np.ascontiguousarray(self.expression_std, dtype=np.float32)
        names = np.asarray(self.expression_names)
        if names.ndim != 1 or (names.size and names.dtype.kind not in "US"):
            raise ModelFormatError(f"expression_names must be a 1-D sequence of strings, got "
                                   f"{names.dtype} {names.shape}")
        self.expression_names = tuple(str(x) for x in names.tolist())

    # ------------------------------------------------------------------ sizes
    @property
    def n_vertices(self) -> int:
        return self.shape_mean.shape[0]

    @property
    def n_triangles(self) -> int:
        return self.triangles.shape[0]

    @property
    def n_shape(self) -> int:
        """Number of shape components K."""
        return self.shape_basis.shape[0]

    @property
    def n_colour(self) -> int:
        """Number of colour components L (0 for a shape-only model)."""
        return self.colour_basis.shape[0]

    @property
    def has_colour(self) -> bool:
        return self.n_colour > 0

    @property
    def n_expression(self) -> int:
        """Number of expression components E (0 for a model without expressions)."""
        return self.expression_basis.shape[0]

    @property
    def has_expressions(self) -> bool:
        return self.n_expression > 0

    # -------------------------------------------------------------- synthesis
    def shape(self, alpha: np.ndarray | None = None, expression: np.ndarray | None = None) -> np.ndarray:
        """Vertices for shape coefficients ``alpha`` and expression coefficients ``expression`` (σ units).

        ``alpha`` may be ``(k,)`` with ``k <= K`` (missing components are zero) or a batch
        ``(P, k)``; ``expression`` likewise ``(e,)`` or ``(P, e)`` with ``e <= E`` (leading batch
        dimensions broadcast against ``alpha``'s). The result is ``(N, 3)`` or ``(P, N, 3)`` float32.
        ``expression=None`` is the identity-only shape (the model's mean expression).
        """
        out = _synthesise(self.shape_mean, self.shape_basis, self.shape_std, alpha)
        if expression is None:
            return out
        return out + _displacement(self.expression_basis, self.expression_std, expression, "expression")

    def expression_displacement(self, expression: np.ndarray) -> np.ndarray:
        """The expression part alone: ``(N, 3)`` or ``(P, N, 3)`` float32 displacements (mm)."""
        return _displacement(self.expression_basis, self.expression_std, expression, "expression")

    def neutral_expression(self) -> np.ndarray:
        """The expression ``(E,)`` (σ units) that closes the mean face's mouth: the MAP expression,
        under its N(0, 1) prior, given that the inner lips' landmark pairs (iBUG 62/68, 63/67,
        64/66, 1-based) are at the same height to within 1 mm (lips at rest touch; the ground
        truths of ``xpop``'s neutral faces and of james have 0.3-2.7 mm between those points).

        ``e = 0`` is the mean of the scans, and most of them were scanned with the mouth open; a
        photo's face at rest has its lips together, so this is the expression a fit's expression prior
        is centred on. Zeros without an expression space or when the
        mesh has no mouth opening (:func:`engine.render.mouth_cavity`). Made once.
        """
        from ..render import mouth_cavity
        from ._neutralise import REST_GAP_SD_MM, lip_gaps

        cached = self.__dict__.get("_neutral_expression")
        if cached is not None:
            return cached.copy()
        e = np.zeros(self.n_expression)
        if self.n_expression and len(self.landmarks) == 68 and len(mouth_cavity(self)):
            X = self.expression_basis.astype(np.float64) * self.expression_std[:, None, None]
            gap = lip_gaps(self.shape_mean, self.landmarks)                              # (3,) mm, y up
            A = lip_gaps(X, self.landmarks).T / REST_GAP_SD_MM                           # (3, E) per σ
            e = -np.linalg.solve(A.T @ A + np.eye(len(X)), A.T @ gap / REST_GAP_SD_MM)   # (AᵀA/τ² + I) e = −Aᵀ gap/τ²
        self.__dict__["_neutral_expression"] = e
        return e.copy()

    def colour(self, beta: np.ndarray | None = None) -> np.ndarray:
        """Per-vertex RGB for colour coefficients ``beta`` (σ units), like :meth:`shape`.

        Values are not clipped; clip to [0, 1] for display.
        """
        return _synthesise(self.colour_mean, self.colour_basis, self.colour_std, beta)

    def sample(self, rng: np.random.Generator | int | None = None, n: int | None = None,
               limit: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
        """Draw coefficients from the prior, truncated at ``±limit`` σ.

        Returns ``(alpha, beta)`` of shapes ``(K,)``/``(L,)`` or ``(n, K)``/``(n, L)``.
        """
        rng = np.random.default_rng(rng)
        size = () if n is None else (n,)
        alpha = np.clip(rng.standard_normal(size + (self.n_shape,)), -limit, limit)
        beta = np.clip(rng.standard_normal(size + (self.n_colour,)), -limit, limit)
        return alpha, beta

    def sample_expression(self, rng: np.random.Generator | int | None = None, n: int | None = None,
                          limit: float = 3.0) -> np.ndarray:
        """Expression coefficients from their prior N(0, 1), truncated at ``±limit``: ``(E,)`` or ``(n, E)``."""
        rng = np.random.default_rng(rng)
        size = () if n is None else (n,)
        return np.clip(rng.standard_normal(size + (self.n_expression,)), -limit, limit)

    def project(self, vertices: np.ndarray | None = None, colours: np.ndarray | None = None,
                *, regularisation: float = 0.0) -> tuple[np.ndarray | None, np.ndarray | None]:
        """Least-squares coefficients of a face given in this model's topology.

        Solves ``min ‖B diag(σ) α − (x − x̄)‖² + regularisation ‖α‖²`` for shape (and likewise
        for colour). ``vertices``/``colours`` are ``(N, 3)``; pass ``None`` to skip one.
        """
        alpha = beta = None
        if vertices is not None:
            alpha = _project(self.shape_mean, self.shape_basis, self.shape_std,
                             np.asarray(vertices, np.float64), regularisation, "vertices")
        if colours is not None:
            beta = _project(self.colour_mean, self.colour_basis, self.colour_std,
                            np.asarray(colours, np.float64), regularisation, "colours")
        return alpha, beta

    def project_shape_expression(self, vertices: np.ndarray, *, regularisation: float = 0.0
                                 ) -> tuple[np.ndarray, np.ndarray]:
        """Joint least-squares identity and expression coefficients ``(alpha (K,), expression (E,))``.

        Solves ``min ‖[B diag(σ), X diag(ε)] [α; e] − (x − x̄)‖² + regularisation (‖α‖² + ‖e‖²)``:
        both priors are N(0, 1) in σ units, so one ``regularisation`` (mm² per σ²) serves both.
        """
        target = np.asarray(vertices, np.float64)
        k = self.n_shape
        basis = np.concatenate([self.shape_basis, self.expression_basis])
        std = np.concatenate([self.shape_std, self.expression_std])
        coeffs = _project(self.shape_mean, basis, std, target, regularisation, "vertices")
        return coeffs[:k], coeffs[k:]

    def landmark_positions(self, alpha: np.ndarray | None = None,
                           expression: np.ndarray | None = None) -> np.ndarray:
        """3D positions (mm) of the 68 landmarks for ``alpha`` and ``expression`` (computed on those
        rows only; batched like :meth:`shape`)."""
        mean = self.shape_mean[self.landmarks]
        basis = self.shape_basis[:, self.landmarks]
        out = _synthesise(mean, basis, self.shape_std, alpha)
        if expression is None:
            return out
        return out + _displacement(self.expression_basis[:, self.landmarks], self.expression_std,
                                   expression, "expression")

    def to_trimesh(self, alpha: np.ndarray | None = None, beta: np.ndarray | None = None,
                   expression: np.ndarray | None = None):
        """The face for ``(alpha, beta, expression)`` as a :class:`trimesh.Trimesh` with vertex colours."""
        import trimesh

        colours = np.clip(self.colour(beta), 0.0, 1.0)
        rgba = np.concatenate([np.round(colours * 255), np.full((self.n_vertices, 1), 255)], 1)
        return trimesh.Trimesh(self.shape(alpha, expression), self.triangles,
                               vertex_colors=rgba.astype(np.uint8), process=False)

    def export(self, file_obj: PathOrFile, alpha: np.ndarray | None = None,
               beta: np.ndarray | None = None, file_type: str | None = None,
               expression: np.ndarray | None = None) -> None:
        """Write the face for ``(alpha, beta, expression)`` as a mesh (any format trimesh exports)."""
        mesh = self.to_trimesh(alpha, beta, expression)
        if file_type is None:
            if not isinstance(file_obj, (str, os.PathLike)):
                raise ValueError("file_type is required when writing to a file object")
            file_type = Path(file_obj).suffix.lstrip(".").lower()
        mesh.export(file_obj, file_type=file_type)

    def truncated(self, n_shape: int | None = None, n_colour: int | None = None,
                  n_expression: int | None = None) -> "MorphableModel":
        """A copy keeping only the first ``n_shape`` / ``n_colour`` / ``n_expression`` components."""
        ks = self.n_shape if n_shape is None else min(n_shape, self.n_shape)
        kc = self.n_colour if n_colour is None else min(n_colour, self.n_colour)
        ke = self.n_expression if n_expression is None else min(n_expression, self.n_expression)
        return MorphableModel(self.shape_mean, self.shape_basis[:ks], self.shape_std[:ks],
                              self.colour_mean, self.colour_basis[:kc], self.colour_std[:kc],
                              self.triangles, self.landmarks, self.uv, dict(self.provenance),
                              self.name, self.units, *self._expression_arrays(ke))

    def with_expressions(self, basis: np.ndarray | None, std: np.ndarray | None,
                         names=None, provenance: dict | None = None) -> "MorphableModel":
        """A copy with the given expression space (``None``s: without one), other arrays shared."""
        return MorphableModel(self.shape_mean, self.shape_basis, self.shape_std, self.colour_mean,
                              self.colour_basis, self.colour_std, self.triangles, self.landmarks, self.uv,
                              dict(self.provenance if provenance is None else provenance), self.name,
                              self.units, basis, std, names)

    def _expression_arrays(self, k: int | None = None):
        if not self.has_expressions:
            return None, None, None
        k = self.n_expression if k is None else k
        return self.expression_basis[:k], self.expression_std[:k], self.expression_names[:k]

    def info(self) -> dict[str, Any]:
        """Summary: sizes, variance explained, provenance."""
        prov = self.provenance
        out: dict[str, Any] = {
            "name": self.name,
            "vertices": self.n_vertices,
            "triangles": self.n_triangles,
            "shape_components": self.n_shape,
            "colour_components": self.n_colour,
            "has_colour": self.has_colour,
            "units": self.units,
            "licence": prov.get("licence", "unknown"),
            "method": prov.get("method", "unknown"),
            "expression_components": self.n_expression,
        }
        if self.has_expressions:
            out["expression_names"] = list(self.expression_names)
            out["expression_source"] = prov.get("expressions", {}).get("source", "unknown")
        for key, std in (("shape", self.shape_std), ("colour", self.colour_std)):
            total = prov.get(f"{key}_total_variance")
            if total and len(std):
                out[f"{key}_variance_explained"] = float(np.sum(std.astype(np.float64) ** 2) / total)
        out["provenance"] = prov
        return out

    # --------------------------------------------------------------------- io
    def save(self, file_obj: PathOrFile) -> None:
        """Write the model as an uncompressed ``.npz``: schema version 2 with expressions, else 1
        (the lowest version that holds the model, so that older readers keep reading it)."""
        version = EXPRESSION_VERSION if self.has_expressions else 1
        arrays = dict(
            schema=np.array(SCHEMA), schema_version=np.array(version, np.int64),
            shape_mean=self.shape_mean, shape_basis=self.shape_basis, shape_std=self.shape_std,
            colour_mean=self.colour_mean, colour_basis=self.colour_basis, colour_std=self.colour_std,
            triangles=self.triangles, landmarks=self.landmarks, units=np.array(self.units),
            provenance=np.array(json.dumps(self.provenance, sort_keys=True)),
        )
        if self.uv is not None:
            arrays["uv"] = self.uv
        if self.has_expressions:
            arrays.update(expression_basis=self.expression_basis, expression_std=self.expression_std,
                          expression_names=np.array(self.expression_names, dtype=np.str_))
        if isinstance(file_obj, (str, os.PathLike)):
            path = Path(file_obj)
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(path.name + ".tmp")
            with open(tmp, "wb") as fh:  # write then rename: a reader never sees half a model
                np.savez(fh, **arrays)
            os.replace(tmp, path)
        else:
            np.savez(file_obj, **arrays)

    @classmethod
    def load(cls, file_obj: PathOrFile, name: str | None = None) -> "MorphableModel":
        """Read and validate a model written by :meth:`save`.

        Raises
        ------
        ModelFormatError
            If the file is not an npz, is a foreign npz, has a newer schema version, or has
            arrays of the wrong shape, dtype or non-finite values.
        """
        label = str(file_obj) if isinstance(file_obj, (str, os.PathLike)) else "<file>"
        if name is None:
            name = Path(file_obj).stem if isinstance(file_obj, (str, os.PathLike)) else "model"
        try:
            npz = np.load(file_obj, allow_pickle=False)
        except FileNotFoundError:
            raise
        except Exception as exc:  # zipfile.BadZipFile, ValueError, OSError...
            raise ModelFormatError(f"{label}: not a .npz archive ({exc})") from None
        if not hasattr(npz, "files"):
            raise ModelFormatError(f"{label}: a single .npy array, not a facefit model .npz")
        with npz:
            files = set(npz.files)
            if "schema" not in files:
                raise ModelFormatError(f"{label}: no 'schema' entry; this is not a facefit model "
                                       f"(keys: {sorted(files)[:8]})")
            try:
                schema = str(npz["schema"])
                version = int(npz["schema_version"])
            except Exception as exc:
                raise ModelFormatError(f"{label}: unreadable schema header ({exc})") from None
            if schema != SCHEMA:
                raise ModelFormatError(f"{label}: schema is {schema!r}, expected {SCHEMA!r}")
            if version > SCHEMA_VERSION:
                raise ModelFormatError(f"{label}: schema version {version} is newer than this "
                                       f"facefit reads ({SCHEMA_VERSION}); upgrade facefit")
            if version < 1:
                raise ModelFormatError(f"{label}: schema version {version} is not a valid version (1..{SCHEMA_VERSION})")
            _check_expression_keys(label, version, files)
            required = list(REQUIRED_ARRAYS) + (list(EXPRESSION_ARRAYS) if version >= EXPRESSION_VERSION else [])
            missing = [k for k in required if k not in files]
            if missing:
                raise ModelFormatError(f"{label}: missing arrays {missing}")
            try:
                arrays = {k: npz[k] for k in required}
                uv = npz["uv"] if "uv" in files else None
                units = str(npz["units"]) if "units" in files else "mm"
                provenance = json.loads(str(npz["provenance"])) if "provenance" in files else {}
            except Exception as exc:
                raise ModelFormatError(f"{label}: unreadable array ({exc})") from None
        for key in ("shape_mean", "shape_basis", "shape_std", "colour_mean", "colour_basis",
                    "colour_std") + (("uv",) if uv is not None else ()):
            arr = uv if key == "uv" else arrays[key]
            if arr.dtype.kind != "f":
                raise ModelFormatError(f"{label}: {key} has dtype {arr.dtype}, expected float")
        for key in INT_ARRAYS:
            if arrays[key].dtype.kind not in "iu":
                raise ModelFormatError(f"{label}: {key} has dtype {arrays[key].dtype}, expected int")
        for key, kind, want in (("expression_basis", "f", "float"), ("expression_std", "f", "float"),
                                ("expression_names", "U", "str")):
            if key in arrays and arrays[key].dtype.kind not in kind:
                raise ModelFormatError(f"{label}: {key} has dtype {arrays[key].dtype}, expected {want}")
        try:
            return cls(**arrays, uv=uv, provenance=provenance, name=name, units=units)
        except ModelFormatError as exc:
            raise ModelFormatError(f"{label}: {exc}") from None


def _check_expression_keys(label: str, version: int, files) -> None:
    """Expression arrays belong to version 2: refuse them in a version-1 file (a writer's mistake)."""
    present = [k for k in EXPRESSION_ARRAYS if k in files]
    if present and version < EXPRESSION_VERSION:
        raise ModelFormatError(f"{label}: {present} need schema version {EXPRESSION_VERSION}, "
                               f"the file says {version}")


def _displacement(basis: np.ndarray, std: np.ndarray, coeffs, what: str) -> np.ndarray:
    """``Σ cⱼ stdⱼ basisⱼ`` for ``coeffs (..., e)``: ``(N, 3)`` or ``(..., N, 3)`` float32."""
    c = np.asarray(coeffs, dtype=np.float32)
    if c.ndim == 0:
        raise ValueError(f"{what} coefficients must be (e,) or (P, e), got a scalar")
    k = c.shape[-1]
    if k > basis.shape[0]:
        raise ValueError(f"{k} {what} coefficients given but the model has {basis.shape[0]} {what} components")
    flat = basis[:k].reshape(k, -1 if k else int(np.prod(basis.shape[1:])))   # k = 0: no components
    out = (c.reshape(-1, k) * std[:k]) @ flat
    return out.reshape(c.shape[:-1] + basis.shape[1:])


def _synthesise(mean: np.ndarray, basis: np.ndarray, std: np.ndarray,
                coeffs: np.ndarray | None) -> np.ndarray:
    if coeffs is None:
        return mean.copy()
    c = np.asarray(coeffs, dtype=np.float32)
    k = c.shape[-1]
    if k > basis.shape[0]:
        raise ValueError(f"{k} coefficients given but the model has {basis.shape[0]} components")
    scaled = c * std[:k]
    flat = basis[:k].reshape(k, mean.size)          # k may be 0 (no components fitted)
    out = scaled @ flat if c.ndim == 1 else scaled.reshape(-1, k) @ flat
    out = out.reshape(c.shape[:-1] + mean.shape) + mean
    return out


def _project(mean, basis, std, target, regularisation, what):
    if target.shape != mean.shape:
        raise ValueError(f"{what} must have shape {mean.shape}, got {target.shape}")
    k = basis.shape[0]
    if k == 0:
        return np.zeros(0)
    a = (basis.reshape(k, -1).astype(np.float64) * std[:, None]).T  # (3N, K)
    b = (target - mean).ravel()
    if regularisation > 0:
        lhs = a.T @ a + regularisation * np.eye(k)
        return np.linalg.solve(lhs, a.T @ b)
    return np.linalg.lstsq(a, b, rcond=None)[0]


def _validate(m: MorphableModel) -> None:
    n = m.shape_mean.shape[0] if m.shape_mean.ndim == 2 else -1
    checks = [
        (m.shape_mean.ndim == 2 and m.shape_mean.shape[1] == 3 and n > 0,
         f"shape_mean must be (N, 3), got {m.shape_mean.shape}"),
        (m.shape_basis.ndim == 3 and m.shape_basis.shape[1:] == (n, 3),
         f"shape_basis must be (K, {n}, 3), got {m.shape_basis.shape}"),
        (m.shape_std.shape == (m.shape_basis.shape[0],),
         f"shape_std must be ({m.shape_basis.shape[0]},), got {m.shape_std.shape}"),
        (m.colour_mean.shape == (n, 3), f"colour_mean must be ({n}, 3), got {m.colour_mean.shape}"),
        (m.colour_basis.ndim == 3 and m.colour_basis.shape[1:] == (n, 3),
         f"colour_basis must be (L, {n}, 3), got {m.colour_basis.shape}"),
        (m.colour_std.shape == (m.colour_basis.shape[0],),
         f"colour_std must be ({m.colour_basis.shape[0]},), got {m.colour_std.shape}"),
        (m.triangles.ndim == 2 and m.triangles.shape[1] == 3 and len(m.triangles) > 0,
         f"triangles must be (F, 3), got {m.triangles.shape}"),
        (m.landmarks.shape == (N_LANDMARKS,), f"landmarks must be (68,), got {m.landmarks.shape}"),
        (m.uv is None or m.uv.shape == (n, 2), f"uv must be ({n}, 2)"),
        (m.expression_basis.ndim == 3 and m.expression_basis.shape[1:] == (n, 3),
         f"expression_basis must be (E, {n}, 3), got {m.expression_basis.shape}"),
        (m.expression_std.shape == (m.expression_basis.shape[0],),
         f"expression_std must be ({m.expression_basis.shape[0]},), got {m.expression_std.shape}"),
        (len(m.expression_names) == m.expression_basis.shape[0],
         f"expression_names must have {m.expression_basis.shape[0]} names, got {len(m.expression_names)}"),
    ]
    for ok, message in checks:
        if not ok:
            raise ModelFormatError(message)
    for key in ("triangles", "landmarks"):
        arr = getattr(m, key)
        if arr.size and (arr.min() < 0 or arr.max() >= n):
            raise ModelFormatError(f"{key} refer to vertices outside 0..{n - 1}")
    for key in ("shape_mean", "shape_basis", "shape_std", "colour_mean", "colour_basis",
                "colour_std", "uv", "expression_basis", "expression_std"):
        arr = getattr(m, key)
        if arr is not None and not np.all(np.isfinite(arr)):
            raise ModelFormatError(f"{key} contains NaN or infinite values")
    if np.any(m.shape_std < 0) or np.any(m.colour_std < 0):
        raise ModelFormatError("standard deviations must be non-negative")
    if m.has_expressions:
        _validate_expressions(m)


def _validate_expressions(m: MorphableModel) -> None:
    """Positive σ, unit-norm components (σ carries the size: a basis row off unit norm double-counts
    it), unique non-empty names."""
    if np.any(m.expression_std <= 0):
        bad = int(np.argmin(m.expression_std))
        raise ModelFormatError(f"expression_std must be positive; component {bad} "
                               f"({m.expression_names[bad]!r}) has {float(m.expression_std[bad])}")
    norms = np.linalg.norm(m.expression_basis.reshape(m.n_expression, -1).astype(np.float64), axis=1)
    off = np.flatnonzero(np.abs(norms - 1.0) > 1e-3)
    if off.size:
        raise ModelFormatError(f"expression_basis components must have unit norm; component {int(off[0])} "
                               f"({m.expression_names[off[0]]!r}) has norm {norms[off[0]]:.4g}")
    blank = [i for i, nm in enumerate(m.expression_names) if not nm.strip()]
    if blank:
        raise ModelFormatError(f"expression_names must be non-empty; component {blank[0]} has no name")
    seen: set[str] = set()
    dup = next((nm for nm in m.expression_names if nm in seen or seen.add(nm)), None)
    if dup is not None:
        raise ModelFormatError(f"expression_names must be unique; {dup!r} appears twice")


def load_model(file_obj: PathOrFile, name: str | None = None) -> MorphableModel:
    """Shorthand for :meth:`MorphableModel.load`."""
    return MorphableModel.load(file_obj, name=name)


__all__ = ["MorphableModel", "ModelFormatError", "load_model", "SCHEMA", "SCHEMA_VERSION", "EXPRESSION_ARRAYS"]

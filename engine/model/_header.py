"""A model file's sizes and provenance read from its ``.npz`` member headers, without loading the arrays.

For callers that list models but never fit them (the HTTP API): a 100 MB model is summarised in
milliseconds. The checks are the schema's (:mod:`._format`): schema name and version, required
arrays, their dtypes and the shapes that must agree; value checks (finiteness, index ranges) need
the data and are left to :meth:`MorphableModel.load`.
"""

from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ._format import (EXPRESSION_ARRAYS, EXPRESSION_VERSION, INT_ARRAYS, N_LANDMARKS, REQUIRED_ARRAYS, SCHEMA,
                      SCHEMA_VERSION, ModelFormatError, _check_expression_keys)


@dataclass(frozen=True)
class ModelHeader:
    """What :func:`read_model_header` finds: the sizes :meth:`MorphableModel.info` reports, and provenance."""

    name: str
    path: Path
    vertices: int
    triangles: int
    shape_components: int
    colour_components: int
    schema_version: int
    provenance: dict[str, Any] = field(default_factory=dict, compare=False)
    expression_components: int = 0

    @property
    def licence(self) -> str:
        return str(self.provenance.get("licence", "unknown"))

    @property
    def method(self) -> str:
        return str(self.provenance.get("method", "unknown"))


def _header(zf: zipfile.ZipFile, member: str) -> tuple[tuple[int, ...], np.dtype]:
    with zf.open(member) as fh:
        major, _minor = np.lib.format.read_magic(fh)
        read = np.lib.format.read_array_header_1_0 if major == 1 else np.lib.format.read_array_header_2_0
        shape, _fortran, dtype = read(fh)  # the header only, no data
    return tuple(shape), dtype


def _small(zf: zipfile.ZipFile, member: str):
    with zf.open(member) as fh:
        return np.lib.format.read_array(fh, allow_pickle=False)


def read_model_header(path: str | os.PathLike) -> ModelHeader:
    """Summarise the model file at ``path`` from its headers.

    Raises
    ------
    ModelFormatError
        Not an ``.npz``, a foreign or newer-schema file, a missing array, a wrong dtype, or array
        shapes that disagree (the same conditions :meth:`MorphableModel.load` refuses).
    """
    path = Path(path)
    label = path.name
    try:
        with zipfile.ZipFile(path) as zf:
            members = {n.removesuffix(".npy") for n in zf.namelist()}
            if "schema" not in members:
                raise ModelFormatError(f"{label}: no 'schema' entry; this is not a facefit model")
            schema = str(_small(zf, "schema.npy"))
            if schema != SCHEMA:
                raise ModelFormatError(f"{label}: schema is {schema!r}, expected {SCHEMA!r}")
            version = int(_small(zf, "schema_version.npy")) if "schema_version" in members else -1
            if not 1 <= version <= SCHEMA_VERSION:
                raise ModelFormatError(f"{label}: schema version {version} is not one this facefit reads "
                                       f"(1..{SCHEMA_VERSION})")
            _check_expression_keys(label, version, members)
            required = REQUIRED_ARRAYS + (EXPRESSION_ARRAYS if version >= EXPRESSION_VERSION else ())
            missing = [k for k in required if k not in members]
            if missing:
                raise ModelFormatError(f"{label}: missing arrays {missing}")
            heads = {k: _header(zf, f"{k}.npy") for k in required}
            provenance = json.loads(str(_small(zf, "provenance.npy"))) if "provenance" in members else {}
    except ModelFormatError:
        raise
    except (zipfile.BadZipFile, OSError, EOFError, ValueError, KeyError) as exc:
        raise ModelFormatError(f"{label}: cannot be read as a model ({exc})") from None
    _check_shapes(label, heads)
    (n, _), (k, _, _), (f, _) = heads["shape_mean"][0], heads["shape_basis"][0], heads["triangles"][0]
    n_expression = heads["expression_basis"][0][0] if "expression_basis" in heads else 0
    return ModelHeader(path.stem, path, n, f, k, heads["colour_basis"][0][0], version,
                       provenance if isinstance(provenance, dict) else {}, n_expression)


def _check_shapes(label: str, heads: dict[str, tuple[tuple[int, ...], np.dtype]]) -> None:
    shape = {k: v[0] for k, v in heads.items()}
    for key, (_, dtype) in heads.items():
        want = "iu" if key in INT_ARRAYS else "U" if key == "expression_names" else "f"
        if dtype.kind not in want:
            raise ModelFormatError(f"{label}: {key} has dtype {dtype}, expected "
                                   f"{ {'iu': 'int', 'U': 'str', 'f': 'float'}[want] }")
    mean = shape["shape_mean"]
    n = mean[0] if len(mean) == 2 and mean[1] == 3 else -1
    checks = [
        (n > 0, f"shape_mean must be (N, 3), got {mean}"),
        (len(shape["shape_basis"]) == 3 and shape["shape_basis"][1:] == (n, 3),
         f"shape_basis must be (K, {n}, 3), got {shape['shape_basis']}"),
        (shape["shape_std"] == shape["shape_basis"][:1], f"shape_std must be (K,), got {shape['shape_std']}"),
        (shape["colour_mean"] == (n, 3), f"colour_mean must be ({n}, 3), got {shape['colour_mean']}"),
        (len(shape["colour_basis"]) == 3 and shape["colour_basis"][1:] == (n, 3),
         f"colour_basis must be (L, {n}, 3), got {shape['colour_basis']}"),
        (shape["colour_std"] == shape["colour_basis"][:1], f"colour_std must be (L,), got {shape['colour_std']}"),
        (len(shape["triangles"]) == 2 and shape["triangles"][1] == 3 and shape["triangles"][0] > 0,
         f"triangles must be (F, 3), got {shape['triangles']}"),
        (shape["landmarks"] == (N_LANDMARKS,), f"landmarks must be ({N_LANDMARKS},), got {shape['landmarks']}"),
    ]
    if "expression_basis" in shape:
        e = shape["expression_basis"]
        checks += [
            (len(e) == 3 and e[1:] == (n, 3), f"expression_basis must be (E, {n}, 3), got {e}"),
            (shape["expression_std"] == e[:1], f"expression_std must be (E,), got {shape['expression_std']}"),
            (shape["expression_names"] == e[:1], f"expression_names must be (E,), got {shape['expression_names']}"),
        ]
    for ok, message in checks:
        if not ok:
            raise ModelFormatError(f"{label}: {message}")


__all__ = ["ModelHeader", "read_model_header"]

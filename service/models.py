"""The API's view of ``FACEFIT_MODEL_DIR``: which models exist and their sizes, without loading them.

The API never needs a model's arrays (the workers do the fitting), only its name and sizes for
``GET /v1/models`` and request validation. Those are read from the ``.npz`` member headers
(``numpy.lib.format.read_array_header``) and the small ``schema``/``provenance`` arrays, so
listing a folder of 100 MB models costs milliseconds. Entries are cached by file mtime and size.
"""

from __future__ import annotations

import json
import re
import threading
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .schemas import MODEL_NAME_PATTERN

_NAME = re.compile(MODEL_NAME_PATTERN)


@dataclass(frozen=True)
class ModelEntry:
    name: str
    path: Path
    vertices: int
    triangles: int
    shape_components: int
    colour_components: int
    licence: str
    method: str


def _header_shape(zf: zipfile.ZipFile, member: str) -> tuple[int, ...]:
    with zf.open(member) as fh:
        major, _minor = np.lib.format.read_magic(fh)
        read_header = np.lib.format.read_array_header_1_0 if major == 1 else np.lib.format.read_array_header_2_0
        shape, _, _ = read_header(fh)  # header only, no data
    return tuple(shape)


def _small_array(zf: zipfile.ZipFile, member: str):
    with zf.open(member) as fh:
        return np.lib.format.read_array(fh, allow_pickle=False)


def inspect_model(path: Path) -> ModelEntry:
    """Read a model's sizes from its file headers; raise ValueError if it is not a facefit model."""
    try:
        with zipfile.ZipFile(path) as zf:
            names = set(zf.namelist())
            need = {"schema.npy", "shape_mean.npy", "shape_basis.npy", "triangles.npy"}
            if not need <= names:
                raise ValueError(f"{path.name} is not a facefit model (missing {sorted(need - names)})")
            if str(_small_array(zf, "schema.npy")) != "facefit.morphable-model":
                raise ValueError(f"{path.name} is a foreign .npz, not a facefit model")
            n_vertices = _header_shape(zf, "shape_mean.npy")[0]
            n_shape = _header_shape(zf, "shape_basis.npy")[0]
            n_tri = _header_shape(zf, "triangles.npy")[0]
            n_colour = _header_shape(zf, "colour_basis.npy")[0] if "colour_basis.npy" in names else 0
            prov = {}
            if "provenance.npy" in names:
                try:
                    prov = json.loads(str(_small_array(zf, "provenance.npy")))
                except (ValueError, TypeError):
                    prov = {}
    except (zipfile.BadZipFile, OSError, EOFError) as exc:
        raise ValueError(f"{path.name} cannot be read as a model: {exc}") from exc
    return ModelEntry(path.stem, path, int(n_vertices), int(n_tri), int(n_shape), int(n_colour),
                      str(prov.get("licence", "unknown")), str(prov.get("method", "unknown")))


class ModelCatalogue:
    """Models in a folder, re-scanned at most every ``refresh_seconds``."""

    def __init__(self, folder: Path, refresh_seconds: float = 5.0):
        self.folder = Path(folder)
        self.refresh_seconds = refresh_seconds
        self._cache: dict[Path, tuple[tuple[float, int], ModelEntry | None, str | None]] = {}
        self._scanned_at = -1e9
        self._entries: dict[str, ModelEntry] = {}
        self._errors: dict[str, str] = {}
        self._lock = threading.Lock()

    def _scan(self) -> None:
        entries: dict[str, ModelEntry] = {}
        errors: dict[str, str] = {}
        paths = sorted(self.folder.glob("*.npz")) if self.folder.is_dir() else []
        for path in paths:
            if not _NAME.match(path.stem):
                errors[path.stem] = f"{path.name}: model names may only use letters, digits, '.', '_', '-'"
                continue
            try:
                st = path.stat()
            except OSError:
                continue
            key = (st.st_mtime, st.st_size)
            cached = self._cache.get(path)
            if cached is None or cached[0] != key:
                try:
                    cached = (key, inspect_model(path), None)
                except ValueError as exc:
                    cached = (key, None, str(exc))
                self._cache[path] = cached
            if cached[1] is not None:
                entries[path.stem] = cached[1]
            else:
                errors[path.stem] = cached[2]
        self._entries, self._errors = entries, errors

    def refresh(self, force: bool = False) -> None:
        with self._lock:
            if force or time.monotonic() - self._scanned_at > self.refresh_seconds:
                self._scan()
                self._scanned_at = time.monotonic()

    def entries(self) -> dict[str, ModelEntry]:
        self.refresh()
        return dict(self._entries)

    def errors(self) -> dict[str, str]:
        self.refresh()
        return dict(self._errors)

    def get(self, name: str) -> ModelEntry | None:
        entry = self.entries().get(name)
        if entry is None:  # maybe just added: look again now rather than after the refresh period
            self.refresh(force=True)
            entry = self._entries.get(name)
        return entry

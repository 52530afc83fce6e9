"""The API's view of ``FACEFIT_MODEL_DIR``: which models exist and their sizes, without loading them.

The API never needs a model's arrays (the workers do the fitting), only its name and sizes for
``GET /v1/models`` and request validation: :func:`engine.model.read_model_header` reads those from
the ``.npz`` member headers with the schema's own checks, so listing a folder of 100 MB models
costs milliseconds. Entries are cached by file mtime and size.
"""

from __future__ import annotations

import re
import threading
import time
from pathlib import Path

from engine.model import ModelFormatError, ModelHeader, read_model_header

from .schemas import MODEL_NAME_PATTERN

_NAME = re.compile(MODEL_NAME_PATTERN)

#: A catalogue entry is the engine's header summary (name, path, sizes, licence, method).
ModelEntry = ModelHeader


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
                    cached = (key, read_model_header(path), None)
                except ModelFormatError as exc:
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

    def cached(self, name: str) -> ModelEntry | None:
        """The entry from the last scan while it is fresh, without waiting or scanning (else ``None``)."""
        if time.monotonic() - self._scanned_at > self.refresh_seconds:
            return None
        return self._entries.get(name)

    def get(self, name: str) -> ModelEntry | None:
        entry = self.entries().get(name)
        if entry is None:  # maybe just added: look again now rather than after the refresh period
            self.refresh(force=True)
            entry = self._entries.get(name)
        return entry

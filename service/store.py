"""Where a job's input and results live: a small byte store keyed by (job id, name).

The API writes the uploaded photo, a worker reads it and writes ``mesh.glb``, ``report.json`` and
``overlay.png``, the API serves them. API and workers may run on different machines, so the
store must be shared: Redis (the default; results are small, a few MB at most) or a folder
every machine mounts. Which one is the setting ``FACEFIT_RESULT_STORE`` (``redis`` |
``filesystem``); another backend (S3, …) only has to implement :class:`ResultStore`.
"""

from __future__ import annotations

import os
import re
import shutil
import time
from abc import ABC, abstractmethod
from pathlib import Path
from typing import Any, Callable

from .settings import Settings

_SAFE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")


def _check(job_id: str, name: str) -> None:
    # ids and names become Redis keys and file names: keep them to a safe alphabet
    for what, value in (("job id", job_id), ("name", name)):
        if not _SAFE.match(value) or ".." in value:
            raise ValueError(f"invalid {what} {value!r}: use letters, digits, '.', '_' or '-'")


class ResultStore(ABC):
    """Bytes by (job id, name), each kept for ``ttl`` seconds."""

    @abstractmethod
    def put(self, job_id: str, name: str, data: bytes, ttl: int) -> None:
        """Store ``data``; it may be dropped ``ttl`` seconds later."""

    @abstractmethod
    def get(self, job_id: str, name: str) -> bytes | None:
        """The stored bytes, or ``None`` when absent or expired."""

    @abstractmethod
    def delete(self, job_id: str, name: str | None = None) -> None:
        """Delete one entry, or every entry of the job when ``name`` is ``None``."""

    def put_with(self, job_id: str, name: str, data: bytes, ttl: int, action: Callable[[Any], None]) -> None:
        """Store ``data`` and run ``action`` so that nobody sees the action's effect without the data.

        ``action(pipeline)`` gets a Redis pipeline to join when the store can make both one
        transaction (:class:`RedisResultStore`), else ``None``: then the data is stored first and
        removed again if the action fails.
        """
        self.put(job_id, name, data, ttl)
        try:
            action(None)
        except BaseException:
            self.delete(job_id)
            raise


    def stage(self, job_id: str, items: dict[str, bytes], ttl: int, pipeline) -> bool:
        """Add the writes of ``items`` to ``pipeline`` (a Redis pipeline the caller runs) and return
        True, when this store lives in that Redis; else return False and write nothing."""
        return False


class RedisResultStore(ResultStore):
    """One Redis hash per job (``<prefix>:result:<job id>``, field = name) with a TTL."""

    def __init__(self, connection, prefix: str = "facefit"):
        self.connection = connection
        self.prefix = prefix

    def _key(self, job_id: str) -> str:
        return f"{self.prefix}:result:{job_id}"

    def put(self, job_id: str, name: str, data: bytes, ttl: int, pipeline=None) -> None:
        """As :meth:`ResultStore.put`; with ``pipeline``, the commands join it (the caller executes it)."""
        _check(job_id, name)
        key = self._key(job_id)
        pipe = pipeline if pipeline is not None else self.connection.pipeline()
        pipe.hset(key, name, bytes(data))
        pipe.expire(key, int(ttl))
        if pipeline is None:
            pipe.execute()

    def get(self, job_id: str, name: str) -> bytes | None:
        _check(job_id, name)
        return self.connection.hget(self._key(job_id), name)

    def stage(self, job_id: str, items: dict[str, bytes], ttl: int, pipeline) -> bool:
        if pipeline.connection_pool is not self.connection.connection_pool:  # another Redis
            return False
        for name, data in items.items():
            self.put(job_id, name, data, ttl, pipeline=pipeline)
        return True

    def put_with(self, job_id: str, name: str, data: bytes, ttl: int, action: Callable[[Any], None]) -> None:
        # one MULTI/EXEC: the action (RQ's enqueue starts the MULTI) and the data land together or not at all
        with self.connection.pipeline() as pipe:
            action(pipe)
            self.put(job_id, name, data, ttl, pipeline=pipe)
            pipe.execute()

    def delete(self, job_id: str, name: str | None = None) -> None:
        _check(job_id, name or "all")
        if name is None:
            self.connection.delete(self._key(job_id))
        else:
            self.connection.hdel(self._key(job_id), name)


class FilesystemResultStore(ResultStore):
    """``<root>/<job id>/<name>``; expiry is the file's mtime + ttl, written into ``.expires``.

    Expired entries are treated as absent when read and removed by :meth:`purge_expired`
    (workers call it during their maintenance), so no cron job is needed.
    """

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)

    def _dir(self, job_id: str) -> Path:
        return self.root / job_id

    def put(self, job_id: str, name: str, data: bytes, ttl: int) -> None:
        _check(job_id, name)
        folder = self._dir(job_id)
        folder.mkdir(parents=True, exist_ok=True)
        tmp = folder / f".{name}.{os.getpid()}.tmp"
        tmp.write_bytes(bytes(data))
        os.replace(tmp, folder / name)  # readers never see half a file
        (folder / ".expires").write_text(str(time.time() + int(ttl)))

    def _expired(self, folder: Path) -> bool:
        try:
            return float((folder / ".expires").read_text()) < time.time()
        except (OSError, ValueError):
            return False

    def get(self, job_id: str, name: str) -> bytes | None:
        _check(job_id, name)
        folder = self._dir(job_id)
        if self._expired(folder):
            return None
        try:
            return (folder / name).read_bytes()
        except (FileNotFoundError, NotADirectoryError):
            return None

    def delete(self, job_id: str, name: str | None = None) -> None:
        _check(job_id, name or "all")
        if name is None:
            shutil.rmtree(self._dir(job_id), ignore_errors=True)
        else:
            (self._dir(job_id) / name).unlink(missing_ok=True)

    def purge_expired(self) -> int:
        """Remove every expired job folder; return how many were removed."""
        removed = 0
        if not self.root.is_dir():
            return 0
        for folder in self.root.iterdir():
            if folder.is_dir() and self._expired(folder):
                shutil.rmtree(folder, ignore_errors=True)
                removed += 1
        return removed


def make_store(settings: Settings, connection) -> ResultStore:
    """The store named by ``settings.result_store``."""
    if settings.result_store == "filesystem":
        return FilesystemResultStore(settings.result_dir)
    return RedisResultStore(connection, settings.key_prefix)

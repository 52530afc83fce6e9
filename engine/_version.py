"""The installed facefit version, recorded in every model file and report."""

from __future__ import annotations

from functools import lru_cache
from importlib.metadata import PackageNotFoundError, version

__all__ = ["facefit_version"]


@lru_cache(maxsize=1)
def facefit_version() -> str:
    try:
        return version("facefit")
    except PackageNotFoundError:  # pragma: no cover - running from a tree that is not installed
        return "unknown"

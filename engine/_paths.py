"""Where facefit finds its data and its models at run time (settings with defaults)."""

from __future__ import annotations

import os
from pathlib import Path

#: The project folder (the one holding ``pyproject.toml``) when running from a checkout.
PROJECT_DIR = Path(__file__).resolve().parent.parent


def model_dir() -> Path:
    """Folder of ``.npz`` models: ``$FACEFIT_MODEL_DIR``, default ``<project>/models``."""
    return Path(os.environ.get("FACEFIT_MODEL_DIR", PROJECT_DIR / "models"))


def default_model_path() -> Path:
    """The model used when none is named: ``$FACEFIT_MODEL``, default ``<model_dir>/default.npz``."""
    return Path(os.environ.get("FACEFIT_MODEL", model_dir() / "default.npz"))


def shared_dir() -> Path:
    """The shared data folder: ``$FACEFIT_SHARED``, default ``<project>/../shared``."""
    return Path(os.environ.get("FACEFIT_SHARED", PROJECT_DIR.parent / "shared"))

"""Shared fixtures. Area-specific fixtures live in their own test modules."""

from __future__ import annotations

from pathlib import Path

import pytest

from engine._paths import shared_dir
from engine.model import synthetic_model


@pytest.fixture(scope="session")
def tiny_model():
    """A deterministic synthetic model (2304 vertices, 20 + 20 components)."""
    return synthetic_model()


@pytest.fixture(scope="session")
def shared() -> Path:
    path = shared_dir()
    if not (path / "data").is_dir():
        pytest.fail(f"shared data folder not found at {path}; set FACEFIT_SHARED")
    return path


@pytest.fixture(scope="session")
def small_model_dir(tmp_path_factory):
    """A model folder holding a small synthetic ``default.npz`` (5 + 5 components): the service's tests."""
    folder = tmp_path_factory.mktemp("models")
    synthetic_model(n_shape=5, n_colour=5, resolution=24).save(folder / "default.npz")
    return folder

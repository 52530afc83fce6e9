"""The photo-only setting finds the face on the ``dev`` photos: the grid search
(:func:`engine.pose.search_pose`) starts the fit in the pose's basin, and the photo-only fit ends
within a few degrees of the true pose."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from engine.fitting import FitOptions, fit
from engine.fitting._expression import fit_view
from engine.fitting._landmarks import Landmarks2D, find_landmarks
from engine.fitting._start import initial_pose
from engine.io import load_image
from engine.landmarks import parse_landmarks


@pytest.fixture(scope="module")
def model():
    from engine._paths import default_model_path
    from engine.model import MorphableModel

    path = default_model_path()
    if not path.exists():
        pytest.skip(f"no model at {path} (make model)")
    return MorphableModel.load(path)


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def _start(model, image, points=None):
    opts = FitOptions(seed=0)
    marks = find_landmarks(points, image, opts) if points is not None else Landmarks2D(None, None)
    return initial_pose(image, fit_view(model, None, False), marks, opts, np.random.default_rng(0)).camera


@pytest.mark.parametrize("face", ["face_00", "face_03"])
def test_photo_only_fit_finds_the_pose(model, shared, face):
    """Frontal and turned photo of one face, no landmarks. The rotation between the two poses the
    fit finds matches the true one to 5° (the model's frame cancels in it, so this is the truth);
    each photo's pose is near the one its true landmarks give (itself a few degrees off) and the
    face's centre within 2 % of the photo; the
    search alone (yaw, not pitch: the reference's pitch in the model's frame is 10-20°) starts within 25°."""
    dev = shared / "data" / "benchmark" / "dev"
    found, truth = {}, {}
    for view in ("frontal", "turned"):
        stem = dev / f"{face}_{view}"
        image = load_image(stem.with_suffix(".jpg"))
        reference = _start(model, image, parse_landmarks(Path(f"{stem}.pts").read_bytes(), image.shape))
        searched = _start(model, image)
        assert _angle_deg(searched.R.T @ reference.R) < 25.0, view     # yaw only: the pitch is left to the fit
        found[view] = fit(image, model, landmarks=None, options={"generations": 100}, rng=1).camera
        truth[view] = np.asarray(json.loads(Path(f"{stem}.camera.json").read_text())["R_object_to_camera"])
        assert _angle_deg(found[view].R.T @ reference.R) < 10.0, view
        centre = model.shape_mean.mean(0)[None]
        assert np.linalg.norm(found[view].project(centre) - reference.project(centre)) < 10.0, view
    relative_found = found["turned"].R @ found["frontal"].R.T
    relative_truth = truth["turned"] @ truth["frontal"].T
    assert _angle_deg(relative_truth) > 15.0                      # the turned photo is turned
    assert _angle_deg(relative_found.T @ relative_truth) < 5.0

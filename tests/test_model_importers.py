"""Importing the public shape models (ICT-FaceKit, Surrey Face Model)."""

from __future__ import annotations

import numpy as np
import pytest

from engine.model import MorphableModel, import_ict, import_sfm, read_eos_model
from facefit.cli import main as facefit_main


@pytest.fixture(scope="module")
def ict(shared):
    return import_ict(shared / "models" / "ict-facekit")


@pytest.fixture(scope="module")
def sfm(shared):
    return import_sfm(shared / "models" / "sfm")


def test_ict_neutral_and_modes(ict, shared):
    with np.load(shared / "models" / "ict-facekit" / "ict_face_light.npz") as data:
        neutral = data["neutral"][:9409] * 10.0
        mode0 = data["identity_modes"][0, :9409] * 10.0
    assert ict.n_vertices == 9409 and ict.n_shape == 100 and ict.n_colour == 0
    np.testing.assert_allclose(ict.shape(), neutral, atol=1e-4)
    # coefficient 1 on component 0 is the published +1σ identity shape
    np.testing.assert_allclose(ict.shape(np.array([1.0])), neutral + mode0, atol=1e-3)
    # mm: outer eye corners about 89 mm apart (README: 8.92 cm)
    lm = ict.landmark_positions()
    assert np.linalg.norm(lm[36] - lm[45]) == pytest.approx(89.2, abs=0.5)
    assert lm[36, 0] < 0 < lm[45, 0]          # subject's right is -x
    info = ict.info()
    assert info["has_colour"] is False and "MIT" in info["licence"]
    assert ict.provenance["orthonormal"] is False


def test_sfm_matches_its_documented_numbers(sfm, shared):
    assert sfm.n_vertices == 3448 and sfm.n_shape == 63 and sfm.n_colour == 0 and sfm.n_triangles == 6736
    np.testing.assert_allclose((sfm.shape_std[:5].astype(np.float64)) ** 2,
                               [56502.4, 29755.4, 9637.5, 6954.5, 5171.6], rtol=1e-5)
    flat = sfm.shape_basis.reshape(63, -1).astype(np.float64)
    assert np.abs(flat @ flat.T - np.eye(63)).max() < 1e-5
    # README: eos draw_sample([1, -0.5, 0.7]) = mean + rescaled basis @ coeffs
    raw = read_eos_model(shared / "models" / "sfm" / "sfm_shape_3448.bin")
    coeffs = np.array([1.0, -0.5, 0.7])
    expect = raw["mean"] + (raw["basis"][:, :3] * np.sqrt(raw["eigenvalues"][:3])) @ coeffs
    np.testing.assert_allclose(sfm.shape(coeffs).ravel(), expect, atol=1e-3)
    np.testing.assert_allclose(sfm.shape(), raw["mean"].reshape(-1, 3), atol=1e-5)
    assert "non-commercial" in sfm.info()["licence"]


def test_sfm_landmarks_complete_and_plausible(sfm):
    lm = sfm.landmark_positions()
    assert len(np.unique(sfm.landmarks)) >= 66            # all 68 defined
    assert sfm.landmarks[36] == 177 and sfm.landmarks[45] == 610   # mapped ones kept as eos says
    assert np.linalg.norm(lm[36] - lm[45]) == pytest.approx(92.4, abs=0.2)
    # completed jaw: mirror-symmetric, descending from the temples to the chin
    np.testing.assert_allclose(lm[0:8, 0], -lm[16:8:-1, 0], atol=4.0)
    assert np.all(np.diff(lm[0:8, 1]) < 0) and abs(lm[7, 1] - lm[8, 1]) < 5.0
    # the inner mouth corners sit between the outer corners
    assert lm[48, 0] < lm[60, 0] < lm[64, 0] < lm[54, 0]
    assert "jaw" in sfm.provenance["landmark_notes"]


def test_round_trip_and_cli(ict, shared, tmp_path, capsys):
    path = tmp_path / "ict.npz"
    assert facefit_main(["model", "import-ict", str(shared / "models" / "ict-facekit"), "--out", str(path)]) == 0
    loaded = MorphableModel.load(path)
    np.testing.assert_array_equal(loaded.shape_basis, ict.shape_basis)
    assert facefit_main(["model", "import-sfm", str(shared / "models" / "sfm"), "--out", str(tmp_path / "s.npz")]) == 0
    capsys.readouterr()
    assert facefit_main(["model", "info", str(tmp_path / "s.npz")]) == 0
    text = capsys.readouterr().out
    assert "SHAPE ONLY" in text and "non-commercial" in text


def test_bad_folders_are_refused(tmp_path):
    with pytest.raises(FileNotFoundError, match="ict_face_light.npz"):
        import_ict(tmp_path)
    with pytest.raises(FileNotFoundError, match="sfm_shape_3448.bin"):
        import_sfm(tmp_path)
    (tmp_path / "sfm_shape_3448.bin").write_bytes(b"\x01\x00\x00\x00" + b"\x00" * 10)
    (tmp_path / "ibug_to_sfm.txt").write_text("[landmark_mappings]\n")
    with pytest.raises(ValueError, match="truncated|bad matrix"):
        import_sfm(tmp_path)

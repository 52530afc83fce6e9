import io

import numpy as np
import pytest

from engine.model import ModelFormatError, MorphableModel, synthetic_model


def test_round_trip_keeps_every_array(tmp_path, tiny_model):
    path = tmp_path / "m.npz"
    tiny_model.save(path)
    back = MorphableModel.load(path)
    assert back.name == "m"
    for key in ("shape_mean", "shape_basis", "shape_std", "colour_mean", "colour_basis",
                "colour_std", "triangles", "landmarks", "uv"):
        np.testing.assert_array_equal(getattr(back, key), getattr(tiny_model, key))
    assert back.provenance == tiny_model.provenance


def test_file_object_round_trip(tiny_model):
    buf = io.BytesIO()
    tiny_model.save(buf)
    buf.seek(0)
    assert MorphableModel.load(buf).n_vertices == tiny_model.n_vertices


def test_foreign_npz_is_refused(tmp_path):
    path = tmp_path / "foreign.npz"
    np.savez(path, weights=np.zeros(3))
    with pytest.raises(ModelFormatError, match="not a facefit model"):
        MorphableModel.load(path)


def test_not_an_archive_is_refused(tmp_path):
    path = tmp_path / "junk.npz"
    path.write_bytes(b"hello, this is not a zip file")
    with pytest.raises(ModelFormatError, match="not a .npz"):
        MorphableModel.load(path)


def _truncate_std(arrays):
    arrays["shape_std"] = arrays["shape_std"][:-1]


def _nan_colour(arrays):
    arrays["colour_mean"][0, 0] = np.nan


def _newer_schema(arrays):
    arrays["schema_version"] = np.array(9)


@pytest.mark.parametrize("corrupt, message", [(_truncate_std, "shape_std must be"),
                                              (_nan_colour, "colour_mean contains NaN"),
                                              (_newer_schema, "newer")])
def test_bad_files_are_refused(tmp_path, tiny_model, corrupt, message):
    path = tmp_path / "bad.npz"
    tiny_model.save(path)
    arrays = dict(np.load(path))
    corrupt(arrays)
    np.savez(path, **arrays)
    with pytest.raises(ModelFormatError, match=message):
        MorphableModel.load(path)


def test_project_recovers_coefficients(tiny_model):
    alpha, beta = tiny_model.sample(rng=1)
    a2, b2 = tiny_model.project(tiny_model.shape(alpha), tiny_model.colour(beta))
    np.testing.assert_allclose(a2, alpha, atol=1e-3)
    np.testing.assert_allclose(b2, beta, atol=1e-3)


def test_batched_synthesis_matches_single(tiny_model):
    alphas, _ = tiny_model.sample(rng=2, n=4)
    batch = tiny_model.shape(alphas)
    assert batch.shape == (4, tiny_model.n_vertices, 3)
    np.testing.assert_allclose(batch[2], tiny_model.shape(alphas[2]), atol=1e-4)
    np.testing.assert_allclose(tiny_model.landmark_positions(alphas[2]),
                               tiny_model.shape(alphas[2])[tiny_model.landmarks], atol=1e-4)


def test_prior_samples_are_bounded(tiny_model):
    alpha, beta = tiny_model.sample(rng=3, n=1000, limit=3.0)
    assert np.abs(alpha).max() <= 3.0 and np.abs(beta).max() <= 3.0


def test_export_ply_loads_back(tmp_path, tiny_model):
    import trimesh

    path = tmp_path / "face.ply"
    tiny_model.export(path)
    mesh = trimesh.load(path, process=False)
    assert len(mesh.vertices) == tiny_model.n_vertices


def test_synthetic_model_is_deterministic():
    a, b = synthetic_model(seed=4), synthetic_model(seed=4)
    np.testing.assert_array_equal(a.shape_basis, b.shape_basis)
    assert len(set(a.landmarks.tolist())) == 68

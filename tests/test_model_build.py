"""Model building: Procrustes, PCA, the registration registry and the ``facefit model`` CLI."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from engine.model import MorphableModel, build_model, generalised_procrustes, pca
from engine.model._pca import out_of_sample_variance
from engine.registration import REGISTRATIONS, RegistrationUnavailable
from facefit.cli import main as facefit_main


@pytest.fixture(scope="module")
def faces(tiny_model):
    """Ten faces sampled from the synthetic model (its topology and landmarks)."""
    alpha, _ = tiny_model.sample(np.random.default_rng(3), n=10)
    return tiny_model.shape(alpha).astype(np.float64), tiny_model.landmarks


def test_pca_with_all_components_reproduces_training_faces(faces):
    shapes, _ = faces
    result = pca(shapes, n_components=99)
    assert result.basis.shape == (9, *shapes.shape[1:])          # capped at n - 1
    flat = result.basis.reshape(9, -1)
    np.testing.assert_allclose(flat @ flat.T, np.eye(9), atol=1e-10)  # orthonormal
    assert np.all(np.diff(result.std) <= 0)
    # the kept variance is all of it (rank n - 1 data)
    assert np.sum(result.std ** 2) == pytest.approx(result.total_variance, rel=1e-10)
    for face in shapes[[0, 7]]:
        coeffs = flat @ (face - result.mean).ravel()
        np.testing.assert_allclose(result.mean + (coeffs @ flat).reshape(face.shape), face, atol=1e-8)


def test_pca_std_is_singular_value_over_sqrt_n_minus_1(faces):
    shapes, _ = faces
    result = pca(shapes, n_components=3)
    centred = (shapes - shapes.mean(0)).reshape(len(shapes), -1)
    sing = np.linalg.svd(centred, compute_uv=False)
    np.testing.assert_allclose(result.std, sing[:3] / np.sqrt(len(shapes) - 1))
    assert result.total_variance == pytest.approx(np.sum(sing ** 2) / (len(shapes) - 1))


def test_out_of_sample_variance_is_leave_one_out():
    rs = np.random.default_rng(0)
    data = rs.standard_normal((12, 20, 3)) * np.linspace(3.0, 0.2, 20)[None, :, None]
    flat = data.reshape(12, -1)
    got = out_of_sample_variance(data, 5)
    # the definition, the slow way: hold face i out, PCA of the others, project face i
    want = np.zeros(5)
    for i in range(12):
        others = np.delete(flat, i, 0)
        _, _, vt = np.linalg.svd(others - others.mean(0), full_matrices=False)
        want += (vt[:5] @ (flat[i] - others.mean(0))) ** 2
    np.testing.assert_allclose(got, want / 12, rtol=1e-9)
    # ranks the held-out PCAs cannot reach repeat the last one measured
    every = out_of_sample_variance(data, 11)
    assert every.shape == (11,) and every[-1] == every[-2]


def test_out_of_sample_prior_predicts_new_faces_better():
    """Few faces, many dimensions: the sample spectrum's tail misstates a new face's spread; the
    held-out estimate tracks it (checked on 2,000 new faces from the same population)."""
    rs = np.random.default_rng(1)
    spectrum = 1.0 / np.arange(1, 301) ** 0.7
    train = rs.standard_normal((40, 100, 3)) * np.sqrt(spectrum).reshape(100, 3)
    sample, held = pca(train, 20), pca(train, 20, prior="out-of-sample")
    assert held.prior == "out-of-sample" and sample.prior == "sample"
    np.testing.assert_array_equal(held.sample_std, sample.std)
    np.testing.assert_array_equal(held.basis, sample.basis)
    assert np.all(np.diff(held.std) <= 0)                       # isotonic: non-increasing
    new = rs.standard_normal((2000, 100, 3)) * np.sqrt(spectrum).reshape(100, 3)
    true_std = np.sqrt(np.mean((((new - sample.mean).reshape(2000, -1)) @ sample.basis.reshape(20, -1).T) ** 2, 0))
    tail = slice(5, 20)
    err_sample = np.abs(np.log(sample.std[tail] / true_std[tail])).mean()
    err_held = np.abs(np.log(held.std[tail] / true_std[tail])).mean()
    assert err_held < 0.5 * err_sample, (err_held, err_sample)
    with pytest.raises(ValueError, match="prior"):
        pca(train, 5, prior="bayes")


def test_model_from_pca_projects_a_training_face_exactly(faces, tiny_model):
    shapes, landmarks = faces
    result = pca(shapes, 99)
    colours = np.zeros_like(result.mean)
    model = MorphableModel(result.mean, result.basis, result.std, colours + 0.5, np.zeros((0, *colours.shape)),
                           np.zeros(0), tiny_model.triangles, landmarks)
    alpha, _ = model.project(shapes[4])
    np.testing.assert_allclose(model.shape(alpha), shapes[4], atol=1e-3)


def test_procrustes_removes_a_known_rigid_pose(faces):
    shapes, landmarks = faces
    rng = np.random.default_rng(5)
    posed = np.empty_like(shapes)
    for i, face in enumerate(shapes):
        rot = Rotation.from_euler("xyz", rng.uniform(-40, 40, 3), degrees=True).as_matrix()
        posed[i] = face @ rot.T + rng.uniform(-100, 100, 3)
    aligned_ref, _ = generalised_procrustes(shapes, landmarks)
    aligned, info = generalised_procrustes(posed, landmarks)
    # the same faces in other poses give the same aligned shapes (pose fully removed)
    np.testing.assert_allclose(aligned, aligned_ref, atol=1e-6)
    # rigid: sizes are kept
    size = lambda x: np.sqrt(np.sum((x - x.mean(0)) ** 2))  # noqa: E731
    assert size(aligned[2]) == pytest.approx(size(shapes[2]), rel=1e-9)
    # canonical frame: eyes along +x (left eye at +x), mouth below the eyes
    mean = aligned.mean(0)
    assert mean[landmarks[42:48], 0].mean() > mean[landmarks[36:42], 0].mean()
    assert mean[landmarks[48:68], 1].mean() < mean[landmarks[36:48], 1].mean()
    assert info["mode"] == "rigid"


def test_similarity_procrustes_normalises_size(faces):
    shapes, landmarks = faces
    scaled = shapes.copy()
    scaled[1] *= 1.3
    aligned, _ = generalised_procrustes(scaled, landmarks, mode="similarity")
    ref, _ = generalised_procrustes(shapes, landmarks, mode="similarity")
    np.testing.assert_allclose(aligned[1], ref[1], atol=1e-3)
    with pytest.raises(ValueError, match="rigid"):
        generalised_procrustes(shapes, landmarks, mode="affine")


def test_unavailable_registration_fails_clearly(monkeypatch):
    monkeypatch.setitem(type(REGISTRATIONS)._where, "resample", ("engine.registration._no_such_module", "X"))
    with pytest.raises(RegistrationUnavailable, match="'resample' is not available"):
        REGISTRATIONS["resample"]
    with pytest.raises(ValueError, match="unknown registration method"):
        build_model("/nonexistent", method="warp")


@pytest.mark.slow
def test_cli_builds_a_small_nricp_model(shared, tmp_path, capsys):
    out = tmp_path / "small.npz"
    reg_dir = tmp_path / "registered"
    code = facefit_main(["model", "build", str(shared / "data" / "scans"), "--out", str(out),
                         "--method", "nricp", "--limit", "4", "--components", "99",
                         "--registered-dir", str(reg_dir), "--quiet"])
    assert code == 0
    model = MorphableModel.load(out)
    assert model.n_shape == 3 and model.n_colour == 3           # 4 scans -> 3 components
    assert model.provenance["scan_count"] == 4 and model.provenance["method"] == "nricp"
    assert model.provenance["registered_landmark_error_mm"]["mean"] < 1.5
    # the expression space by default, through the crop map the registration recorded
    assert model.n_expression == 20 and model.expression_names[0] == "pc01_jawOpen"
    assert model.provenance["expressions"]["transfer"]["template_ids"] == "recorded by the registration"
    # the identity from the scans with their expressions removed (engine.model._neutralise)
    identity = model.provenance["identity"]
    assert identity["source"] == "neutral" and len(identity["lip_gap_per_sigma_mm"]) == 3
    assert identity["neutralised"]["scan_lip_gap_mm"]["after_max_abs"] < identity["neutralised"][
        "scan_lip_gap_mm"]["before_max"]
    # the registered scans share one topology, in the scans' own coordinates
    written = sorted(reg_dir.glob("scan_*.ply"))
    assert [p.stem for p in written] == ["scan_000", "scan_001", "scan_002", "scan_003"]
    meshes = [trimesh.load(p, process=False) for p in written]
    assert all(len(m.vertices) == model.n_vertices for m in meshes)
    assert all(np.array_equal(m.faces, model.triangles) for m in meshes)
    from engine.io import load_scan

    scan = load_scan(shared / "data" / "scans" / "scan_001.ply")
    err = np.linalg.norm(meshes[1].vertices[model.landmarks] - scan.landmarks, axis=1).mean()
    assert err < 1.5
    capsys.readouterr()
    assert facefit_main(["model", "info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "vertices:" in text and "variance explained" in text and "nricp" in text
    assert "identity: neutral; inner-lip gap change per σ" in text


@pytest.mark.slow
def test_cli_builds_a_small_resample_model(shared, tmp_path):
    out = tmp_path / "resample.npz"
    code = facefit_main(["model", "build", str(shared / "data" / "scans"), "--out", str(out),
                         "--method", "resample", "--limit", "4", "--quiet", "--expressions", "none"])
    assert code == 0
    model = MorphableModel.load(out)
    assert model.provenance["method"] == "resample" and model.n_shape == 3
    assert model.n_expression == 0 and model.provenance["expressions"] == {"source": "none"}
    assert model.provenance["identity"]["source"] == "as-scanned"       # nothing to remove expressions with


def test_cli_refuses_resample_when_missing(shared, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(type(REGISTRATIONS)._where, "resample", ("engine.registration._no_such_module", "X"))
    code = facefit_main(["model", "build", str(shared / "data" / "scans"), "--out", str(tmp_path / "x.npz"),
                         "--limit", "2", "--quiet"])
    assert code == 2
    assert "'resample' is not available" in capsys.readouterr().err
    assert not (tmp_path / "x.npz").exists()


def test_cli_info_flags_bad_files(tmp_path, capsys):
    bad = tmp_path / "bad.npz"
    np.savez(bad, x=np.zeros(3))
    assert facefit_main(["model", "info", str(bad)]) == 2
    assert "not a facefit model" in capsys.readouterr().err


def test_fill_hole_closes_a_loop_consistently(tiny_model):
    from engine.registration._nricp import boundary_loops, fill_hole

    vertices = tiny_model.shape_mean.astype(np.float64)
    keep = np.ones(len(vertices), bool)
    # punch an elongated hole (like an eye opening) into the synthetic face
    centre = vertices[tiny_model.landmarks[36:42]].mean(0)
    keep[(np.abs(vertices[:, 0] - centre[0]) < 14) & (np.abs(vertices[:, 1] - centre[1]) < 5)] = False
    triangles = tiny_model.triangles[np.all(keep[tiny_model.triangles], axis=1)]
    loops = boundary_loops(triangles, len(vertices))
    assert len(loops) == 2
    hole = min(loops, key=len)
    new_v, new_t = fill_hole(vertices, hole)
    all_v = np.concatenate([vertices, new_v])
    all_t = np.concatenate([triangles, new_t])
    assert len(boundary_loops(all_t, len(all_v))) == 1           # only the outer border is left
    mesh = trimesh.Trimesh(all_v, all_t, process=False)
    assert mesh.is_winding_consistent
    assert np.bincount(all_t.ravel()).max() <= 12               # no high-valence fan centre
    normals = trimesh.Trimesh(all_v, new_t, process=False).face_normals
    assert np.all(normals[:, 2] > 0)                            # the fill faces outwards (+z)

"""The model's expression space: schema version 2, synthesis with expressions, the ICT transfer."""

import json

import numpy as np
import pytest

from facefit.cli import main as facefit_main
from engine.model import ModelFormatError, MorphableModel, read_model_header, synthetic_model
from engine.model._expressions import (add_ict_expressions, expression_pca, ict_expression_template,
                                       sample_ict_weights, transfer_ict_shapes)


@pytest.fixture(scope="module")
def expressive():
    return synthetic_model(n_shape=8, n_colour=4, resolution=24, n_expression=4)


def _arrays(path):
    with np.load(path) as npz:
        return {k: npz[k] for k in npz.files}


# ------------------------------------------------------------------ format
def test_a_model_without_expressions_is_written_and_read_as_version_1(tmp_path, tiny_model):
    path = tmp_path / "v1.npz"
    tiny_model.save(path)
    arrays = _arrays(path)
    assert int(arrays["schema_version"]) == 1 and "expression_basis" not in arrays
    back = MorphableModel.load(path)
    assert back.n_expression == 0 and not back.has_expressions
    assert back.expression_basis.shape == (0, tiny_model.n_vertices, 3) and back.expression_names == ()
    assert read_model_header(path).expression_components == 0


def test_version_2_round_trip(tmp_path, expressive):
    path = tmp_path / "v2.npz"
    expressive.save(path)
    assert int(_arrays(path)["schema_version"]) == 2
    back = MorphableModel.load(path)
    np.testing.assert_array_equal(back.expression_basis, expressive.expression_basis)
    np.testing.assert_array_equal(back.expression_std, expressive.expression_std)
    assert back.expression_names == expressive.expression_names == (
        "jaw_open", "synthetic_01", "synthetic_02", "synthetic_03")
    header = read_model_header(path)
    assert (header.schema_version, header.expression_components) == (2, 4)


def test_identity_synthesis_is_unchanged_by_an_expression_space(tiny_model):
    with_expr = synthetic_model(n_expression=3)
    alpha = tiny_model.sample(rng=3, n=5)[0]
    assert tiny_model.shape(alpha).tobytes() == with_expr.shape(alpha).tobytes()
    assert tiny_model.landmark_positions(alpha[0]).tobytes() == with_expr.landmark_positions(alpha[0]).tobytes()


def test_shape_adds_the_expression_displacement_batched(expressive):
    alpha = expressive.sample(rng=1, n=3)[0]
    expr = expressive.sample_expression(rng=2, n=3)
    batch = expressive.shape(alpha, expr)
    assert batch.shape == (3, expressive.n_vertices, 3) and batch.dtype == np.float32
    for p in range(3):
        want = (expressive.shape(alpha[p]).astype(np.float64)
                + np.einsum("e,evc->vc", expr[p] * expressive.expression_std, expressive.expression_basis))
        np.testing.assert_allclose(batch[p], want, atol=1e-3)
        np.testing.assert_allclose(expressive.landmark_positions(alpha[p], expr[p]),
                                   batch[p][expressive.landmarks], atol=1e-4)
    # one identity with a batch of expressions broadcasts; fewer coefficients mean the rest are zero
    np.testing.assert_allclose(expressive.shape(alpha[0], expr)[1], batch[1] - expressive.shape(alpha[1])
                               + expressive.shape(alpha[0]), atol=1e-3)
    np.testing.assert_allclose(expressive.shape(None, [1.0]),
                               expressive.shape(None, [1.0, 0, 0, 0]), atol=0)
    with pytest.raises(ValueError, match="5 expression coefficients given but the model has 4"):
        expressive.shape(None, np.zeros(5))


def test_joint_projection_recovers_identity_and_expression(expressive):
    alpha = expressive.sample(rng=4)[0]
    expr = expressive.sample_expression(rng=5)
    a2, e2 = expressive.project_shape_expression(expressive.shape(alpha, expr))
    np.testing.assert_allclose(a2, alpha, atol=2e-3)
    np.testing.assert_allclose(e2, expr, atol=2e-3)


def test_truncated_keeps_expressions(expressive):
    small = expressive.truncated(n_shape=2, n_expression=2)
    assert (small.n_shape, small.n_expression) == (2, 2)
    assert small.expression_names == ("jaw_open", "synthetic_01")
    assert expressive.truncated(n_shape=2).n_expression == 4


def _v1_with_expressions(a):
    a["schema_version"] = np.array(1, np.int64)


def _no_names(a):
    del a["expression_names"]


def _short_std(a):
    a["expression_std"] = a["expression_std"][:-1]


def _scaled_basis(a):
    a["expression_basis"][1] *= 2.0


def _duplicate_name(a):
    a["expression_names"] = np.array(["jaw_open", "jaw_open", "b", "c"])


def _nan_basis(a):
    a["expression_basis"][0, 0, 0] = np.nan


def _zero_std(a):
    a["expression_std"][2] = 0.0


def _int_names(a):
    a["expression_names"] = np.arange(4)


def _wrong_vertex_count(a):
    a["expression_basis"] = a["expression_basis"][:, :-1]


@pytest.mark.parametrize("corrupt, message", [
    (_v1_with_expressions, r"need schema version 2, the file says 1"),
    (_no_names, r"missing arrays \['expression_names'\]"),
    (_short_std, r"expression_std must be \(4,\), got \(3,\)"),
    (_scaled_basis, r"unit norm; component 1 \('synthetic_01'\) has norm 2"),
    (_duplicate_name, r"unique; 'jaw_open' appears twice"),
    (_nan_basis, "expression_basis contains NaN"),
    (_zero_std, r"expression_std must be positive; component 2"),
    (_int_names, "expression_names has dtype int64, expected str"),
    (_wrong_vertex_count, r"expression_basis must be \(E, 576, 3\)"),
])
def test_bad_expression_arrays_are_refused(tmp_path, expressive, corrupt, message):
    path = tmp_path / "bad.npz"
    expressive.save(path)
    arrays = _arrays(path)
    corrupt(arrays)
    np.savez(path, **arrays)
    with pytest.raises(ModelFormatError, match=message):
        MorphableModel.load(path)


@pytest.mark.parametrize("corrupt, message", [(_v1_with_expressions, "need schema version 2"),
                                              (_no_names, "missing arrays"),
                                              (_short_std, "expression_std must be"),
                                              (_int_names, "expected str")])
def test_the_header_reader_refuses_them_too(tmp_path, expressive, corrupt, message):
    path = tmp_path / "bad.npz"
    expressive.save(path)
    arrays = _arrays(path)
    corrupt(arrays)
    np.savez(path, **arrays)
    with pytest.raises(ModelFormatError, match=message):
        read_model_header(path)


def test_expression_arrays_go_together(expressive):
    with pytest.raises(ModelFormatError, match="go together"):
        expressive.with_expressions(expressive.expression_basis, None, expressive.expression_names)


# --------------------------------------------------------- the ICT transfer
@pytest.fixture(scope="module")
def ict(shared):
    return ict_expression_template(shared / "models" / "ict-facekit")


@pytest.fixture(scope="module")
def nicp_like(ict):
    """An NICP-style crop of the template (in-order triangles and vertices) under a known similarity."""
    tv, tt, tl, shapes, names, n_ict = ict
    keep = np.linalg.norm(tv - tv[tl[30]], axis=1) < 100.0  # keeps all 68 landmarks
    tri = tt[np.all(keep[tt], axis=1)]
    used = np.unique(tri)
    remap = np.full(len(tv), -1)
    remap[used] = np.arange(len(used))
    angle = np.deg2rad(12.0)
    rot = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    scale = 0.9
    mean = scale * tv[used] @ rot.T + np.array([3.0, -20.0, 5.0])  # model = s R template + t
    rng = np.random.default_rng(0)
    basis = rng.standard_normal((1, len(used), 3))
    basis /= np.linalg.norm(basis)
    # the eye landmarks sit on the lid margin the eye fill cuts off: the nearest kept vertex, as NICP does
    landmarks = np.argmin(np.linalg.norm(tv[used][None] - tv[tl][:, None], axis=2), axis=1)
    model = MorphableModel(mean, basis, [1.0], np.full((len(used), 3), 0.5), np.zeros((0, len(used), 3)),
                           np.zeros(0), remap[tri], landmarks, provenance={"method": "nricp"}, name="crop")
    return model, used, rot, scale


def test_the_crop_map_is_recovered_from_the_triangles(ict, nicp_like):
    from engine.model._expressions import recover_template_ids

    model, used, _, _ = nicp_like
    tv, tt, tl = ict[:3]
    np.testing.assert_array_equal(recover_template_ids(model, tv, tt, tl), used)
    shuffled = model.with_expressions(None, None)
    shuffled.triangles = shuffled.triangles[::-1].copy()  # not an in-order crop any more
    with pytest.raises(ValueError, match="not an in-order crop"):
        recover_template_ids(shuffled, tv, tt, tl)


def test_jaw_open_moves_the_chin_down_and_parts_the_lips(shared, ict, nicp_like):
    model, used, rot, scale = nicp_like
    folder = shared / "models" / "ict-facekit"
    shapes, names, info = transfer_ict_shapes(model, folder)
    assert info["method"] == "correspondence" and info["template_ids"] == "recovered from the triangles"
    assert info["eye_fill_vertices"] == int(np.sum(used >= ict[5])) > 0
    jaw = shapes[names.index("jawOpen")]
    # the template's displacement carried by the model's similarity (model = s R template + t): s R d
    ict_jaw = ict[3][names.index("jawOpen")][used]
    np.testing.assert_allclose(jaw, scale * ict_jaw @ rot.T, atol=1e-6)
    down = -(jaw @ rot)[:, 1] / scale  # the displacement's "down" in the face's own frame, template mm
    lm = model.landmarks
    assert down[lm[8]] > 20.0                      # the chin moves down by 2-3 cm
    gap = down[lm[66]] - down[lm[62]]              # inner lower lip minus inner upper lip
    assert gap > 20.0 and abs(down[lm[62]]) < 5.0  # the lips part; the upper lip stays
    assert abs(down[lm[30]]) < 1.0 and abs(down[lm[39]]) < 0.5   # the nose and the eyes stay


def test_surface_transfer_agrees_with_the_correspondence(shared, nicp_like):
    model = nicp_like[0]
    folder = shared / "models" / "ict-facekit"
    exact, names, _ = transfer_ict_shapes(model, folder, method="correspondence")
    surface, _, info = transfer_ict_shapes(model, folder, method="surface")
    assert info["closest_distance_mm"]["median"] < 0.05  # the mean is the template surface itself
    j = names.index("jawOpen")
    err = np.linalg.norm(surface[j] - exact[j], axis=1)
    assert np.median(err) < 0.05 and np.quantile(err, 0.98) < 0.5 * np.linalg.norm(exact[j], axis=1).max()


def test_weight_prior_is_the_documented_one():
    names = ["jawOpen", "mouthClose", "mouthSmile_L", "mouthSmile_R", "eyeLookUp_L", "jawLeft", "jawRight"]
    w = sample_ict_weights(names, n=20000)
    assert w.min() >= 0 and w.max() <= 1
    jaw, close = w[:, 0], w[:, 1]
    assert np.all(close <= jaw) and np.all(close[jaw == 0] == 0)     # a corrective of jawOpen only
    assert np.all(w[:, 4] == 0)                                      # gaze left out
    assert not np.any((w[:, 5] > 0) & (w[:, 6] > 0))                 # jaw left xor right
    # a pair is symmetric with probability 0.75 (one weight, active with 0.15), else two independent sides
    either = (w[:, 2] > 0) | (w[:, 3] > 0)
    symmetric, p = 0.75, 0.15
    expected = symmetric * p / (symmetric * p + (1 - symmetric) * (1 - (1 - p) ** 2))
    assert abs(np.mean(w[either, 2] == w[either, 3]) - expected) < 0.03  # mostly symmetric smiles
    assert abs(np.mean(jaw > 0) - 0.4) < 0.02


def test_pca_coefficients_are_in_sigma_units(ict):
    shapes, names = ict[3][:, ::40], ict[4]
    w = sample_ict_weights(names, n=20000)
    basis, std, ict_weights, explained = expression_pca(shapes, w, 10)
    flat = basis.reshape(10, -1)
    np.testing.assert_allclose(flat @ flat.T, np.eye(10), atol=1e-6)
    assert np.all(np.diff(std) <= 0) and np.all(np.diff(explained) > 0) and explained[-1] < 1
    fresh = sample_ict_weights(names, n=20000, rng=7)  # other samples of the same prior
    disp = (fresh - fresh.mean(0)) @ shapes.reshape(len(names), -1)
    coeffs = disp @ flat.T / std
    np.testing.assert_allclose(coeffs.std(0), 1.0, atol=0.05)
    # +1σ of a component is the displacement of its ICT weights
    np.testing.assert_allclose(ict_weights[0] @ shapes.reshape(len(names), -1), std[0] * flat[0], atol=1e-6)
    assert names[int(np.argmax(np.abs(ict_weights[0])))] == "jawOpen"


def test_add_expressions_command(shared, tmp_path, capsys, nicp_like):
    src = tmp_path / "crop.npz"
    nicp_like[0].save(src)
    out = tmp_path / "crop_x.npz"
    assert facefit_main(["model", "add-expressions", str(src), str(out), "--expression-components", "12",
                         "--ict", str(shared / "models" / "ict-facekit")]) == 0
    model = MorphableModel.load(out)
    assert model.n_expression == 12 and model.expression_names[0] == "pc01_jawOpen"
    np.testing.assert_array_equal(model.shape_basis, nicp_like[0].shape_basis)
    ex = model.provenance["expressions"]
    assert ex["transfer"]["method"] == "correspondence" and "ICT-FaceKit" in ex["source"]
    assert len(ex["ict_weights_per_sigma"]) == 12 and len(ex["ict_weights_per_sigma"][0]) == 53
    capsys.readouterr()
    assert facefit_main(["model", "info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "expression 12" in text and "pc01_jawOpen" in text
    assert facefit_main(["model", "info", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["expression_components"] == 12
    assert facefit_main(["model", "add-expressions", str(tmp_path / "missing.npz"), str(out)]) == 2
    assert "add-expressions: error" in capsys.readouterr().err


def test_add_expressions_keeps_the_identity_arrays(shared, nicp_like):
    model = nicp_like[0]
    with_expr = add_ict_expressions(model, shared / "models" / "ict-facekit", n_components=6)
    for key in ("shape_mean", "shape_basis", "shape_std", "triangles", "landmarks"):
        assert getattr(with_expr, key).tobytes() == getattr(model, key).tobytes()
    assert with_expr.n_expression == 6 and model.n_expression == 0

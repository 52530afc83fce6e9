"""``mesh.glb``'s expression morph targets (``engine/output/_morph.py``): the default weights give the fitted face,
the Khronos validator passes, ``neutral.glb`` has none, and the sliders' directions say what their names say.

The model is a crop of the ICT-FaceKit template with the ICT expression space added (20 components, as
``make model`` builds it), made at test time from ``../shared``.
"""

from __future__ import annotations

import copy
import io
import json
import struct
import subprocess

import numpy as np
import pytest
import trimesh

from conftest import one_photo_result
from engine.model import MorphableModel, synthetic_model
from engine.model._expressions import add_ict_expressions, ict_expression_template
from engine.output import export_artefacts, export_glb, expression_controls
from engine.output._glb import _vertex_normals
from engine.output._morph import CONTROLS
from engine.render import Light
from test_output import VALIDATOR_DIR, _validator_node, frontal_camera


@pytest.fixture(scope="module")
def model(shared):
    """An NICP-style crop of the ICT template (its vertices in order) with the ICT expression space."""
    folder = shared / "models" / "ict-facekit"
    tv, tt, tl, _, _, _ = ict_expression_template(folder)
    keep = np.linalg.norm(tv - tv[tl[30]], axis=1) < 100.0
    tri = tt[np.all(keep[tt], axis=1)]
    used = np.unique(tri)
    remap = np.full(len(tv), -1)
    remap[used] = np.arange(len(used))
    basis = np.random.default_rng(0).standard_normal((2, len(used), 3))
    basis /= np.linalg.norm(basis.reshape(2, -1), axis=1)[:, None, None]
    landmarks = np.argmin(np.linalg.norm(tv[used][None] - tv[tl][:, None], axis=2), axis=1)
    bare = MorphableModel(tv[used], basis, [20.0, 10.0], np.full((len(used), 3), 0.6), np.zeros((0, len(used), 3)),
                          np.zeros(0), remap[tri], landmarks, provenance={"method": "nricp"}, name="ict-crop")
    return add_ict_expressions(bare, folder)


@pytest.fixture(scope="module")
def result(model):
    rng = np.random.default_rng(4)
    alpha = rng.normal(0, 1, model.n_shape)
    expression = np.clip(rng.normal(0, 1, model.n_expression), -2.5, 2.5)
    return one_photo_result(alpha=alpha, beta=np.zeros(0), expression=expression, energy=1.0,
                            vertices=np.asarray(model.shape(alpha, expression), np.float64),
                            colours=np.full((model.n_vertices, 3), 0.6), camera=frontal_camera(),
                            light=Light(direction=[0.0, 0.0, -1.0]), landmarks2d_fitted=np.zeros((68, 2)))


def _parse(data: bytes):
    """The glb's JSON and a reader of its float VEC3 accessors."""
    (length,) = struct.unpack("<I", data[12:16])
    gltf = json.loads(data[20:20 + length])
    start = 20 + length + 8

    def vec3(index):
        accessor = gltf["accessors"][index]
        view = gltf["bufferViews"][accessor["bufferView"]]
        return np.frombuffer(data, np.float32, accessor["count"] * 3, start + view["byteOffset"]).reshape(-1, 3)
    return gltf, vec3


def test_default_weights_give_the_fitted_face(model, result):
    data = export_glb(result, model, texture=False)
    before = export_glb(result, model, texture=False, morph_targets=False)       # the glb as it was
    gltf, vec3 = _parse(data)
    mesh = gltf["meshes"][0]
    prim = mesh["primitives"][0]
    assert len(prim["targets"]) == model.n_expression == 20
    assert mesh["extras"]["targetNames"] == list(model.expression_names)
    assert mesh["extras"]["targetNames"][0] == "pc01_jawOpen"
    np.testing.assert_allclose(mesh["weights"], result.expression, rtol=0, atol=1e-12)
    # the base is the identity at the model's mean expression (e = 0), in metres
    base = vec3(prim["attributes"]["POSITION"])
    np.testing.assert_array_equal(base, (np.asarray(model.shape(result.alpha), np.float64) * 1e-3).astype(np.float32))
    # each target: its component's +1σ displacement in the file's frame and units; min/max as glTF asks
    for j, target in enumerate(prim["targets"]):
        delta = vec3(target["POSITION"])
        expected = (model.expression_basis[j].astype(np.float64) * model.expression_std[j] * 1e-3).astype(np.float32)
        np.testing.assert_array_equal(delta, expected)
        accessor = gltf["accessors"][target["POSITION"]]
        assert accessor["min"] == delta.min(axis=0).tolist() and accessor["max"] == delta.max(axis=0).tolist()
    # what a viewer computes (float32) is today's baked positions to float32 precision
    weights = np.asarray(mesh["weights"], np.float32)
    shown = base + sum(w * vec3(t["POSITION"]) for w, t in zip(weights, prim["targets"]))
    old_gltf, old = _parse(before)
    old_attributes = old_gltf["meshes"][0]["primitives"][0]["attributes"]
    baked = old(old_attributes["POSITION"])
    np.testing.assert_allclose(shown, baked, rtol=0, atol=2 * np.spacing(np.float32(np.abs(baked).max())))
    # ... and its normals, once normalised, today's normals
    normals = vec3(prim["attributes"]["NORMAL"]) + sum(w * vec3(t["NORMAL"]) for w, t in zip(weights, prim["targets"]))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    np.testing.assert_allclose(normals, old(old_attributes["NORMAL"]), atol=2e-6)
    np.testing.assert_allclose(vec3(prim["attributes"]["NORMAL"]), _vertex_normals(
        np.asarray(model.shape(result.alpha), np.float64), model.triangles), atol=1e-6)


def test_size_is_two_dense_float32_vectors_per_vertex_and_target(model, result):
    added = len(export_glb(result, model, texture=False)) - len(export_glb(result, model, texture=False,
                                                                             morph_targets=False))
    dense = 2 * model.n_expression * model.n_vertices * 3 * 4             # POSITION + NORMAL deltas, float32
    assert dense <= added < dense + 16384, (added, dense)        # + the JSON: 40 accessors, views, extras


@pytest.mark.parametrize("texture", [False, True])
def test_morph_targets_pass_the_khronos_validator(model, result, tmp_path, texture):
    node = _validator_node()
    textured = copy.copy(model)
    if texture:
        xy = model.shape_mean[:, :2].astype(np.float64)
        textured.uv = (xy - xy.min(0)) / np.ptp(xy, axis=0)           # a planar layout is enough here
    path = tmp_path / "mesh.glb"
    export_glb(result, textured, path, texture=texture)
    assert "targets" in _parse(path.read_bytes())[0]["meshes"][0]["primitives"][0]
    proc = subprocess.run([node, str(VALIDATOR_DIR / "validate.js"), str(path)], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode in (0, 1), proc.stderr
    report = json.loads(proc.stdout)
    assert report["info"]["hasMorphTargets"] is True
    assert report["issues"]["numErrors"] == 0 and report["issues"]["numWarnings"] == 0, report["issues"]["messages"]


def test_neutral_glb_has_none_and_loaders_without_morphs_see_the_identity(model, result):
    blobs = export_artefacts(result, model, None, names=["mesh.glb", "neutral.glb"], texture="model")
    neutral, _ = _parse(blobs["neutral.glb"])
    assert "targets" not in neutral["meshes"][0]["primitives"][0] and "weights" not in neutral["meshes"][0]
    # trimesh reads the base positions only: the identity at e = 0, not the fitted face
    scene = trimesh.load(io.BytesIO(blobs["mesh.glb"]), file_type="glb", force="scene", process=False)
    mesh = list(scene.geometry.values())[0]
    np.testing.assert_allclose(mesh.vertices, np.asarray(model.shape(result.alpha)) * 1e-3, atol=1e-7)


def test_vertices_that_are_not_the_model_s_are_refused(model, result):
    moved = result.with_view(0, vertices=np.asarray(result.vertices) + [0.0, 0.5, 0.0])
    with pytest.raises(ValueError, match="morph targets at their default weights are 0.5 mm from the vertices"):
        export_glb(moved, model, texture=False)
    assert export_glb(moved, model, texture=False, morph_targets=False)     # without them it is a plain mesh
    with pytest.raises(ValueError, match="need a model with an expression space"):
        export_glb(moved, synthetic_model(), texture=False, morph_targets=True)


def test_slider_directions_activate_their_blendshapes(model):
    controls = expression_controls(model)
    assert set(controls) == set(CONTROLS) == {"smile", "jaw", "brows"}
    record = model.provenance["expressions"]
    names, per_sigma = record["ict_names"], np.asarray(record["ict_weights_per_sigma"])
    for control, shapes in CONTROLS.items():
        blend = per_sigma.T @ np.asarray(controls[control])          # ICT weights of one unit of the slider
        on = [names.index(s) for s in shapes]
        off = np.delete(np.arange(len(names)), on)
        assert blend[on].min() > 0.75, (control, blend[on])
        assert np.abs(blend[off]).max() < 0.35, (control, names[off[np.argmax(np.abs(blend[off]))]])
    # the jaw is mostly its own component, pc01_jawOpen
    jaw = np.asarray(controls["jaw"])
    assert np.argmax(np.abs(jaw)) == 0 and jaw[0] > 0


def test_slider_directions_by_name_without_ict_provenance():
    model = synthetic_model(n_expression=3)                  # components jaw_open, synthetic_01, synthetic_02
    assert expression_controls(model) == {"jaw": [1.0, 0.0, 0.0]}
    assert expression_controls(synthetic_model()) == {}

"""engine.output: glb (trimesh + Khronos validator), report keys, overlay, write_outputs."""

from __future__ import annotations

import io
import json
import os
import shutil
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest
import trimesh

from engine.model import synthetic_model
from engine.output import (REPORT_KEYS, bake_texture, export_glb, make_report, overlay_image, render_overlay,
                           srgb_to_linear, write_outputs)
from conftest import one_photo_result
from engine.render import Camera, Light, render

VALIDATOR_DIR = Path(__file__).resolve().parent.parent / "tools" / "gltf-validate"


def frontal_camera(size=256):
    # Object y up / z out of the face → OpenCV camera y down / z forward.
    return Camera(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, 600.0], 500.0, size / 2 - 0.5, size / 2 - 0.5, size, size)


def make_result(**fields):
    return one_photo_result(**fields, parameters={"focal": 500.0})


@pytest.fixture(scope="module")
def model():
    return synthetic_model()


@pytest.fixture(scope="module")
def fitted(model):
    rng = np.random.default_rng(3)
    alpha = rng.normal(0, 0.5, model.n_shape)
    beta = rng.normal(0, 0.5, model.n_colour)
    camera = frontal_camera()
    vertices = model.shape(alpha).astype(np.float64)
    colours = np.clip(model.colour(beta), 0, 1).astype(np.float64)
    fitted2d = camera.project(vertices[model.landmarks])
    given = fitted2d + rng.normal(0, 1.5, fitted2d.shape)
    history = {"best": np.linspace(10, 1, 5), "mean": np.linspace(20, 2, 5), "pc": np.full(5, 0.8),
               "pm": np.full(5, 0.05), "correlation": np.array([np.nan, 0.5, 0.6, 0.7, 0.8])}
    return make_result(
        method="ga", alpha=alpha, beta=beta, camera=camera, light=Light(direction=[0.3, -0.3, -1.0]),
        vertices=vertices, colours=colours, energy=1.0, energy_history=np.linspace(10, 1, 5), history=history,
        evaluations=500, seconds=0.5, timings={"landmarks": 0.0, "pose": 0.01, "optimise": 0.4},
        landmarks2d_input=given, landmarks2d_fitted=fitted2d,
        landmark_residuals_px=np.linalg.norm(fitted2d - given, axis=1), options={"population": 100, "seed": 1},
        stopped=False)


@pytest.fixture(scope="module")
def photo(model, fitted):
    rng = np.random.default_rng(5)
    background = rng.integers(0, 255, (256, 256, 3), dtype=np.uint8)
    return render(fitted.vertices, fitted.colours, model.triangles, fitted.camera, fitted.light,
                  background=background).to_uint8()


def _glb_json(data: bytes) -> dict:
    magic, version, length = struct.unpack("<4sII", data[:12])
    assert (magic, version, length) == (b"glTF", 2, len(data))
    json_length, kind = struct.unpack("<I4s", data[12:20])
    assert kind == b"JSON"
    return json.loads(data[20:20 + json_length])


def _load_trimesh(data: bytes) -> trimesh.Trimesh:
    scene = trimesh.load(io.BytesIO(data), file_type="glb", force="scene", process=False)
    meshes = list(scene.geometry.values())
    assert len(meshes) == 1
    return meshes[0]


def test_glb_vertex_colours_load_in_trimesh(model, fitted):
    data = export_glb(fitted, model, texture=False)
    gltf = _glb_json(data)
    prim = gltf["meshes"][0]["primitives"][0]
    assert set(prim["attributes"]) == {"POSITION", "NORMAL", "COLOR_0"}
    mesh = _load_trimesh(data)
    assert mesh.vertices.shape == fitted.vertices.shape and len(mesh.faces) == len(model.triangles)
    # Metres in the file: 1 mm = 0.001.
    np.testing.assert_allclose(mesh.vertices, fitted.vertices * 1e-3, atol=1e-6)
    np.testing.assert_array_equal(mesh.faces, model.triangles)
    # COLOR_0 holds linear colour (glTF), i.e. the sRGB vertex colours decoded.
    accessor = gltf["accessors"][prim["attributes"]["COLOR_0"]]
    view = gltf["bufferViews"][accessor["bufferView"]]
    bin_start = 20 + struct.unpack("<I", data[12:16])[0] + 8
    raw = np.frombuffer(data, np.float32, accessor["count"] * 3, bin_start + view["byteOffset"]).reshape(-1, 3)
    np.testing.assert_allclose(raw, srgb_to_linear(fitted.colours), atol=1e-6)


def test_glb_texture_bakes_vertex_colours(model, fitted):
    data = export_glb(fitted, model)  # the synthetic model has UVs → texture by default
    gltf = _glb_json(data)
    prim = gltf["meshes"][0]["primitives"][0]
    assert set(prim["attributes"]) == {"POSITION", "NORMAL", "TEXCOORD_0"}
    assert gltf["materials"][0]["pbrMetallicRoughness"]["baseColorTexture"] == {"index": 0, "texCoord": 0}
    assert gltf["images"][0]["mimeType"] == "image/jpeg"
    mesh = _load_trimesh(data)
    assert isinstance(mesh.visual, trimesh.visual.TextureVisuals)
    # Sampling the texture at the vertex UVs gives back the vertex colours (JPEG + bilinear: a few levels).
    sampled = mesh.visual.to_color().vertex_colors[:, :3].astype(float) / 255
    assert np.abs(sampled - fitted.colours).mean() < 0.02


def test_bake_texture_is_gouraud_in_uv_space():
    uv = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    colours = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [1.0, 1.0, 1.0]])
    tex = bake_texture(uv, colours, np.array([[0, 1, 2], [0, 2, 3]]), size=64).astype(float) / 255
    # Row 0 is v = 1 (the top), column 0 is u = 0: corners take their vertex's colour.
    np.testing.assert_allclose(tex[-1, 0], [1, 0, 0], atol=0.05)   # uv (0, 0)
    np.testing.assert_allclose(tex[-1, -1], [0, 1, 0], atol=0.05)  # uv (1, 0)
    np.testing.assert_allclose(tex[0, -1], [0, 0, 1], atol=0.05)   # uv (1, 1)
    np.testing.assert_allclose(tex[32, 32], [0.5, 0, 0.5], atol=0.05)  # centre of the diagonal (0)-(2)


def _validator_node() -> str:
    """The ``node`` that runs the validator; a missing one skips only outside CI (``CI`` or
    ``FACEFIT_REQUIRE_VALIDATOR`` set: it fails there, so CI never passes without validating)."""
    node = shutil.which("node")
    if node is None:
        missing = "node is not installed: cannot run the Khronos glTF validator"
    elif not (VALIDATOR_DIR / "node_modules" / "gltf-validator").is_dir():
        missing = f"gltf-validator is not installed: run 'make setup' (npm ci --prefix {VALIDATOR_DIR})"
    else:
        return node
    if os.environ.get("CI") or os.environ.get("FACEFIT_REQUIRE_VALIDATOR"):
        pytest.fail(f"{missing} (required: CI or FACEFIT_REQUIRE_VALIDATOR is set)")
    pytest.skip(missing)


def test_missing_validator_fails_in_ci_and_skips_elsewhere(monkeypatch, tmp_path):
    monkeypatch.setitem(globals(), "VALIDATOR_DIR", tmp_path)  # a folder without node_modules
    monkeypatch.delenv("CI", raising=False)
    monkeypatch.setenv("FACEFIT_REQUIRE_VALIDATOR", "1")
    with pytest.raises(pytest.fail.Exception, match="gltf-validator is not installed|node is not installed"):
        _validator_node()
    monkeypatch.delenv("FACEFIT_REQUIRE_VALIDATOR")
    monkeypatch.setenv("CI", "true")
    with pytest.raises(pytest.fail.Exception):
        _validator_node()
    monkeypatch.delenv("CI")
    with pytest.raises(pytest.skip.Exception):
        _validator_node()


@pytest.mark.parametrize("texture", [False, True, "photo", "photo-no-uv"])
def test_glb_passes_khronos_validator(model, fitted, photo, tmp_path, texture):
    from engine.output import PhotoView

    node = _validator_node()
    path = tmp_path / "mesh.glb"
    if texture in ("photo", "photo-no-uv"):
        # the photo's own texture; without model UVs through disc_uv (TEXCOORD_0 added)
        target = model if texture == "photo" else _without_uv(model)
        export_glb(fitted, target, path, photos=[PhotoView(photo, fitted.camera, fitted.light)])
        assert _glb_json(path.read_bytes())["asset"]["extras"]["texture"] == "photo"
    else:
        export_glb(fitted, model, path, texture=texture)
    proc = subprocess.run([node, str(VALIDATOR_DIR / "validate.js"), str(path)], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode in (0, 1), proc.stderr
    report = json.loads(proc.stdout)
    issues = report["issues"]
    assert issues["numErrors"] == 0, issues["messages"]
    assert issues["numWarnings"] == 0, issues["messages"]


def _without_uv(model):
    import copy

    bare = copy.copy(model)
    bare.uv = None
    return bare


def test_glb_refuses_bad_meshes(model, fitted):
    from engine.output import write_glb

    with pytest.raises(ValueError, match="finite"):
        write_glb(np.full((3, 3), np.nan), np.array([[0, 1, 2]]), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="vertex ids"):
        write_glb(np.zeros((3, 3)), np.array([[0, 1, 5]]), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="UV"):
        write_glb(np.eye(3), np.array([[0, 1, 2]]), np.zeros((3, 3)), texture=True)


def test_report_has_documented_keys_and_is_json(model, fitted):
    report = make_report(fitted, model)
    assert list(report) == list(REPORT_KEYS)
    text = json.dumps(report, allow_nan=False)  # plain types, no NaN
    again = json.loads(text)
    assert np.array(again["landmarks3d"]).shape == (68, 3)
    np.testing.assert_allclose(again["landmarks3d"], fitted.vertices[model.landmarks])
    assert np.array(again["landmarks2d"]["fitted"]).shape == (68, 2)
    assert np.array(again["landmarks2d"]["input"]).shape == (68, 2)
    assert again["landmark_residuals_px"]["mean"] == pytest.approx(fitted.landmark_residuals_px.mean())
    assert len(again["landmark_residuals_px"]["per_point"]) == 68
    assert again["camera"]["focal"] == 500.0 and np.array(again["camera"]["R"]).shape == (3, 3)
    assert set(again["light"]) >= {"direction", "ambient", "diffuse", "specular", "gain", "offset", "contrast"}
    assert again["history"]["correlation"][0] is None  # NaN → null
    assert again["model"]["name"] == "synthetic" and again["model"]["licence"] == "MIT"
    assert again["method"] == "ga" and again["evaluations"] == 500
    assert len(again["alpha"]) == model.n_shape and len(again["beta"]) == model.n_colour
    assert again["energy_history"] == pytest.approx(list(np.linspace(10, 1, 5)))


def test_report_photo_only_fit(model, fitted):
    report = make_report(fitted.with_view(landmarks2d_input=None, landmark_residuals_px=None, landmarks_source=None), model)
    assert report["landmarks2d"]["input"] is None and report["landmarks2d"]["source"] == "none"
    assert report["landmark_residuals_px"]["mean"] is None
    json.dumps(report, allow_nan=False)


def test_overlay_draws_face_and_landmarks(model, fitted, photo):
    png = render_overlay(photo, fitted, model)
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    from engine.io import load_image

    decoded = load_image(png)
    assert decoded.shape == photo.shape
    plain = overlay_image(photo, fitted, model, outline=False, draw_landmarks=False, legend=False)
    # Rendering the fitted face over its own rendering changes little inside the face...
    mask = render(fitted.vertices, fitted.colours, model.triangles, fitted.camera, fitted.light).mask
    assert np.abs(plain[mask].astype(int) - photo[mask]).mean() < 3
    assert np.array_equal(plain[~mask], photo[~mask])  # ... and nothing outside it
    # The landmark dots are there: red at the fitted landmarks.
    x, y = np.round(fitted.landmarks2d_fitted[30]).astype(int)
    assert decoded[y, x, 0] > 200 and decoded[y, x, 1] < 120


def _silhouette(view, model, camera=None):
    return render(view.vertices, view.colours, model.triangles, camera or view.camera, view.light).mask


def _near(mask, px: int):
    """The pixels within ``px`` of ``mask`` (a square neighbourhood)."""
    import cv2

    return cv2.dilate(mask.astype(np.uint8), np.ones((2 * px + 1, 2 * px + 1), np.uint8)).astype(bool)


def _assert_shows_face(overlay, photo, view, model, camera=None, ignore=None):
    """The overlay mixes the fitted face into the photo inside its silhouette, outlines the silhouette,
    and leaves the photo alone farther than a few pixels from it (landmark dots included); the pixels
    of ``ignore`` (the legend) are not looked at."""
    import cv2

    from engine.output._overlay import OUTLINE_COLOUR

    mask = _silhouette(view, model, camera)
    assert mask.mean() > 0.05
    looked = np.ones(mask.shape, bool) if ignore is None else ~ignore
    inner = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool) & looked
    changed = np.abs(overlay.astype(int) - photo.astype(int)).max(axis=2) > 20
    assert changed[inner].mean() > 0.97                   # the face is drawn over the photo ...
    far = ~_near(mask, 8) & looked
    assert np.array_equal(overlay[far], photo[far])       # ... and nowhere else
    dots = np.zeros(mask.shape, bool)
    for points in (view.landmarks2d_input, view.landmarks2d_fitted):
        for x, y in np.round(_scaled_to(points, view.camera, mask.shape)).astype(int):
            dots[max(y - 4, 0):y + 5, max(x - 4, 0):x + 5] = True
    cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))     # a border pixel has a 4-neighbour outside
    rim = mask & ~cv2.erode(mask.astype(np.uint8), cross).astype(bool) & looked & ~dots
    yellow = np.abs(overlay[rim].astype(int) - OUTLINE_COLOUR).max(axis=1) < 60
    assert yellow.mean() > 0.95                           # its outline is drawn along the silhouette


def _scaled_to(points, camera, shape):
    """Pixel positions in ``camera``'s image → in an image of ``shape`` (the overlay drawn smaller)."""
    return (np.asarray(points, np.float64) + 0.5) * (shape[1] / camera.width, shape[0] / camera.height) - 0.5


def test_overlay_blends_the_fitted_face_half_and_half_inside_its_silhouette(model, fitted):
    import cv2

    photo = np.full((256, 256, 3), (30, 70, 200), np.uint8)     # no face in it: the render shows against it
    overlay = overlay_image(photo, fitted, model, legend=False)
    _assert_shows_face(overlay, photo, fitted, model)
    face = render(fitted.vertices, fitted.colours, model.triangles, fitted.camera, fitted.light)
    inner = cv2.erode(face.mask.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
    no_dots = overlay_image(photo, fitted, model, draw_landmarks=False, legend=False)
    inner &= (overlay == no_dots).all(axis=2)
    expected = 0.5 * photo[inner] + 0.5 * face.to_uint8()[inner]
    assert np.abs(overlay[inner] - expected).max() <= 1   # 50 % away from the dots and the outline
    assert inner.sum() > 0.5 * face.mask.sum()


def test_overlay_of_each_photo_shows_its_own_view(model, fitted):
    """Several photos: each overlay shows the face as that photo's camera sees it."""
    from dataclasses import replace

    from engine.output import export_artefacts
    from engine.io import load_image

    angle = np.radians(25)
    turn = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    camera2 = replace(fitted.camera, R=fitted.camera.R @ turn, t=[15.0, 5.0, 640.0])
    fitted2 = camera2.project(fitted.vertices[model.landmarks])
    v0 = fitted.views[0]
    two = replace(fitted, views=[v0, replace(v0, index=1, name="photo 2", camera=camera2,
                                             landmarks2d_fitted=fitted2, landmarks2d_input=fitted2 + 1.0)])
    photos = [np.full((256, 256, 3), (30, 70, 200), np.uint8), np.full((256, 256, 3), (20, 200, 40), np.uint8)]
    blobs = export_artefacts(two, model, photos, names=["overlay.png", "overlay_2.png"])
    overlays = [load_image(blobs[name]) for name in ("overlay.png", "overlay_2.png")]
    for overlay, photo, view in zip(overlays, photos, two.views):
        legend = np.zeros(overlay.shape[:2], bool)
        legend[:56, :160] = True                              # the legend, top left
        _assert_shows_face(overlay, photo, view, model, ignore=legend)
    assert (_silhouette(two.views[0], model) != _silhouette(two.views[1], model)).mean() > 0.02


def test_overlay_of_a_big_photo_is_drawn_smaller(model, fitted):
    """Over ``max_pixels`` the overlay is drawn at one smaller scale, the face where it is in the photo."""
    from dataclasses import replace

    from engine.io import load_image
    from engine.output import OVERLAY_MAX_PIXELS, export_artefacts, overlay_size
    from service.settings import Settings

    assert overlay_size(4000, 3000) == (1632, 1224) and 1632 * 1224 <= OVERLAY_MAX_PIXELS
    assert overlay_size(512, 512) == (512, 512)
    assert Settings.defaults().overlay_max_pixels == OVERLAY_MAX_PIXELS        # the worker's = the CLI's
    plain = np.full((256, 256, 3), (30, 70, 200), np.uint8)
    small = overlay_image(plain, fitted, model, legend=False, max_pixels=128 * 128)
    assert small.shape == (128, 128, 3)
    cam = fitted.camera
    half = replace(cam, focal=cam.focal / 2, cx=(cam.cx + 0.5) / 2 - 0.5, cy=(cam.cy + 0.5) / 2 - 0.5,
                   width=128, height=128)
    _assert_shows_face(small, plain[::2, ::2], fitted.views[0], model, camera=half)
    blob = export_artefacts(fitted, model, plain, names=["overlay.png"], overlay_max_pixels=128 * 128)["overlay.png"]
    assert load_image(blob).shape == (128, 128, 3)
    with pytest.raises(ValueError, match="overlay_max_pixels"):
        export_artefacts(fitted, model, plain, names=["overlay.png"], overlay_max_pixels=0)


def test_write_outputs(model, fitted, photo, tmp_path):
    paths = write_outputs(fitted, model, photo, tmp_path / "out")
    assert set(paths) == {"mesh.glb", "report.json", "overlay.png", "neutral.glb"}
    for path in paths.values():
        assert path.exists() and path.stat().st_size > 0
    _load_trimesh(paths["mesh.glb"].read_bytes())
    assert json.loads(paths["report.json"].read_text())["method"] == "ga"


def test_artefacts_come_from_one_exporter_table(model, fitted, photo, tmp_path):
    from engine.output import EXPORTERS, MEDIA_TYPES, OUTPUT_NAMES, export_artefacts

    assert OUTPUT_NAMES == ("mesh.glb", "report.json", "overlay.png", "neutral.glb") == tuple(EXPORTERS)
    assert MEDIA_TYPES == {"mesh.glb": "model/gltf-binary", "report.json": "application/json",
                           "overlay.png": "image/png", "neutral.glb": "model/gltf-binary"}
    blobs = export_artefacts(fitted, model, photo)
    assert list(blobs) == list(OUTPUT_NAMES) and all(isinstance(b, bytes) for b in blobs.values())
    paths = write_outputs(fitted, model, photo, tmp_path / "out")
    assert {name: path.read_bytes() for name, path in paths.items()} == blobs   # written = exported
    assert list(export_artefacts(fitted, model, None, names=["report.json"])) == ["report.json"]
    with pytest.raises(ValueError, match="unknown artefact"):
        export_artefacts(fitted, model, photo, names=["mesh.obj"])
    with pytest.raises(ValueError, match="photo"):
        export_artefacts(fitted, model, None, names=["overlay.png"])


@pytest.mark.parametrize("source, expected", [("given", "given"), ("detected", "detected"), (None, None)])
def test_report_says_where_the_landmarks_came_from(model, fitted, source, expected):
    report = make_report(fitted.with_view(landmarks_source=source), model)
    assert report["landmarks2d"]["source"] == expected     # None: a result that does not say (photo-only is "none")
    # the detector and its licence, only when it found the landmarks (the report's and each photo's)
    for part in (report["landmarks2d"], report["photos"][0]["landmarks2d"]):
        assert (part["detector"] is not None) == (source == "detected")
    if source == "detected":
        assert "commercial" in report["landmarks2d"]["detector"]["licence"]


def test_one_photo_texture_is_baked_once_for_mesh_and_neutral(model, fitted, photo, monkeypatch):
    """mesh.glb and neutral.glb share one bake of the photo (same UVs, same photo on the same face)."""
    import dataclasses

    from engine.output import _texture, export_artefacts

    moved = fitted.vertices + np.array([0.0, -0.5, 0.3])       # as if an expression had moved the face
    expressive = dataclasses.replace(fitted.with_view(vertices=moved, expression=np.array([0.5])),
                                     expression_names=("pc01",))
    calls = []
    real = _texture.bake_photo_texture
    monkeypatch.setattr(_texture, "bake_photo_texture", lambda *a, **k: calls.append(1) or real(*a, **k))
    out = export_artefacts(expressive, model, photo)
    assert {"mesh.glb", "neutral.glb"} <= set(out) and len(calls) == 1
    mesh, neutral = trimesh.load(io.BytesIO(out["mesh.glb"]), file_type="glb", force="mesh"), \
        trimesh.load(io.BytesIO(out["neutral.glb"]), file_type="glb", force="mesh")
    a = np.asarray(mesh.visual.material.baseColorTexture)
    b = np.asarray(neutral.visual.material.baseColorTexture)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(mesh.vertices, neutral.vertices)     # two meshes, one texture

"""The photo's own texture (engine/output/_texture.py): albedo recovered where the photo sees the
face, the model colour where it does not, several photos blended, texture="photo"|"model"."""

from __future__ import annotations

import json
import struct

import cv2
import numpy as np
import pytest

from engine.io import write_pts
from engine.model import synthetic_model
from engine.objective import euler_matrices
from engine.output import PhotoView, bake_photo_texture, bake_texture, disc_uv, export_artefacts, export_glb
from engine.render import Camera, Light, render

SIZE = 256
# a light that exercises every term that has to be undone: coloured ambient/diffuse, specular,
# gain, offset and contrast
LIGHT = Light(direction=[0.3, -0.3, -1.0], ambient=[0.5, 0.45, 0.45], diffuse=[0.5, 0.5, 0.45], specular=0.15,
              shininess=12, gain=[1.05, 0.95, 1.0], offset=[0.02, 0.0, 0.01], contrast=0.9)


@pytest.fixture(scope="module")
def face():
    model = synthetic_model()
    rng = np.random.default_rng(3)
    vertices = model.shape(rng.normal(0, 0.5, model.n_shape)).astype(np.float64)
    albedo = np.clip(model.colour(rng.normal(0, 0.5, model.n_colour)), 0, 1).astype(np.float64)
    return model, vertices, albedo


def camera_at(vertices, yaw):
    """A 256² camera 600 mm in front of the face, the head turned by ``yaw`` rad."""
    R = np.diag([1.0, -1.0, -1.0]) @ euler_matrices(np.array([0.0, yaw, 0.0]))
    return Camera(R, np.array([0, 0, 600.0]) - R @ vertices.mean(0), 500.0, 127.5, 127.5, SIZE, SIZE)


def photo_of(face, yaw):
    model, vertices, albedo = face
    cam = camera_at(vertices, yaw)
    image = render(vertices, albedo, model.triangles, cam, LIGHT, background=np.array([0.1, 0.8, 0.1])).to_uint8()
    return PhotoView(image, cam, LIGHT)


def _truth(face):
    model, _, albedo = face
    return bake_texture(model.uv, albedo, model.triangles, SIZE).astype(float) / 255


def test_bake_recovers_albedo_where_seen_and_keeps_model_colour_where_hidden(face):
    model, vertices, _ = face
    grey = np.full_like(vertices, 0.5)             # the fallback differs from the true albedo
    baked = bake_photo_texture(vertices, grey, model.triangles, model.uv, [photo_of(face, 0.9)], size=SIZE)
    texture = baked.image.astype(float) / 255
    seen = baked.chart & (baked.weight > 0.999)
    hidden = baked.chart & (baked.weight == 0)
    assert seen.sum() > 0.3 * baked.chart.sum() and hidden.sum() > 0.2 * baked.chart.sum()
    error = np.abs(texture[seen] - _truth(face)[seen])
    assert error.mean() < 0.01 and np.percentile(error, 95) < 0.03      # shading undone
    np.testing.assert_allclose(texture[hidden], 0.5, atol=1.5 / 255)    # model colour only
    # the hidden texels are the ones that face away from this camera
    from engine.output import texel_surface
    from engine.render import vertex_normals

    chart, tri_ids, bary = texel_surface(model.uv, model.triangles, SIZE)
    normals = np.einsum("mk,mkc->mc", bary, vertex_normals(vertices, model.triangles)[model.triangles[tri_ids]])
    towards = np.zeros((SIZE, SIZE))
    towards[chart] = -(normals @ photo_of(face, 0.9).camera.R.T)[:, 2]     # ≈ cos to the camera axis
    assert np.median(towards[seen]) > 0.5 > np.median(towards[hidden])


def test_weights_fall_off_without_a_seam(face):
    model, vertices, albedo = face
    baked = bake_photo_texture(vertices, albedo, model.triangles, model.uv, [photo_of(face, 0.9)], size=SIZE)
    w, chart = baked.weight, baked.chart
    # neighbouring chart texels never jump between "photo" and "model": feathered, not cut
    for dw, both in ((np.abs(np.diff(w, axis=0)), chart[1:] & chart[:-1]),
                     (np.abs(np.diff(w, axis=1)), chart[:, 1:] & chart[:, :-1])):
        assert dw[both].max() < 1.5 / (SIZE / 48)          # ≤ √2 steps of 1 / feather
    assert 0 < ((w > 0) & (w < 1) & chart).sum()           # a transition band exists


def test_several_photos_blend_by_visibility(face):
    model, vertices, _ = face
    grey = np.full_like(vertices, 0.5)
    left, right = photo_of(face, -0.8), photo_of(face, 0.8)
    one = bake_photo_texture(vertices, grey, model.triangles, model.uv, [left], size=SIZE)
    two = bake_photo_texture(vertices, grey, model.triangles, model.uv, [left, right], size=SIZE)
    assert two.photo_fraction > one.photo_fraction + 0.1
    np.testing.assert_array_less(one.weight - 1e-6, two.weight)    # a second photo only adds
    seen = two.chart & (two.weight > 0.999)
    error = np.abs(two.image.astype(float)[seen] / 255 - _truth(face)[seen])
    assert error.mean() < 0.01


def test_a_view_with_its_own_mesh(face):
    """A photo of a different expression brings its own vertices: texels are looked up on that mesh."""
    model, vertices, _ = face
    grey = np.full_like(vertices, 0.5)
    view = photo_of(face, 0.3)
    moved = vertices + np.array([0.0, 0.0, -30.0])            # this photo's mesh sits 30 mm back …
    own = PhotoView(view.image, Camera(view.camera.R, view.camera.t + view.camera.R @ [0.0, 0.0, 30.0],
                                       view.camera.focal, view.camera.cx, view.camera.cy, SIZE, SIZE),
                    view.light, vertices=moved)                # … and its camera with it: the same picture
    a = bake_photo_texture(vertices, grey, model.triangles, model.uv, [view], size=SIZE)
    b = bake_photo_texture(vertices, grey, model.triangles, model.uv, [own], size=SIZE)
    np.testing.assert_allclose(a.weight, b.weight, atol=1e-6)
    assert np.abs(a.image.astype(int) - b.image.astype(int)).max() <= 1
    wrong = PhotoView(view.image, own.camera, view.light)      # the shared mesh with the moved camera
    assert bake_photo_texture(vertices, grey, model.triangles, model.uv, [wrong], size=SIZE).photo_fraction \
        != pytest.approx(a.photo_fraction, abs=1e-3)


def test_disc_uv_does_not_fold(face):
    model, _, _ = face
    uv = disc_uv(model.shape_mean, model.triangles)
    t = model.triangles
    a, b = uv[t[:, 1]] - uv[t[:, 0]], uv[t[:, 2]] - uv[t[:, 0]]
    area = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    assert (area > 0).all() and uv.min() >= 0.0 and uv.max() <= 1.0
    # not mirrored: the subject's left (+x) is to the right in the texture (+u), up is up (+v)
    assert np.corrcoef(uv[:, 0], model.shape_mean[:, 0])[0, 1] > 0.5
    assert np.corrcoef(uv[:, 1], model.shape_mean[:, 1])[0, 1] > 0.5


def _result(face, view):
    from conftest import one_photo_result

    model, vertices, albedo = face
    lm = view.camera.project(vertices[model.landmarks])
    return one_photo_result(alpha=np.zeros(model.n_shape), beta=np.zeros(model.n_colour), camera=view.camera,
                            light=view.light, vertices=vertices, colours=np.full_like(albedo, 0.5), energy=0.0,
                            landmarks2d_input=lm, landmarks2d_fitted=lm)


def _extras(glb: bytes) -> dict:
    length = struct.unpack("<I", glb[12:16])[0]
    return json.loads(glb[20:20 + length])["asset"]["extras"]


def test_export_artefacts_texture_option(face):
    model = face[0]
    view = photo_of(face, 0.3)
    result = _result(face, view)
    photo = export_artefacts(result, model, view.image, names=["mesh.glb"])["mesh.glb"]
    plain = export_artefacts(result, model, view.image, names=["mesh.glb"], texture="model")["mesh.glb"]
    assert plain == export_glb(result, model)                          # "model" is the old glb
    assert _extras(photo)["texture"] == "photo" and _extras(plain)["texture"] == "model"
    assert 0.5 < _extras(photo)["photo_fraction"] <= 1.0
    with pytest.raises(ValueError, match="texture must be one of photo, model"):
        export_artefacts(result, model, view.image, texture="scan")
    with pytest.raises(ValueError, match="needs every photo"):
        export_artefacts(result, model, None, names=["mesh.glb"])
    assert list(export_artefacts(result, model, None, names=["report.json"])) == ["report.json"]


def test_cli_texture_flag(face, tmp_path, capsys):
    from facefit.cli import main

    model = face[0]
    view = photo_of(face, 0.3)
    model.save(tmp_path / "synthetic.npz")
    cv2.imwrite(str(tmp_path / "face.png"), view.image[..., ::-1])
    write_pts(tmp_path / "face.pts", view.camera.project(face[1][model.landmarks]))
    common = ["fit", str(tmp_path / "face.png"), "--landmarks", str(tmp_path / "face.pts"), "--model",
              str(tmp_path / "synthetic.npz"), "--population", "8", "--generations", "2", "--seed", "1", "--quiet"]
    extras = {}
    for flag in ([], ["--texture", "model"], ["--texture", "photo"]):
        out = tmp_path / ("out" + "-".join(flag))
        assert main([*common, *flag, "--out", str(out)]) == 0, capsys.readouterr().err
        extras[tuple(flag)] = _extras((out / "mesh.glb").read_bytes())["texture"]
    assert extras == {(): "photo", ("--texture", "model"): "model", ("--texture", "photo"): "photo"}
    with pytest.raises(SystemExit) as exit_:
        main([*common, "--texture", "scan", "--out", str(tmp_path / "bad")])
    assert exit_.value.code == 2

"""Shared fixtures. Area-specific fixtures live in their own test modules."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from engine._paths import shared_dir
from engine.model import synthetic_model


@pytest.fixture(scope="session")
def tiny_model():
    """A deterministic synthetic model (2304 vertices, 20 + 20 components)."""
    return synthetic_model()


def photo_of(model, seed: int, scale: float, camera=None, background=(0.2, 0.3, 0.4)):
    """A photo of a face drawn from ``model`` at ``scale`` σ (shape and colour) under a specular light,
    seen by ``camera`` (default: frontal, 900 mm, 256²), as ``(RenderResult, camera, light, α, β, rng)``;
    ``rng`` is the seeded generator after the draw, for noise that goes with this photo."""
    from engine.render import Camera, Light, render

    rng = np.random.default_rng(seed)
    a, b = model.sample(rng)
    a, b = scale * a, scale * b
    cam = camera if camera is not None else Camera(np.diag([1.0, -1, -1]), [0, 0, 900], 1200, 128, 128, 256, 256)
    light = Light(direction=[0.2, -0.3, -0.93], ambient=[0.5, 0.55, 0.5], diffuse=[0.45, 0.4, 0.4],
                  specular=0.1, shininess=18)
    result = render(model.shape(a), np.clip(model.colour(b), 0, 1), model.triangles, cam, light,
                    background=np.asarray(background, np.float64))
    return result, cam, light, a, b, rng


@pytest.fixture(scope="session")
def render_face(tiny_model):
    """``render_face(seed, scale)``: :func:`photo_of` the tiny model, frontal."""
    return lambda seed, scale: photo_of(tiny_model, seed, scale)


@pytest.fixture(scope="session")
def both_paths():
    """``energies(obj, X)``: the batched energies of ``X`` by the fused kernel and by the numpy path."""
    def energies(obj, X):
        use = obj.use_kernel
        try:
            obj.use_kernel = True
            e1 = obj.energy_full(X)
            obj.use_kernel = False
            e2 = obj.energy_full(X)
        finally:
            obj.use_kernel = use
        return e1, e2
    return energies


@pytest.fixture(scope="session")
def landmark_paths_agree():
    """``check(obj, xp, x, lay)``: at ``xp`` (a perturbed vector) the analytic gradient of ``obj`` =
    central finite differences and its energy = the batched energy; at ``xp`` and ``x`` the
    kernel's landmark term = the numpy path's (``rtol``; 0 asks for equality)."""
    def check(obj, xp, x, lay, rtol: float = 1e-9):
        e, g = obj.energy_and_gradient(xp)
        assert e == pytest.approx(obj.energy_full(xp[None])[0], rel=1e-5)
        h = 1e-6
        fd = np.array([(obj.energy_and_gradient(xp + h * ei)[0] - obj.energy_and_gradient(xp - h * ei)[0]) / (2 * h)
                       for ei in np.eye(len(xp))])
        np.testing.assert_allclose(g, fd, rtol=1e-4, atol=1e-7 * np.abs(fd).max())
        use = obj.use_kernel
        try:
            X = np.stack([xp, x])
            obj.use_kernel = True
            e1 = obj.energy_full(X, parts=True)[1]["landmarks"]
            obj.use_kernel = False
            e2 = obj.energy_full(X, parts=True)[1]["landmarks"]
        finally:
            obj.use_kernel = use
        np.testing.assert_allclose(e1, e2, rtol=rtol, atol=0)
    return check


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


_VIEW_FIELDS = ("camera", "light", "vertices", "expression", "parameters", "landmarks2d_input", "landmarks2d_fitted",
                "landmark_residuals_px", "landmarks_source", "landmark_convention", "landmark_vertices",
                "focal_source", "noise")


def one_photo_result(**fields):
    """A :class:`engine.fitting.FitResult` of one photo from the single-photo fields (camera, light,
    vertices, landmarks, …) and the shared ones, for tests of what consumes a fit."""
    from scipy.optimize import OptimizeResult

    from engine.fitting import FitResult, PhotoFit

    view = {k: fields.pop(k) for k in _VIEW_FIELDS if k in fields}
    lm = view.get("landmarks2d_input")
    fitted = view.get("landmarks2d_fitted")
    n = len(fitted) if fitted is not None else 68
    view.setdefault("expression", np.zeros(0))
    view.setdefault("parameters", {})
    view.setdefault("landmarks2d_input", None)
    view.setdefault("landmarks2d_fitted", fitted)
    view.setdefault("landmark_residuals_px", np.full(n, np.nan) if lm is None else np.linalg.norm(fitted - lm, axis=1))
    view.setdefault("landmarks_source", None if lm is None else "given")
    view.setdefault("landmark_convention", None if lm is None else "3d")
    view.setdefault("landmark_vertices", None)
    view.setdefault("focal_source", "given")
    view.setdefault("noise", {})
    photo = PhotoFit(index=0, name="photo 1", energy=float(fields.get("energy", 0.0)), energy_parts={},
                     colours=fields["colours"], **view)
    fields.setdefault("optimizer_result", OptimizeResult(x=np.zeros(3), fun=fields.get("energy", 0.0)))
    for key, default in (("energy_history", np.zeros(1)), ("history", {}), ("evaluations", 1), ("seconds", 0.0),
                         ("timings", {}), ("options", {}), ("stopped", False), ("method", "ga")):
        fields.setdefault(key, default)
    return FitResult(views=[photo], **fields)


@pytest.fixture(scope="session")
def two_faces(shared, tmp_path_factory):
    """A photo of two people built here from two real photos (nothing of it is committed): LFPW image_0001
    at its own size on the left (the larger face, 179 px, where it is in its own photo, so its .pts holds)
    and image_0002 at 0.75 on the right (112 px), on black. A dict: ``image``, ``path`` (its PNG),
    ``single`` and ``single_path`` (image_0001 alone), ``pts`` (image_0001's annotation, 0-based)."""
    import cv2

    from engine.io import load_image, read_pts

    folder = shared / "data" / "photos" / "superviseddescent_lfpw"
    large, small = load_image(folder / "image_0001.png"), load_image(folder / "image_0002.png")
    small = cv2.resize(small, (round(small.shape[1] * 0.75), round(small.shape[0] * 0.75)),
                       interpolation=cv2.INTER_AREA)
    image = np.zeros((large.shape[0], large.shape[1] + small.shape[1], 3), np.uint8)
    image[:, :large.shape[1]] = large
    top = (large.shape[0] - small.shape[0]) // 2
    image[top:top + small.shape[0], large.shape[1]:] = small
    path = tmp_path_factory.mktemp("two-faces") / "two_faces.png"
    cv2.imwrite(str(path), image[..., ::-1])
    return {"image": image, "path": path, "single": large, "single_path": folder / "image_0001.png",
            "pts": read_pts(folder / "image_0001.pts"), "split": large.shape[1]}


#: the phone photos' 35 mm-equivalent focal length (EXIF FocalLengthIn35mmFilm)
PHONE_FOCAL_35 = 28


@pytest.fixture(scope="session")
def phone_photos(shared, tmp_path_factory):
    """A shared photo as a phone stores it, built here (nothing of it is committed): the ``dev`` frontal photo
    cropped to 400 x 512 (portrait), its pixels stored turned a quarter counter-clockwise with EXIF orientation 6
    ("turn 90° clockwise to show") and ``FocalLengthIn35mmFilm`` = :data:`PHONE_FOCAL_35`, encoded as HEIC
    (pillow-heif, which writes the orientation as the file's ``irot``) and as AVIF (Pillow). A dict: ``upright``
    (the photo as it should decode), ``pts`` (its 68 landmarks, 0-based), ``heic``, ``avif`` (bytes) and
    ``heic_path``, ``avif_path``, ``pts_path``."""
    import io

    import pillow_heif
    from PIL import Image

    from engine.io import load_image, read_pts, write_pts

    dev = shared / "data" / "benchmark" / "dev"
    upright = load_image(dev / "face_00_frontal.jpg")[:, 56:456].copy()
    pts = read_pts(dev / "face_00_frontal.pts") - [56.0, 0.0]
    stored = Image.fromarray(np.ascontiguousarray(np.rot90(upright, k=1)))
    exif = Image.Exif()
    exif[0x0112] = 6
    exif.get_ifd(0x8769)[0xA405] = PHONE_FOCAL_35
    heic, avif = io.BytesIO(), io.BytesIO()
    pillow_heif.from_pillow(stored).save(heic, quality=90, exif=exif.tobytes())
    stored.save(avif, "AVIF", quality=90, exif=exif.tobytes())
    folder = tmp_path_factory.mktemp("phone")
    out = {"upright": upright, "pts": pts, "heic": heic.getvalue(), "avif": avif.getvalue(),
           "heic_path": folder / "IMG_0001.HEIC", "avif_path": folder / "photo.avif", "pts_path": folder / "photo.pts"}
    out["heic_path"].write_bytes(out["heic"])
    out["avif_path"].write_bytes(out["avif"])
    write_pts(out["pts_path"], pts)
    return out

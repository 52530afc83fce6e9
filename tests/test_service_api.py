"""The API's answers to good and bad requests (real Redis on 127.0.0.1:6379, own queue and key prefix).

No worker listens on this module's queue, so submitted jobs stay ``queued``: these tests are
about the HTTP layer (input checks, problem+json errors, status documents, cancel of a queued job).
"""

from __future__ import annotations

import json
import struct
import zlib

import numpy as np
import pytest
import redis
from fastapi.testclient import TestClient

from engine.model import synthetic_model
from service.app import create_app
from service.settings import Settings
from service.testing import cleanup_queue, unique_name

PROBLEM = "application/problem+json"


@pytest.fixture(scope="module")
def settings(tmp_path_factory):
    folder = tmp_path_factory.mktemp("models")
    synthetic_model().save(folder / "default.npz")
    synthetic_model(n_shape=5, n_colour=5, resolution=24).save(folder / "small.npz")
    (folder / "broken.npz").write_bytes(b"not a zip")
    name = unique_name("api")
    s = Settings(redis_url="redis://127.0.0.1:6379/0", model_dir=folder, queue_name=name, key_prefix=name)
    yield s
    cleanup_queue(redis.Redis.from_url(s.redis_url), name, name)


@pytest.fixture(scope="module")
def client(settings):
    with TestClient(create_app(settings), raise_server_exceptions=False) as c:
        yield c


@pytest.fixture(scope="module")
def photo(shared):
    dev = shared / "data" / "benchmark" / "dev"
    return (dev / "face_00_frontal.jpg").read_bytes(), (dev / "face_00_frontal.pts").read_text()


def post(client, image, landmarks=None, **fields):
    files = {"image": ("face.jpg", image, "image/jpeg")}
    if isinstance(landmarks, bytes):
        files["landmarks"] = ("face.pts", landmarks, "text/plain")
    elif landmarks is not None:
        fields["landmarks"] = landmarks
    return client.post("/v1/fits", files=files, data={k: str(v) for k, v in fields.items()})


def assert_problem(r, status, slug, *words):
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == PROBLEM
    body = r.json()
    assert body["type"] == f"urn:facefit:problem:{slug}", body
    assert body["status"] == status and body["title"] and body["instance"].startswith("/")
    for word in words:
        assert word.lower() in body["detail"].lower(), body["detail"]
    return body


def png_header(width, height) -> bytes:
    """A PNG signature and a valid IHDR declaring ``width`` × ``height`` (no pixel data)."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    chunk = struct.pack(">I", len(ihdr)) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    return b"\x89PNG\r\n\x1a\n" + chunk


def json_landmarks(pts_text: str) -> list[list[float]]:
    from engine.io import read_pts

    return read_pts(pts_text.encode()).tolist()


# ------------------------------------------------------------------------- good requests
def test_submit_with_pts_file_then_status_then_cancel_queued(client, photo):
    r = post(client, photo[0], photo[1].encode(), method="sgd", iterations=50, seed=1)
    assert r.status_code == 202, r.text
    job_id = r.json()["id"]
    assert r.headers["location"] == f"/v1/fits/{job_id}"
    doc = client.get(f"/v1/fits/{job_id}").json()
    assert doc["status"] == "queued" and doc["method"] == "sgd" and doc["model"] == "default"
    assert doc["options"] == {"iterations": 50, "seed": 1} and doc["attempts"] == 0
    assert doc["timings"]["submitted_at"] and doc["timings"]["started_at"] is None
    assert_problem(client.get(f"/v1/fits/{job_id}/report.json"), 409, "not-finished", "queued")
    assert doc["links"] == {"self": f"/v1/fits/{job_id}", "erase": f"/v1/fits/{job_id}",
                            "cancel": f"/v1/fits/{job_id}/cancel"}
    r = client.post(f"/v1/fits/{job_id}/cancel")
    assert r.status_code == 200 and r.json()["status"] == "cancelled"
    assert client.get(f"/v1/fits/{job_id}").json()["status"] == "cancelled"
    assert_problem(client.post(f"/v1/fits/{job_id}/cancel"), 409, "not-cancellable", "cancelled")
    assert_problem(client.get(f"/v1/fits/{job_id}/mesh.glb"), 409, "no-result")


def test_submit_with_json_landmarks_and_named_model(client, photo):
    r = post(client, photo[0], json.dumps(json_landmarks(photo[1])), model="small", population=8, generations=2)
    assert r.status_code == 202, r.text
    doc = client.get(r.headers["location"]).json()
    assert doc["model"] == "small" and doc["options"] == {"population": 8, "generations": 2}


def test_photos_of_one_moment_ask_for_one_expression(client, photo):
    """``same_moment`` (a stereo pair, a camera rig) reaches the engine as its option ``same_moment``; a bad
    value is a 422 that names the field."""
    r = post(client, photo[0], photo[1].encode(), same_moment="true", generations=2)
    assert r.status_code == 202, r.text
    doc = client.get(r.headers["location"]).json()
    assert doc["options"] == {"generations": 2, "same_moment": True}
    bad = post(client, photo[0], photo[1].encode(), same_moment="sometimes")
    assert bad.status_code == 422 and "same_moment" in bad.text


def test_keep_all_photos_turns_the_identity_check_off(client, photo, settings):
    """``keep_all_photos`` (several photos: none left out as somebody else's) reaches the engine as its
    option ``identity_check`` off, in the status and in the request the worker reads; a bad value is a
    422 that names the field."""
    from service import jobs

    files = [("image", ("a.jpg", photo[0], "image/jpeg")), ("image", ("b.jpg", photo[0], "image/jpeg"))]
    r = client.post("/v1/fits", files=files, data={"keep_all_photos": "true", "generations": "2"})
    assert r.status_code == 202, r.text
    doc = client.get(r.headers["location"]).json()
    assert doc["options"] == {"generations": 2, "identity_check": False} and doc["photos"] == 2
    job = jobs.fetch(settings, redis.Redis.from_url(settings.redis_url), r.json()["id"])
    assert job.meta["request"]["options"] == {"generations": 2, "identity_check": False}
    default = client.post("/v1/fits", files=files, data={"generations": "2"})
    assert client.get(default.headers["location"]).json()["options"] == {"generations": 2}    # the check on
    bad = client.post("/v1/fits", files=files, data={"keep_all_photos": "sometimes"})
    assert bad.status_code == 422 and "keep_all_photos" in bad.text


def test_landmark_modes(client, photo, settings):
    from service import jobs

    conn = redis.Redis.from_url(settings.redis_url)
    for given, stored in ((None, "detect"), ("detect", "detect"), ("none", None)):
        r = post(client, photo[0], given)
        assert r.status_code == 202, r.text
        job = jobs.fetch(settings, conn, r.json()["id"])
        assert job.meta["request"]["landmarks"] == stored
    r = post(client, photo[0], photo[1].encode())
    stored = jobs.fetch(settings, conn, r.json()["id"]).meta["request"]["landmarks"]
    assert np.allclose(stored, json_landmarks(photo[1]))  # .pts is 1-based, stored 0-based


def test_models_health_ready(client):
    models = client.get("/v1/models").json()
    assert models["default"] == "default"
    by_name = {m["name"]: m for m in models["models"]}
    assert set(by_name) == {"default", "small"}  # the broken file is not offered
    assert by_name["default"]["vertices"] == 2304 and by_name["small"]["shape_components"] == 5
    assert by_name["default"]["default"] is True and by_name["default"]["licence"]
    assert client.get("/healthz").json() == {"status": "ok"}
    ready = client.get("/readyz").json()
    assert ready["status"] == "ready" and ready["redis"] is True and "default" in ready["models"]


def test_readyz_without_models_is_503(settings, tmp_path):
    empty = Settings(**{**settings.model_dump(), "model_dir": tmp_path})
    with TestClient(create_app(empty)) as c:
        body = assert_problem(c.get("/readyz"), 503, "not-ready", "no loadable model")
        assert body["redis"] is True and body["models"] == []


def test_exif_orientation_is_honoured_for_landmark_bounds(client):
    import io

    from PIL import Image

    # stored 80 wide x 40 high, EXIF orientation 6 (rotate 90° clockwise): the photo is 40 x 80 upright
    buf = io.BytesIO()
    exif = Image.Exif()
    exif[0x0112] = 6
    Image.new("RGB", (80, 40), (120, 90, 60)).save(buf, "JPEG", exif=exif.tobytes())
    upright = [[float(i % 40), float(i)] for i in range(68)]  # y up to 67: inside 40 x 80 only
    assert post(client, buf.getvalue(), json.dumps(upright)).status_code == 202
    sideways = [[float(i), float(i % 40)] for i in range(68)]  # x up to 67: outside the upright photo
    assert_problem(post(client, buf.getvalue(), json.dumps(sideways)), 422, "invalid-landmarks", "40x80")


@pytest.mark.parametrize("kind", ["heic", "avif"])
def test_phone_photo_accepted_upright(client, phone_photos, kind):
    # stored 512 wide x 400 high, turned by the file's irot: the landmarks are checked against 400 x 512
    data = phone_photos[kind]
    r = post(client, data, json.dumps(phone_photos["pts"].tolist()))
    assert r.status_code == 202, r.text
    sideways = [[float(450 + i % 50), float(i)] for i in range(68)]   # x past 400: outside the upright photo
    assert_problem(post(client, data, json.dumps(sideways)), 422, "invalid-landmarks", "400x512")


def test_truncated_and_corrupt_heic(client, phone_photos):
    data = phone_photos["heic"]
    assert_problem(post(client, data[:-100]), 422, "invalid-image", "truncated HEIC", "re-upload")
    coded = bytearray(data)
    start = data.find(b"mdat") + 4
    coded[start:start + 8] = b"\xff" * 8
    assert_problem(post(client, bytes(coded)), 422, "invalid-image", "corrupt HEIC", "decoder failed")


# ------------------------------------------------------------------------- bad requests
def test_zero_bytes(client):
    assert_problem(post(client, b""), 422, "empty-image", "empty", "0 bytes")


def test_text_file_named_jpg(client):
    assert_problem(post(client, b"name,age\nalice,31\n" * 20), 415, "unsupported-image-type", "not a jpeg",
                   "heic")


def test_truncated_jpeg(client, photo):
    assert_problem(post(client, photo[0][: len(photo[0]) // 2]), 422, "invalid-image", "truncated")


def test_50000_by_50000_png_header(client):
    body = assert_problem(post(client, png_header(50_000, 50_000)), 422, "image-too-many-pixels",
                          "50000x50000", "megapixels", "downscale")
    assert body["max_pixels"] == 40_000_000


def test_16_mb_of_data(client):
    data = np.random.default_rng(0).integers(0, 256, 16 * 1000 * 1000, dtype=np.uint8).tobytes()
    body = assert_problem(post(client, b"\xff\xd8\xff" + data), 413, "upload-too-large", "15 MB")
    assert body["max_bytes"] == 15 * 1024 * 1024


def test_declared_content_length_over_limit_is_refused_before_reading(client):
    r = client.post("/v1/fits", content=b"x" * 100,
                    headers={"content-type": "multipart/form-data; boundary=x", "content-length": str(10**9)})
    assert_problem(r, 413, "upload-too-large")


def test_wrong_method(client, photo):
    assert_problem(post(client, photo[0], method="newton"), 422, "invalid-request", "method", "'ga' or 'sgd'")


def test_67_landmarks(client, photo):
    pts = json_landmarks(photo[1])[:67]
    assert_problem(post(client, photo[0], json.dumps(pts)), 422, "invalid-landmarks", "68", "got 67")
    pts_file = "version: 1\nn_points: 67\n{\n" + "\n".join(f"{x + 1} {y + 1}" for x, y in pts) + "\n}\n"
    assert_problem(post(client, photo[0], pts_file.encode()), 422, "invalid-landmarks", "68", "67")


def test_nan_landmarks(client, photo):
    pts = json_landmarks(photo[1])
    text = json.dumps(pts).replace(str(pts[5][0]), "NaN", 1)
    assert_problem(post(client, photo[0], text), 422, "invalid-landmarks", "nan", "6")


def test_landmarks_outside_the_image(client, photo):
    pts = json_landmarks(photo[1])
    pts[0] = [900.0, 10.0]
    assert_problem(post(client, photo[0], json.dumps(pts)), 422, "invalid-landmarks", "outside", "512x512")


def test_unreadable_landmarks(client, photo):
    assert_problem(post(client, photo[0], "[[1, 2], oops"), 422, "invalid-landmarks", "json", "do not parse")
    assert_problem(post(client, photo[0], b"68 points, trust me"), 422, "invalid-landmarks", ".pts")


def test_unknown_model(client, photo):
    body = assert_problem(post(client, photo[0], model="nosuchmodel"), 422, "unknown-model", "nosuchmodel",
                          "available: default, small")
    assert body["available"] == ["default", "small"]


def test_option_bounds_and_method_mismatch(client, photo):
    assert_problem(post(client, photo[0], population=1), 422, "invalid-request", "population")
    assert_problem(post(client, photo[0], generations=10**6), 422, "invalid-request", "generations", "5000")
    assert_problem(post(client, photo[0], time_limit=-1), 422, "invalid-request", "time_limit")
    assert_problem(post(client, photo[0], method="sgd", generations=5), 422, "invalid-request", "method=ga")
    assert_problem(post(client, photo[0], colour="blue"), 422, "invalid-request", "unknown field")


def test_missing_image_and_not_multipart(client, photo):
    r = client.post("/v1/fits", data={"method": "ga"}, files={"landmarks": ("a.pts", b"x")})
    assert_problem(r, 422, "missing-image", "image")
    assert_problem(client.post("/v1/fits", json={"image": "x"}), 415, "not-multipart", "multipart/form-data")


def test_unknown_job_id(client):
    assert_problem(client.get("/v1/fits/0123456789abcdef0123456789abcdef"), 404, "unknown-job", "no fit job")
    assert_problem(client.get("/v1/fits/0123456789abcdef/mesh.glb"), 404, "unknown-job")
    assert_problem(client.delete("/v1/fits/nope"), 404, "unknown-job")
    assert_problem(client.post("/v1/fits/nope/cancel"), 404, "unknown-job")
    assert_problem(client.get("/v1/fits/../../etc/passwd"), 404, "not-found")


def test_someone_elses_job_is_not_visible(client, settings):
    from rq import Queue

    other = Queue(unique_name("other"), connection=redis.Redis.from_url(settings.redis_url))
    job = other.enqueue_call("builtins.print", args=("x",), ttl=60)
    try:
        assert_problem(client.get(f"/v1/fits/{job.id}"), 404, "unknown-job")
    finally:
        job.delete()
        other.delete(delete_jobs=True)
        cleanup_queue(other.connection, other.name)

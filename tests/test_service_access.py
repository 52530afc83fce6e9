"""API keys, erasing, ``GET /v1/info``, and the defects the service refactor fixed (real Redis, no worker).

No worker listens on these queues, so submitted fits stay ``queued``.
"""

from __future__ import annotations

import ast
import json
import logging
from pathlib import Path

import numpy as np
import pytest
import redis
from fastapi.testclient import TestClient

from engine.model import synthetic_model
from service.app import create_app
from service.settings import Settings
from service.testing import cleanup_queue, unique_name

PROBLEM = "application/problem+json"
KEY_A, KEY_B, KEY_C = "key-alpha-0123456789", "key-bravo-9876543210", "key-charlie-from-file"


@pytest.fixture(scope="module")
def photo(shared):
    dev = shared / "data" / "benchmark" / "dev"
    return (dev / "face_00_frontal.jpg").read_bytes(), (dev / "face_00_frontal.pts").read_bytes()


def _settings(small_model_dir, **kw) -> Settings:
    name = unique_name("access")
    return Settings(redis_url="redis://127.0.0.1:6379/0", model_dir=small_model_dir, queue_name=name, key_prefix=name, **kw)


@pytest.fixture()
def make_client(small_model_dir):
    made = []

    def make(**kw):
        s = _settings(small_model_dir, **kw)
        c = TestClient(create_app(s), raise_server_exceptions=False)
        made.append((c, s))
        return c, s

    yield make
    for c, s in made:
        c.close()
        cleanup_queue(redis.Redis.from_url(s.redis_url), s.queue_name, s.key_prefix)


def post(client, photo, key=None, headers=None, **fields):
    headers = {"Authorization": f"Bearer {key}"} if key else (headers or {})
    return client.post("/v1/fits", files={"image": ("face.jpg", photo[0], "image/jpeg"),
                                          "landmarks": ("face.pts", photo[1], "text/plain")},
                       data={k: str(v) for k, v in fields.items()}, headers=headers)


def bearer(key):
    return {"Authorization": f"Bearer {key}"}


def assert_problem(r, status, slug, *words):
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == PROBLEM
    body = r.json()
    assert body["type"] == f"urn:facefit:problem:{slug}", body
    for word in words:
        assert word.lower() in body["detail"].lower(), body["detail"]
    return body


# ------------------------------------------------------------------------- API keys
def test_without_keys_the_api_is_open(make_client, photo):
    c, _ = make_client()
    r = post(c, photo)
    assert r.status_code == 202, r.text
    assert c.get(r.headers["location"], headers=bearer("anything")).status_code == 200  # header ignored
    assert c.get("/v1/info").json()["auth"] == "none"


def test_keys_401_404_429(make_client, photo, tmp_path, caplog):
    keyfile = tmp_path / "keys.txt"
    keyfile.write_text(f"# the operator's keys\n{KEY_C}  # a comment\n\n")
    c, s = make_client(api_keys=f"{KEY_A}, {KEY_B}", api_keys_file=keyfile, max_active_fits_per_key=2)
    caplog.set_level(logging.DEBUG)
    # 401 without a key, with a wrong key, with another scheme; the page and health stay open
    for headers in ({}, bearer("wrong"), {"Authorization": f"Basic {KEY_A}"}):
        for method, url in (("GET", "/v1/models"), ("GET", "/v1/info"), ("GET", "/v1/fits/abc"),
                            ("DELETE", "/v1/fits/abc")):
            r = c.request(method, url, headers=headers)
            assert_problem(r, 401, "unauthorized", "api key")
            assert r.headers["www-authenticate"].startswith("Bearer")
        assert_problem(post(c, photo, headers=headers), 401, "unauthorized")
    assert c.get("/healthz").status_code == 200 and c.get("/readyz").status_code == 200
    assert c.get("/", follow_redirects=False).status_code in (200, 503)  # served (503 only without assets)
    # each key sees its own fits only
    a = post(c, photo, key=KEY_A)
    assert a.status_code == 202, a.text
    url = a.headers["location"]
    assert c.get(url, headers=bearer(KEY_A)).status_code == 200
    for other in (KEY_B, KEY_C):
        assert_problem(c.get(url, headers=bearer(other)), 404, "unknown-job")
        assert_problem(c.get(f"{url}/mesh.glb", headers=bearer(other)), 404, "unknown-job")
        assert_problem(c.post(f"{url}/cancel", headers=bearer(other)), 404, "unknown-job")
        assert_problem(c.delete(url, headers=bearer(other)), 404, "unknown-job")
    assert c.get(url, headers=bearer(KEY_A)).json()["status"] == "queued"  # the others' DELETE did nothing
    # the file's key works; 2 queued + running fits per key, then 429 with Retry-After
    assert post(c, photo, key=KEY_C).status_code == 202
    assert post(c, photo, key=KEY_A).status_code == 202
    r = post(c, photo, key=KEY_A)
    assert_problem(r, 429, "too-many-fits", "2 fits queued or running")
    assert int(r.headers["retry-after"]) > 0
    assert post(c, photo, key=KEY_B).status_code == 202  # another key is not limited by A's fits
    # a fit that ends (here: cancelled) frees its slot
    assert c.post(f"{url}/cancel", headers=bearer(KEY_A)).json()["status"] == "cancelled"
    assert post(c, photo, key=KEY_A).status_code == 202
    # erasing frees a slot too
    third = post(c, photo, key=KEY_A)
    assert third.status_code == 429
    queued = [i for i in _ids(c, s) if c.get(f"/v1/fits/{i}", headers=bearer(KEY_A)).status_code == 200
              and c.get(f"/v1/fits/{i}", headers=bearer(KEY_A)).json()["status"] == "queued"]
    assert c.delete(f"/v1/fits/{queued[0]}", headers=bearer(KEY_A)).status_code == 204
    assert post(c, photo, key=KEY_A).status_code == 202
    # no key is ever logged, stored in Redis or echoed
    conn = redis.Redis.from_url(s.redis_url)
    dump = b"".join(conn.hget(k, "meta") or b"" for k in conn.scan_iter("rq:job:*")
                    if conn.hget(k, "origin") == s.queue_name.encode())
    dump += b"".join(conn.dump(k) or b"" for k in conn.scan_iter(f"{s.key_prefix}:*") if b":result:" not in k)
    for key in (KEY_A, KEY_B, KEY_C):
        assert key not in caplog.text
        assert key.encode() not in dump
    assert KEY_A not in repr(s) and KEY_A not in str(s.model_dump())


def _ids(client, settings) -> list[str]:
    from rq import Queue

    return Queue(settings.queue_name, connection=redis.Redis.from_url(settings.redis_url)).job_ids


def test_unreadable_key_file_is_a_clear_start_up_error(small_model_dir, tmp_path):
    with pytest.raises(ValueError, match="FACEFIT_API_KEYS_FILE cannot be read"):
        create_app(_settings(small_model_dir, api_keys_file=tmp_path / "missing.txt"))


def test_openapi_declares_the_bearer_scheme(make_client):
    c, _ = make_client()
    doc = c.get("/openapi.json").json()
    assert doc["components"]["securitySchemes"]["apiKey"] == {
        "type": "http", "scheme": "bearer", "description": doc["components"]["securitySchemes"]["apiKey"]["description"]}
    for path in ("/v1/fits", "/v1/fits/{job_id}", "/v1/models", "/v1/info"):
        for op in doc["paths"][path].values():
            assert {"apiKey": []} in op["security"], (path, op.get("summary"))
            assert "401" in op["responses"]
    assert "security" not in doc["paths"]["/healthz"]["get"]


# ------------------------------------------------------------------------- erase and info
def test_erase_a_queued_fit(make_client, photo):
    c, s = make_client()
    r = post(c, photo)
    job_id = r.json()["id"]
    conn = redis.Redis.from_url(s.redis_url)
    assert conn.hexists(f"{s.key_prefix}:result:{job_id}", "input.image")
    assert c.delete(f"/v1/fits/{job_id}").status_code == 204
    for method, suffix in (("GET", ""), ("GET", "/mesh.glb"), ("POST", "/cancel"), ("DELETE", "")):
        assert_problem(c.request(method, f"/v1/fits/{job_id}{suffix}"), 404, "unknown-job")
    assert not conn.exists(f"rq:job:{job_id}") and not conn.exists(f"{s.key_prefix}:result:{job_id}")
    assert job_id not in _ids(c, s)


def test_info_states_version_limits_and_retention(make_client):
    c, s = make_client(result_ttl=3600, max_upload_bytes=2 * 1024 * 1024)
    info = c.get("/v1/info").json()
    assert info["version"] and info["version"] != "unknown" and info["api_version"] == c.app.version
    assert info["limits"]["max_upload_bytes"] == 2 * 1024 * 1024 and info["limits"]["max_images_per_fit"] == s.max_photos
    assert info["limits"]["max_active_fits_per_key"] is None  # no keys
    assert info["retention"]["result_seconds"] == 3600 and "ends" in info["retention"]["upload"]
    assert info["methods"] == ["ga", "sgd"]
    assert info["landmark_detector"]["name"] == "dlib" and "commercial" in info["landmark_detector"]["licence"]


def test_more_images_than_the_limit_are_refused_with_a_problem(make_client, photo):
    c, _ = make_client(max_photos=2)
    r = c.post("/v1/fits", files=[("image", (f"{k}.jpg", photo[0], "image/jpeg")) for k in "abc"])
    assert_problem(r, 422, "too-many-photos", "1 to 2 photos")


# ------------------------------------------------------------------------- defects the refactor fixed
def test_landmark_messages_are_the_engines_and_1_based(make_client, photo):
    """The API used to parse landmarks itself, numbering points 0-based in one message, 1-based in another."""
    from engine.io import read_pts
    from engine.landmarks import parse_landmarks

    c, _ = make_client()
    pts = read_pts(photo[1]).tolist()
    for bad in ([float("nan"), 1.0], [900.0, 10.0]):
        points = [list(p) for p in pts]
        points[5] = bad
        text = json.dumps(points)
        with pytest.raises(ValueError) as engine_error:
            parse_landmarks(text, (512, 512))
        detail = assert_problem(post(c, (photo[0], text.encode())), 422, "invalid-landmarks")["detail"]
        assert detail == str(engine_error.value)
        assert "landmark 6 (1-based)" in detail  # point 6 as in the .pts file, whatever the check


def test_model_catalogue_uses_the_model_schema(tmp_path):
    """The API's model list used its own copy of the schema and listed files the engine refuses to load."""
    from engine.model import ModelFormatError, load_model
    from service.models import ModelCatalogue

    model = synthetic_model(n_shape=3, n_colour=3, resolution=16)
    model.save(tmp_path / "good.npz")
    arrays = dict(np.load(tmp_path / "good.npz"))
    from engine.model._format import SCHEMA_VERSION
    np.savez(tmp_path / "newer.npz", **{**arrays, "schema_version": np.array(SCHEMA_VERSION + 1, np.int64)})
    np.savez(tmp_path / "mismatch.npz", **{**arrays, "shape_std": arrays["shape_std"][:2]})
    np.savez(tmp_path / "nocolour.npz", **{k: v for k, v in arrays.items() if k != "colour_mean"})
    catalogue = ModelCatalogue(tmp_path)
    assert set(catalogue.entries()) == {"good"}
    errors = catalogue.errors()
    assert set(errors) == {"newer", "mismatch", "nocolour"}
    for name in errors:
        with pytest.raises(ModelFormatError):
            load_model(tmp_path / f"{name}.npz")
    good = catalogue.get("good")
    assert (good.vertices, good.triangles, good.shape_components) == (model.n_vertices, model.n_triangles, 3)


@pytest.mark.parametrize("store", ["redis", "filesystem"])
def test_submit_is_atomic_for_every_store(make_client, photo, store, tmp_path):
    """The handler branched on the store's class; now each store makes 'photo + job' atomic its own way."""
    c, s = make_client(result_store=store, result_dir=tmp_path / "results", max_queued_jobs=1)
    job_id = post(c, photo).json()["id"]
    assert c.app.state.store.get(job_id, "input.image") == photo[0]
    app_store = c.app.state.store
    calls = []

    def failing_enqueue(pipeline):
        calls.append(pipeline)
        raise RuntimeError("enqueue failed")

    with pytest.raises(RuntimeError):
        app_store.put_with("abc123", "input.image", b"photo", 60, failing_enqueue)
    assert calls and app_store.get("abc123", "input.image") is None  # nothing left behind
    assert_problem(post(c, photo), 503, "queue-full")  # max_queued_jobs=1: the limit still applies


def test_routes_reach_redis_and_rq_only_through_the_job_queue():
    """The handlers used to call RQ, the store and Redis directly (and branch on the store's class)."""
    root = Path(__file__).resolve().parent.parent / "service" / "routes"
    for path in root.glob("*.py"):
        tree = ast.parse(path.read_text())
        imported = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        imported |= {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module
                     and n.level == 0}
        assert not imported & {"redis", "rq"}, (path.name, imported & {"redis", "rq"})
        assert "RedisResultStore" not in path.read_text() and "FilesystemResultStore" not in path.read_text()

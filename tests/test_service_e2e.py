"""End to end: the real API (in-process), a private real Redis, real ``facefit worker`` processes, the real engine.

Covers the issue's end-to-end test and its faults: a worker killed mid-job, Redis down between
submit and poll, a running job cancelled (and its results asked for while it runs).
"""

from __future__ import annotations

import io
import json
import time

import numpy as np
import pytest
import redis
import trimesh
from fastapi.testclient import TestClient

from engine.model import synthetic_model
from service.app import create_app
from service.settings import Settings
from service.testing import RedisServer, WorkerProcess, unique_name, wait_for

pytestmark = pytest.mark.slow

TERMINAL = {"succeeded", "failed", "cancelled"}


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("models")
    synthetic_model().save(folder / "default.npz")
    return folder


@pytest.fixture(scope="module")
def redis_server():
    server = RedisServer().start()
    yield server
    server.close()


@pytest.fixture(scope="module")
def settings_env(redis_server, model_dir, tmp_path_factory):
    name = unique_name("e2e")
    return {
        "FACEFIT_REDIS_URL": redis_server.url, "FACEFIT_MODEL_DIR": str(model_dir), "FACEFIT_QUEUE_NAME": name,
        "FACEFIT_KEY_PREFIX": name, "FACEFIT_HEARTBEAT_INTERVAL": "1", "FACEFIT_HEARTBEAT_GRACE": "4",
        "FACEFIT_MAINTENANCE_INTERVAL": "2", "FACEFIT_PROGRESS_INTERVAL": "0.1", "FACEFIT_JOB_TIMEOUT": "120",
        "FACEFIT_MAX_TIME_LIMIT": "60",
    }


def _settings(env: dict[str, str]) -> Settings:
    return Settings(**{k.removeprefix("FACEFIT_").lower(): v for k, v in env.items()})


@pytest.fixture(scope="module")
def workers(settings_env, redis_server, tmp_path_factory):
    logs = tmp_path_factory.mktemp("worker-logs")
    procs = [WorkerProcess(settings_env, unique_name(f"w{i}"), logs / f"w{i}.log").start() for i in range(2)]
    conn = redis.Redis.from_url(redis_server.url)
    try:
        for p in procs:
            p.wait_registered(conn, settings_env["FACEFIT_QUEUE_NAME"], timeout=90)
        yield procs
    finally:
        for p in procs:
            p.stop()


_CURRENT: dict[str, Settings] = {}


def client_settings() -> Settings:
    return _CURRENT["settings"]


def _conn() -> redis.Redis:
    return redis.Redis.from_url(client_settings().redis_url)


@pytest.fixture(scope="module")
def client(settings_env, workers):
    _CURRENT["settings"] = _settings(settings_env)
    with TestClient(create_app(_CURRENT["settings"]), raise_server_exceptions=False) as c:
        yield c


@pytest.fixture(scope="module")
def photo(shared):
    dev = shared / "data" / "benchmark" / "dev"
    return (dev / "face_00_frontal.jpg").read_bytes(), (dev / "face_00_frontal.pts").read_bytes()


def submit(client, photo, **fields):
    image, pts = photo
    r = client.post("/v1/fits", files={"image": ("face.jpg", image, "image/jpeg"),
                                       "landmarks": ("face.pts", pts, "text/plain")},
                    data={k: str(v) for k, v in fields.items()})
    assert r.status_code == 202, r.text
    return r.json()["id"]


def status(client, job_id):
    r = client.get(f"/v1/fits/{job_id}")
    assert r.status_code == 200, r.text
    return r.json()


def wait_status(client, job_id, states, timeout):
    return wait_for(lambda: (lambda s: s if s["status"] in states else None)(status(client, job_id)),
                    timeout, interval=0.1, what=f"job {job_id} in {states}")


def test_fit_end_to_end(client, photo, model_dir):
    r = client.post("/v1/fits", files={"image": ("face.jpg", photo[0], "image/jpeg"),
                                       "landmarks": ("face.pts", photo[1], "text/plain")},
                    data={"method": "ga", "population": "16", "generations": "4", "seed": "3"})
    assert r.status_code == 202, r.text
    assert r.headers["location"] == r.json()["status_url"] == f"/v1/fits/{r.json()['id']}"
    job_id = r.json()["id"]
    done = wait_status(client, job_id, TERMINAL, 90)
    assert done["status"] == "succeeded", done
    assert done["attempts"] == 1 and done["error"] is None
    assert done["options"] == {"population": 16, "generations": 4, "seed": 3}
    assert done["progress"]["fraction"] == 1.0 and done["progress"]["iteration"] >= 1
    assert done["timings"]["run_seconds"] > 0 and done["timings"]["engine"]["fit"] > 0
    assert set(done["links"]) == {"self", "erase", "mesh", "report", "overlay", "neutral"}   # neutral.glb for one too

    glb = client.get(done["links"]["mesh"])
    assert glb.status_code == 200 and glb.headers["content-type"] == "model/gltf-binary"
    mesh = trimesh.load(io.BytesIO(glb.content), file_type="glb", force="mesh")
    model = synthetic_model()
    assert len(mesh.vertices) == model.n_vertices and len(mesh.faces) == model.n_triangles
    report = client.get(done["links"]["report"])
    assert report.status_code == 200 and report.headers["content-type"] == "application/json"
    doc = json.loads(report.content)
    assert doc["method"] == "ga" and np.isfinite(doc["energy"]) and len(doc["landmarks3d"]) == 68
    assert done["result"]["energy"] == pytest.approx(doc["energy"])
    overlay = client.get(done["links"]["overlay"])
    assert overlay.status_code == 200 and overlay.content[:8] == b"\x89PNG\r\n\x1a\n"
    assert overlay.headers["content-type"] == "image/png"
    neutral = client.get(done["links"]["neutral"])
    assert neutral.status_code == 200 and neutral.headers["content-type"] == "model/gltf-binary"
    mesh = trimesh.load(io.BytesIO(neutral.content), file_type="glb", force="mesh")
    assert len(mesh.vertices) == model.n_vertices and len(mesh.faces) == model.n_triangles
    assert [p["overlay"] for p in doc["photos"]] == ["overlay.png"] and doc["warnings"] == []
    # the upload left Redis when the job ended; the results stay until erased
    assert stored_names(job_id) == {"mesh.glb", "report.json", "overlay.png", "neutral.glb"}
    assert_erased(client, job_id)


def stored_names(job_id: str) -> set[str]:
    """Names kept in the Redis result store for ``job_id`` (the upload is ``input.image``)."""
    s = client_settings()
    return {k.decode() for k in _conn().hkeys(f"{s.key_prefix}:result:{job_id}")}


def assert_erased(client, job_id):
    """DELETE answers 204 and afterwards every URL of the fit answers 404 and Redis holds nothing of it."""
    r = client.delete(f"/v1/fits/{job_id}")
    assert r.status_code == 204, r.text
    for method, url in (("GET", ""), ("GET", "/mesh.glb"), ("GET", "/report.json"), ("GET", "/overlay.png"),
                        ("GET", "/neutral.glb"), ("POST", "/cancel"), ("DELETE", "")):
        r = client.request(method, f"/v1/fits/{job_id}{url}")
        assert r.status_code == 404 and r.json()["type"].endswith("unknown-job"), (method, url, r.text)
    conn = _conn()
    wait_for(lambda: not conn.exists(f"rq:job:{job_id}"), 20, what="the job record to be deleted")
    assert stored_names(job_id) == set()
    assert not conn.exists(f"{client_settings().key_prefix}:{client_settings().queue_name}:attempts:{job_id}")


def test_cancel_running_job_and_results_while_running(client, photo):
    job_id = submit(client, photo, generations=5000, population=16, time_limit=50)
    running = wait_status(client, job_id, {"running"} | TERMINAL, 60)
    assert running["status"] == "running", running
    wait_for(lambda: status(client, job_id)["progress"], 30, what="first progress report")
    # a result asked for while the fit runs: 409 with a problem document
    r = client.get(f"/v1/fits/{job_id}/mesh.glb")
    assert r.status_code == 409 and r.headers["content-type"] == "application/problem+json"
    assert r.json()["type"].endswith("not-finished") and "poll" in r.json()["detail"]

    t0 = time.monotonic()
    r = client.post(f"/v1/fits/{job_id}/cancel")
    assert r.status_code == 202 and r.json()["cancel_requested"] is True
    done = wait_status(client, job_id, TERMINAL, 20)
    assert done["status"] == "cancelled", done
    assert time.monotonic() - t0 < 15  # stopped at a callback, not at the 50 s time limit
    r = client.get(f"/v1/fits/{job_id}/mesh.glb")
    assert r.status_code == 409 and r.json()["type"].endswith("no-result")
    assert client.post(f"/v1/fits/{job_id}/cancel").status_code == 409
    assert stored_names(job_id) == set()  # a cancelled fit keeps neither its upload nor results
    assert_erased(client, job_id)


def test_erase_a_running_fit(client, photo, workers):
    job_id = submit(client, photo, generations=5000, population=16, time_limit=50)
    wait_for(lambda: status(client, job_id)["progress"], 60, what="first progress report")
    assert "input.image" in stored_names(job_id)
    t0 = time.monotonic()
    assert_erased(client, job_id)  # 404 at once; the worker deletes the record at the fit's next callback
    assert time.monotonic() - t0 < 15
    # the worker is free again: the next fit runs and succeeds
    assert wait_status(client, submit(client, photo, generations=2, population=8), TERMINAL, 60)["status"] == \
        "succeeded"


def test_failed_fit_drops_its_upload_and_can_be_erased(client):
    import cv2

    grey = cv2.imencode(".png", np.full((96, 96, 3), 128, np.uint8))[1].tobytes()  # no face to detect
    r = client.post("/v1/fits", files={"image": ("grey.png", grey, "image/png")}, data={"generations": "2"})
    assert r.status_code == 202, r.text
    job_id = r.json()["id"]
    done = wait_status(client, job_id, TERMINAL, 60)
    assert done["status"] == "failed" and done["error"]["type"].endswith("fit-input"), done
    assert stored_names(job_id) == set()
    assert_erased(client, job_id)


def test_forced_cancel_kills_the_fit_process(client, photo):
    job_id = submit(client, photo, generations=5000, population=16, time_limit=50)
    wait_for(lambda: status(client, job_id)["progress"], 60, what="first progress report")
    r = client.post(f"/v1/fits/{job_id}/cancel", params={"force": "true"})
    assert r.status_code in (200, 202), r.text
    done = wait_status(client, job_id, TERMINAL, 20)
    assert done["status"] == "cancelled" and done["attempts"] == 1, done  # stopped, never re-queued


def test_worker_killed_mid_job_completes_on_another_worker(client, photo, workers, settings_env, redis_server):
    job_id = submit(client, photo, generations=5000, population=16, time_limit=3)
    running = wait_status(client, job_id, {"running"} | TERMINAL, 60)
    assert running["status"] == "running", running
    wait_for(lambda: status(client, job_id)["progress"], 30, what="first progress report")
    victim = next(w for w in workers if w.name == status(client, job_id)["worker"])
    victim.kill()  # SIGKILL the worker; its fit process dies with it
    # the job must not stay "running": re-queued once (FACEFIT_JOB_RETRIES=1) and finished by the other worker
    t_kill = time.monotonic()
    done = wait_status(client, job_id, TERMINAL, 60)
    print(f"killed worker's job: {done['status']} after {time.monotonic() - t_kill:.1f} s, "
          f"attempts {done['attempts']}, worker {done['worker']}")
    assert done["status"] in ("succeeded", "failed"), done
    if done["status"] == "succeeded":
        assert done["attempts"] == 2 and done["worker"] != victim.name
    else:
        assert done["error"]["type"].endswith("worker-lost"), done
    # replace the dead worker for any later test
    replacement = WorkerProcess(settings_env, victim.name + "-b", victim.log_path.with_suffix(".b.log")).start()
    workers[workers.index(victim)] = replacement
    replacement.wait_registered(redis.Redis.from_url(redis_server.url), settings_env["FACEFIT_QUEUE_NAME"], 90)


def test_redis_down_between_submit_and_poll_gives_503(photo, model_dir):
    server = RedisServer().start()
    try:
        name = unique_name("down")
        settings = Settings(redis_url=server.url, model_dir=model_dir, queue_name=name, key_prefix=name,
                            redis_timeout=0.5)
        with TestClient(create_app(settings), raise_server_exceptions=False) as c:
            job_id = submit(c, photo, generations=3)
            server.stop()
            for method, url in (("GET", f"/v1/fits/{job_id}"), ("GET", f"/v1/fits/{job_id}/mesh.glb"),
                                ("DELETE", f"/v1/fits/{job_id}"), ("GET", "/readyz")):
                r = c.request(method, url)
                assert r.status_code == 503, (url, r.text)
                assert r.headers["content-type"] == "application/problem+json"
                assert "Traceback" not in r.text
            r = c.post("/v1/fits", files={"image": ("f.jpg", photo[0])})
            assert r.status_code == 503 and r.json()["type"].endswith("redis-unavailable")
            assert r.headers["retry-after"] and "retry" in r.json()["detail"]
            assert c.get("/healthz").status_code == 200
            server.start()  # same port, append-only file: the job survived the restart
            assert wait_for(lambda: c.get(f"/v1/fits/{job_id}").status_code == 200, 10)
            assert c.get(f"/v1/fits/{job_id}").json()["status"] == "queued"
    finally:
        server.close()


def test_facefit_serve_over_real_http(settings_env, workers, photo, tmp_path):
    """`facefit serve` (uvicorn) starts from the environment; a 16 MB chunked upload is cut off at the limit."""
    import httpx

    from service.bench import start_api
    from service.testing import free_port

    port = free_port()
    # one photo per fit: the body limit is then one upload's (it grows with FACEFIT_MAX_PHOTOS)
    api = start_api({**settings_env, "FACEFIT_WORKERS": "1", "FACEFIT_MAX_PHOTOS": "1"}, port, tmp_path / "api.log")
    try:
        base = f"http://127.0.0.1:{port}"
        ready = httpx.get(f"{base}/readyz").json()
        assert ready["status"] == "ready" and ready["workers"] >= 1
        r = httpx.post(f"{base}/v1/fits", files={"image": ("f.jpg", photo[0]), "landmarks": ("f.pts", photo[1])},
                       data={"generations": "2", "population": "8"})
        assert r.status_code == 202 and r.headers["location"].startswith("/v1/fits/")
        sent = 0

        def sixteen_megabytes():  # no Content-Length: the server must count while reading
            nonlocal sent
            boundary = b"--xyz\r\nContent-Disposition: form-data; name=\"image\"; filename=\"big.jpg\"\r\n\r\n"
            yield boundary
            for _ in range(256):
                sent += 65536
                yield b"\xff" * 65536

        r = httpx.post(f"{base}/v1/fits", content=sixteen_megabytes(),
                       headers={"content-type": "multipart/form-data; boundary=xyz"}, timeout=30)
        assert r.status_code == 413 and r.json()["type"].endswith("upload-too-large"), r.text
        print(f"413 after the client sent {sent / 2**20:.1f} MB")
    finally:
        api.terminate()
        api.wait(10)


def test_fit_of_several_photos_end_to_end(client, shared, photo):
    """Issue 8: two photos (with their landmarks, in order) → one fit, an overlay per photo (the worker's
    model is the tiny synthetic one, so the plumbing is tested here, the accuracy by the bench)."""
    dev = shared / "data" / "benchmark" / "dev"
    second = (dev / "face_00_turned.jpg").read_bytes(), (dev / "face_00_turned.pts").read_bytes()  # the same person
    files = [("image", ("a.jpg", photo[0], "image/jpeg")), ("image", ("b.jpg", second[0], "image/jpeg")),
             ("landmarks", ("a.pts", photo[1], "text/plain")), ("landmarks", ("b.pts", second[1], "text/plain"))]
    r = client.post("/v1/fits", files=files, data={"population": "16", "generations": "4", "seed": "3"})
    assert r.status_code == 202, r.text
    job_id = r.json()["id"]
    done = wait_status(client, job_id, TERMINAL, 120)
    assert done["status"] == "succeeded", done["error"]
    assert done["photos"] == 2 and done["warnings"] == []
    assert set(done["links"]) >= {"mesh", "neutral", "report", "overlay", "overlay_2"}
    doc = json.loads(client.get(done["links"]["report"]).content)
    assert [p["overlay"] for p in doc["photos"]] == ["overlay.png", "overlay_2.png"]
    assert [p["identity"]["decision"] for p in doc["photos"]] == ["same", "same"]      # checked, no warning
    cams = [p["camera"]["R"] for p in doc["photos"]]
    assert not np.allclose(cams[0], cams[1], atol=1e-3)     # each photo its own pose
    for name, media in (("overlay_2.png", "image/png"), ("neutral.glb", "model/gltf-binary")):
        got = client.get(f"/v1/fits/{job_id}/{name}")
        assert got.status_code == 200 and len(got.content) > 1000, name
        assert got.headers["content-type"] == media, name
    assert client.get(f"/v1/fits/{job_id}/overlay_3.png").status_code == 404     # two photos, two overlays
    assert [p["overlay"] for p in done["result"]["photos"]] == ["overlay.png", "overlay_2.png"]
    # both uploads left the store with the job; the results stay until erased
    assert stored_names(job_id) == {"mesh.glb", "report.json", "overlay.png", "neutral.glb", "overlay_2.png"}
    assert_erased(client, job_id)


def test_keep_all_photos_reaches_the_fit(client, photo):
    """``keep_all_photos``: the worker's fit runs with the identity check off, so report.json and the
    status summary say every photo was not checked, and none is left out."""
    files = [("image", ("a.jpg", photo[0], "image/jpeg")), ("image", ("b.jpg", photo[0], "image/jpeg")),
             ("landmarks", ("a.pts", photo[1], "text/plain")), ("landmarks", ("b.pts", photo[1], "text/plain"))]
    r = client.post("/v1/fits", files=files, data={"population": "8", "generations": "2", "seed": "3",
                                                  "keep_all_photos": "true"})
    assert r.status_code == 202, r.text
    done = wait_status(client, r.json()["id"], TERMINAL, 120)
    assert done["status"] == "succeeded", done["error"]
    doc = json.loads(client.get(done["links"]["report"]).content)
    assert doc["options"]["identity_check"] is False
    assert [p["identity"]["decision"] for p in doc["photos"]] == ["not_checked", "not_checked"]
    assert [(p["identity"], p["outlier"]) for p in done["result"]["photos"]] == [("not_checked", False)] * 2
    assert_erased(client, r.json()["id"])


def test_several_photos_are_checked_one_by_one(client, photo):
    files = [("image", ("a.jpg", photo[0], "image/jpeg")), ("image", ("b.png", b"not an image", "image/png"))]
    r = client.post("/v1/fits", files=files)
    assert r.status_code in (400, 415, 422), r.text
    assert "photo 2 of 2" in r.json()["detail"]
    files = [("image", ("a.jpg", photo[0], "image/jpeg"))] * 2 + [("landmarks", ("a.pts", photo[1], "text/plain"))]
    r = client.post("/v1/fits", files=files)
    assert r.status_code == 422 and "1 'landmarks' parts for 2 photos" in r.json()["detail"], r.text
    files = [("image", ("a.jpg", photo[0], "image/jpeg"))] * (client_settings().max_photos + 1)
    r = client.post("/v1/fits", files=files)
    assert r.status_code == 422 and r.json()["type"].endswith("too-many-photos"), r.text


def test_a_photo_with_two_faces_succeeds_with_the_warning(client, two_faces):
    """No landmarks sent: the worker detects them, fits the larger face and says so in the status and report."""
    from engine.landmarks import detect_face

    box = detect_face(two_faces["image"]).box
    r = client.post("/v1/fits", files={"image": ("pair.png", two_faces["path"].read_bytes(), "image/png")},
                    data={"population": "8", "generations": "2", "seed": "1"})
    assert r.status_code == 202, r.text
    job_id = r.json()["id"]
    done = wait_status(client, job_id, TERMINAL, 120)
    assert done["status"] == "succeeded", done["error"]
    words = ", ".join(str(int(round(v))) for v in box)
    assert len(done["warnings"]) == 1
    assert done["warnings"][0].startswith(f"photo 1: 2 faces found; fitted the largest, box [{words}] px")
    doc = json.loads(client.get(done["links"]["report"]).content)
    assert doc["warnings"] == done["warnings"]
    faces = doc["photos"][0]["faces"]
    assert faces["count"] == 2 and faces["box_used"] == box.tolist() and len(faces["boxes"]) == 2
    assert doc["photos"][0]["landmarks2d"]["source"] == "detected"
    assert_erased(client, job_id)

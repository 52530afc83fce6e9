"""Worker failure paths with real ``facefit worker`` processes and a private Redis.

A failure of the fit itself is reported with a reason and never retried; a job whose fit
process or worker dies is re-queued once (``FACEFIT_JOB_RETRIES``) or failed with a reason,
never left ``running``.
"""

from __future__ import annotations

import os
import signal
import time

import pytest
import redis
from fastapi.testclient import TestClient

from engine.model import synthetic_model
from service.app import create_app
from service.settings import Settings
from service.testing import RedisServer, WorkerProcess, child_pids, unique_name, wait_for

pytestmark = pytest.mark.slow
TERMINAL = {"succeeded", "failed", "cancelled"}


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    folder = tmp_path_factory.mktemp("models")
    synthetic_model().save(folder / "default.npz")
    server = RedisServer(persist=False).start()
    name = unique_name("wproc")
    env = {"FACEFIT_REDIS_URL": server.url, "FACEFIT_MODEL_DIR": str(folder), "FACEFIT_QUEUE_NAME": name,
           "FACEFIT_KEY_PREFIX": name, "FACEFIT_HEARTBEAT_INTERVAL": "1", "FACEFIT_HEARTBEAT_GRACE": "4",
           "FACEFIT_MAINTENANCE_INTERVAL": "2", "FACEFIT_PROGRESS_INTERVAL": "0.1"}
    yield env, folder, server
    server.close()


@pytest.fixture(scope="module")
def worker(env, tmp_path_factory):
    environment, _, server = env
    proc = WorkerProcess(environment, unique_name("solo"), tmp_path_factory.mktemp("logs") / "solo.log").start()
    proc.wait_registered(redis.Redis.from_url(server.url), environment["FACEFIT_QUEUE_NAME"], 90)
    holder = {"proc": proc}
    yield holder
    holder["proc"].stop()


def client_for(env, **overrides):
    environment, _, _ = env
    values = {k.removeprefix("FACEFIT_").lower(): v for k, v in environment.items()}
    return TestClient(create_app(Settings(**{**values, **overrides})), raise_server_exceptions=False)


@pytest.fixture(scope="module")
def photo(shared):
    dev = shared / "data" / "benchmark" / "dev"
    return (dev / "face_00_frontal.jpg").read_bytes(), (dev / "face_00_frontal.pts").read_bytes()


def submit(c, photo, **fields):
    r = c.post("/v1/fits", files={"image": ("f.jpg", photo[0]), "landmarks": ("f.pts", photo[1])},
               data={k: str(v) for k, v in fields.items()})
    assert r.status_code == 202, r.text
    return r.json()["id"]


def wait_status(c, job_id, states, timeout):
    def check():
        doc = c.get(f"/v1/fits/{job_id}").json()
        return doc if doc["status"] in states else None

    return wait_for(check, timeout, interval=0.1, what=f"{job_id} in {states}")


def test_fit_failure_is_reported_and_not_retried(env, worker, photo, tmp_path):
    _, worker_folder, _ = env
    # the API's model folder has "doomed", the worker's never had it: the model the API accepted
    # is missing when the worker runs the job, whatever the timing
    api_folder = tmp_path / "api-models"
    api_folder.mkdir()
    synthetic_model().save(api_folder / "default.npz")
    synthetic_model().save(api_folder / "doomed.npz")
    assert not (worker_folder / "doomed.npz").exists()
    with client_for(env, model_dir=str(api_folder)) as c:
        job_id = submit(c, photo, model="doomed", generations=2, population=8)
        done = wait_status(c, job_id, TERMINAL, 60)
        assert done["status"] == "failed" and done["attempts"] == 1, done
        assert done["error"]["type"] == "urn:facefit:problem:fit-input"
        assert "no model named 'doomed'" in done["error"]["detail"]
        assert "Traceback" not in str(done)


def test_no_face_found_is_a_clear_failure(env, worker):
    import cv2
    import numpy as np

    noise = np.random.default_rng(0).integers(0, 256, (96, 96, 3), dtype=np.uint8)
    png = cv2.imencode(".png", noise)[1].tobytes()
    with client_for(env) as c:
        r = c.post("/v1/fits", files={"image": ("noise.png", png)}, data={"generations": "2", "population": "8"})
        assert r.status_code == 202, r.text  # landmarks left out: the worker has to detect them
        done = wait_status(c, r.json()["id"], TERMINAL, 60)
        assert done["status"] == "failed" and done["attempts"] == 1, done
        assert done["error"]["type"].endswith("fit-input") and "face" in done["error"]["detail"].lower()


def test_job_timeout_fails_with_reason(env, worker, photo):
    with client_for(env, job_timeout=2, max_time_limit=2) as c:
        job_id = submit(c, photo, generations=5000, population=16)
        done = wait_status(c, job_id, TERMINAL, 60)
        assert done["status"] == "failed" and done["attempts"] == 1, done
        assert done["error"]["type"].endswith("job-timeout") and "2 s" in done["error"]["detail"]


def test_killed_fit_process_is_requeued_once_and_completes(env, worker, photo):
    with client_for(env, job_retries=1) as c:
        job_id = submit(c, photo, generations=5000, population=16, time_limit=2)
        wait_for(lambda: c.get(f"/v1/fits/{job_id}").json()["progress"], 60, what="progress")
        horses = child_pids(worker["proc"].pid)
        assert horses, "the worker has no work-horse process"
        for pid in horses:
            os.kill(pid, signal.SIGKILL)
        done = wait_status(c, job_id, TERMINAL, 60)
        assert done["status"] == "succeeded" and done["attempts"] == 2, done


def test_killed_worker_without_retries_fails_with_reason(env, worker, photo, tmp_path):
    environment, _, server = env
    with client_for(env, job_retries=0) as c:
        job_id = submit(c, photo, generations=5000, population=16, time_limit=30)
        wait_for(lambda: c.get(f"/v1/fits/{job_id}").json()["progress"], 60, what="progress")
        victim = worker["proc"]
        victim.kill()
        t0 = time.monotonic()
        done = wait_status(c, job_id, TERMINAL, 30)
        assert done["status"] == "failed", done
        assert done["error"]["type"].endswith("worker-lost") and "submit the photo again" in done["error"]["detail"]
        assert time.monotonic() - t0 < 15  # heartbeat interval 1 s + grace 4 s, not RQ's default 60 s
    replacement = WorkerProcess(environment, victim.name + "-b", tmp_path / "b.log").start()
    worker["proc"] = replacement
    replacement.wait_registered(redis.Redis.from_url(server.url), environment["FACEFIT_QUEUE_NAME"], 90)


def test_filesystem_result_store_end_to_end(env, photo, tmp_path):
    environment, folder, server = env
    name = unique_name("fsstore")
    fs_env = {**environment, "FACEFIT_QUEUE_NAME": name, "FACEFIT_KEY_PREFIX": name,
              "FACEFIT_RESULT_STORE": "filesystem", "FACEFIT_RESULT_DIR": str(tmp_path / "results")}
    proc = WorkerProcess(fs_env, unique_name("fsw"), tmp_path / "fsw.log").start()
    try:
        proc.wait_registered(redis.Redis.from_url(server.url), name, 90)
        values = {k.removeprefix("FACEFIT_").lower(): v for k, v in fs_env.items()}
        with TestClient(create_app(Settings(**values)), raise_server_exceptions=False) as c:
            job_id = submit(c, photo, generations=2, population=8)
            done = wait_status(c, job_id, TERMINAL, 60)
            assert done["status"] == "succeeded", done
            glb = c.get(f"/v1/fits/{job_id}/mesh.glb")
            assert glb.status_code == 200 and glb.content[:4] == b"glTF"
        stored = sorted(p.name for p in (tmp_path / "results" / job_id).iterdir())
        assert stored == [".expires", "mesh.glb", "neutral.glb", "overlay.png", "report.json"]  # the photo is gone
    finally:
        proc.stop()

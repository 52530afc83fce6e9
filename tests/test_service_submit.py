"""``POST /v1/fits``'s one Redis round trip: limits, the key's quota and atomicity (a private real Redis).

The submission is one Lua script (queue-full check, the key's active-fit slot, the photos, RQ's
enqueue). These tests pin what that must keep: one command per upload, limits that hold under
concurrent submissions, and nothing left behind by a refused one.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import pytest
import redis
from fastapi.testclient import TestClient
from rq import Queue

from service import jobs as jobs_module
from service.app import create_app
from service.settings import Settings
from service.store import make_store
from service.testing import RedisServer, unique_name

KEY = "key-submit-0123456789"


@pytest.fixture(scope="module")
def server():
    s = RedisServer(persist=False).start()
    yield s
    s.close()


@pytest.fixture(scope="module")
def photo(shared):
    dev = shared / "data" / "benchmark" / "dev"
    return (dev / "face_00_frontal.jpg").read_bytes(), (dev / "face_00_frontal.pts").read_bytes()


def _settings(server, small_model_dir, **kw) -> Settings:
    name = unique_name("submit")
    return Settings(redis_url=server.url, model_dir=small_model_dir, queue_name=name, key_prefix=name, **kw)


def _post(client, photo, key=None, photos=1):
    files = [("image", ("face.jpg", photo[0], "image/jpeg")) for _ in range(photos)]
    files += [("landmarks", ("face.pts", photo[1], "text/plain")) for _ in range(photos)]
    return client.post("/v1/fits", files=files, headers={"Authorization": f"Bearer {key}"} if key else {})


def _commands_of(server, action) -> list[list[str]]:
    """The commands clients sent to Redis while ``action()`` ran (MONITOR, without those a script ran)."""
    seen: list[list[str]] = []
    marker = redis.Redis.from_url(server.url)
    marker.ping()  # its connection's handshake happens before MONITOR starts
    ready = threading.Event()
    done = threading.Event()

    def listen():
        conn = redis.Redis.from_url(server.url)
        with conn.monitor() as m:
            ready.set()
            for cmd in m.listen():
                if done.is_set() and cmd["command"].startswith("ECHO monitor-end"):
                    return
                if cmd.get("client_type") != "lua":  # a script's own commands are not round trips
                    seen.append(cmd["command"].split(" ")[:1])

    t = threading.Thread(target=listen, daemon=True)
    t.start()
    ready.wait(5)
    time.sleep(0.2)
    action()
    done.set()
    marker.echo("monitor-end")
    t.join(5)
    return [c for c in seen if c[0] != "ECHO"]


@pytest.mark.parametrize("keys", [False, True])
def test_a_submission_is_one_round_trip(server, small_model_dir, photo, keys):
    s = _settings(server, small_model_dir, **({"api_keys": KEY} if keys else {}))
    with TestClient(create_app(s)) as c:
        assert _post(c, photo, KEY if keys else None).status_code == 202  # warm: the script is loaded
        for photos in (1, 3):
            commands = _commands_of(server, lambda: _post(c, photo, KEY if keys else None, photos))
            assert commands == [["EVALSHA"]], commands
        conn = redis.Redis.from_url(server.url)
        ids = Queue(s.queue_name, connection=conn).job_ids
        assert len(ids) == 3
        stored = conn.hkeys(f"{s.key_prefix}:result:{ids[-1]}")
        assert sorted(stored) == [b"input.image", b"input.image.2", b"input.image.3"]


def test_limits_hold_under_concurrent_submissions(server, small_model_dir, photo):
    """The queue-full check used to be a separate LLEN before the enqueue: concurrent POSTs overshot it."""
    s = _settings(server, small_model_dir, max_queued_jobs=5)
    conn = redis.Redis.from_url(server.url)
    queue = jobs_module.JobQueue(s, conn, make_store(s, conn))
    request = {"method": "ga", "model": "default", "options": {}, "landmarks": "detect", "image_size": [512, 512],
               "photos": 1, "texture": True}

    def submit(owner=None):
        try:
            return queue.submit(request, photo[0], owner=owner)
        except (jobs_module.QueueFull, jobs_module.TooManyActive) as exc:
            return type(exc).__name__

    with ThreadPoolExecutor(16) as pool:
        outcomes = list(pool.map(lambda _: submit(), range(40)))
    assert sum(o == "QueueFull" for o in outcomes) == 35
    assert Queue(s.queue_name, connection=conn).count == 5
    # a refused submission leaves no photo behind
    assert len(list(conn.scan_iter(f"{s.key_prefix}:result:*"))) == 5

    s2 = _settings(server, small_model_dir, max_active_fits_per_key=3)
    queue2 = jobs_module.JobQueue(s2, conn, make_store(s2, conn))
    with ThreadPoolExecutor(16) as pool:
        outcomes = list(pool.map(lambda i: _submit(queue2, request, photo, "a" if i % 2 else "b"), range(40)))
    for owner in ("a", "b"):
        assert sum(o == owner for o in outcomes) == 3, outcomes
    assert sum(o == "TooManyActive" for o in outcomes) == 34
    assert Queue(s2.queue_name, connection=conn).count == 6
    assert len(list(conn.scan_iter(f"{s2.key_prefix}:result:*"))) == 6


def _submit(queue, request, photo, owner):
    try:
        queue.submit(request, photo[0], owner=owner)
        return owner
    except jobs_module.TooManyActive:
        return "TooManyActive"


def test_429_with_retry_after_then_a_freed_slot(server, small_model_dir, photo):
    s = _settings(server, small_model_dir, api_keys=KEY, max_active_fits_per_key=2)
    with TestClient(create_app(s), raise_server_exceptions=False) as c:
        first = _post(c, photo, KEY)
        assert first.status_code == 202 and _post(c, photo, KEY).status_code == 202
        conn = redis.Redis.from_url(server.url)
        before = sorted(conn.keys(f"{s.key_prefix}:*")), Queue(s.queue_name, connection=conn).count
        r = _post(c, photo, KEY)
        assert r.status_code == 429 and int(r.headers["retry-after"]) > 0
        assert r.json()["type"] == "urn:facefit:problem:too-many-fits"
        assert (sorted(conn.keys(f"{s.key_prefix}:*")), Queue(s.queue_name, connection=conn).count) == before
        auth = {"Authorization": f"Bearer {KEY}"}
        assert c.post(f"{first.headers['location']}/cancel", headers=auth).json()["status"] == "cancelled"
        assert _post(c, photo, KEY).status_code == 202


def test_the_served_app_freezes_its_start_up_heap(small_model_dir):
    """A full collection walked the ~100k start-up objects with the GIL held: a 40-130 ms stall of every request."""
    import os
    import subprocess
    import sys

    code = ("import gc, service.app as m; m.app; import cv2, engine.landmarks; "
            "assert gc.get_freeze_count() > 20000, gc.get_freeze_count(); "
            "assert len(gc.get_objects()) < gc.get_freeze_count() / 5, len(gc.get_objects())")
    env = {**os.environ, "FACEFIT_MODEL_DIR": str(small_model_dir), "FACEFIT_QUEUE_NAME": unique_name("freeze")}
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]

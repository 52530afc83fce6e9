"""Result stores (Redis on 127.0.0.1:6379 with an own prefix, filesystem) and settings."""

from __future__ import annotations

import time

import pytest
import redis

from service.settings import Settings
from service.store import FilesystemResultStore, RedisResultStore, make_store
from service.testing import delete_keys, unique_name


@pytest.fixture
def redis_store():
    conn = redis.Redis()
    prefix = unique_name("store")
    yield RedisResultStore(conn, prefix)
    delete_keys(conn, f"{prefix}:*")


@pytest.fixture
def fs_store(tmp_path):
    return FilesystemResultStore(tmp_path / "results")


@pytest.mark.parametrize("which", ["redis_store", "fs_store"])
def test_put_get_delete(which, request):
    store = request.getfixturevalue(which)
    assert store.get("job1", "mesh.glb") is None
    store.put("job1", "mesh.glb", b"\x00glb", ttl=60)
    store.put("job1", "report.json", b"{}", ttl=60)
    store.put("job2", "mesh.glb", b"other", ttl=60)
    assert store.get("job1", "mesh.glb") == b"\x00glb" and store.get("job1", "report.json") == b"{}"
    store.delete("job1", "report.json")
    assert store.get("job1", "report.json") is None and store.get("job1", "mesh.glb") == b"\x00glb"
    store.delete("job1")
    assert store.get("job1", "mesh.glb") is None and store.get("job2", "mesh.glb") == b"other"


@pytest.mark.parametrize("which", ["redis_store", "fs_store"])
def test_entries_expire(which, request):
    store = request.getfixturevalue(which)
    store.put("job1", "mesh.glb", b"x", ttl=1)
    assert store.get("job1", "mesh.glb") == b"x"
    time.sleep(1.2)
    assert store.get("job1", "mesh.glb") is None


def test_filesystem_purge(fs_store):
    fs_store.put("old", "mesh.glb", b"x", ttl=1)
    fs_store.put("new", "mesh.glb", b"y", ttl=60)
    time.sleep(1.1)
    assert fs_store.purge_expired() == 1
    assert not (fs_store.root / "old").exists() and fs_store.get("new", "mesh.glb") == b"y"


@pytest.mark.parametrize("bad", ["../etc", "a/b", "", ".hidden", "x" * 200])
def test_unsafe_ids_and_names_are_refused(fs_store, bad):
    with pytest.raises(ValueError, match="invalid"):
        fs_store.put(bad, "mesh.glb", b"x", ttl=1)
    with pytest.raises(ValueError, match="invalid"):
        fs_store.get("job", bad)


def test_store_is_chosen_by_setting(tmp_path):
    conn = redis.Redis()
    assert isinstance(make_store(Settings(), conn), RedisResultStore)
    store = make_store(Settings(result_store="filesystem", result_dir=tmp_path), conn)
    assert isinstance(store, FilesystemResultStore) and store.root == tmp_path


def test_settings_from_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("FACEFIT_MAX_UPLOAD_BYTES", "2048")
    monkeypatch.setenv("FACEFIT_MODEL_DIR", str(tmp_path))
    monkeypatch.setenv("FACEFIT_RESULT_STORE", "filesystem")
    s = Settings()
    assert s.max_upload_bytes == 2048 and s.model_dir == tmp_path and s.result_store == "filesystem"
    defaults = Settings.defaults()
    assert defaults.max_upload_bytes == 15 * 1024 * 1024 and defaults.max_pixels == 40_000_000


def test_settings_refuse_inconsistent_limits():
    with pytest.raises(ValueError, match="FACEFIT_MAX_TIME_LIMIT"):
        Settings(job_timeout=10, max_time_limit=60)
    with pytest.raises(ValueError):
        Settings(result_store="s3")


def test_cli_refuses_a_bad_setting_in_one_line(monkeypatch, capsys):
    from facefit.cli import main

    monkeypatch.setenv("FACEFIT_PORT", "abc")
    assert main(["serve"]) == 2
    err = capsys.readouterr().err
    assert "FACEFIT_PORT" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1

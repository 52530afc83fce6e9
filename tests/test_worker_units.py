"""Worker parts without a worker process: heartbeat expiry, the model cache, the progress callback."""

from __future__ import annotations

import os
import time
from types import SimpleNamespace

import pytest
import redis
from rq import Queue

from engine.model import synthetic_model
from service.testing import cleanup_queue, unique_name
from worker import models
from worker.runner import FacefitWorker
from worker.tasks import ProgressReporter, _progress_dict


def test_heartbeat_ttl_is_interval_plus_grace():
    worker = FacefitWorker.__new__(FacefitWorker)  # only the TTL arithmetic, no Redis
    worker.job_monitoring_interval = 5
    worker.heartbeat_grace = 20
    assert worker.get_heartbeat_ttl(SimpleNamespace(timeout=900)) == 25
    assert worker.get_heartbeat_ttl(SimpleNamespace(timeout=900), working_time=898) == 22  # job nearly out of time
    assert worker.get_heartbeat_ttl(SimpleNamespace(timeout=None)) == 25


def test_model_cache_loads_once_and_reloads_changed_files(tmp_path):
    synthetic_model().save(tmp_path / "default.npz")
    a = models.get_model(tmp_path, "default")
    assert models.get_model(tmp_path, "default") is a
    time.sleep(0.01)
    synthetic_model(n_shape=4, n_colour=4, resolution=16).save(tmp_path / "default.npz")
    os.utime(tmp_path / "default.npz", (time.time() + 5, time.time() + 5))
    b = models.get_model(tmp_path, "default")
    assert b is not a and b.n_shape == 4 and b.name == "default"


def test_preload_prepares_the_texture_layout_of_every_loaded_model(tmp_path):
    from engine.output import _texture

    synthetic_model().save(tmp_path / "default.npz")
    assert models.preload(tmp_path)["default"].startswith("ok")
    model = models.get_model(tmp_path, "default")
    _texture._MEMO.clear()
    seconds = models.preload_engine()
    assert "texture layouts" in seconds
    made = len(_texture._MEMO)
    assert made >= 1                       # the texel rasterisation (and the disc UVs, without model.uv)
    _texture.prepare_bake(model)           # what a job's bake asks for is there already
    assert len(_texture._MEMO) == made
    assert "mouth cavities" in seconds     # and the mouth's cavity and neutral expression, on the model
    assert "_mouth_cavity" in model.__dict__ and "_neutral_expression" in model.__dict__


def test_unknown_and_broken_models(tmp_path):
    synthetic_model().save(tmp_path / "good.npz")
    (tmp_path / "broken.npz").write_bytes(b"garbage")
    with pytest.raises(models.UnknownModelError, match="no model named 'nope'.*available: broken, good"):
        models.get_model(tmp_path, "nope")
    with pytest.raises(models.UnknownModelError, match="invalid model name"):
        models.get_model(tmp_path, "../good")
    report = models.preload(tmp_path)
    assert report["good"].startswith("ok") and report["broken"].startswith("error")


def test_progress_dict_is_json_safe():
    doc = _progress_dict(SimpleNamespace(method="ga", fraction=1.7, iteration=3, best_energy=float("nan"),
                                         evaluations=120, seconds=0.5))
    assert doc == {"fraction": 1.0, "iteration": 3, "best_energy": None, "evaluations": 120, "seconds": 0.5,
                   "method": "ga"}


@pytest.fixture
def job_and_conn():
    conn = redis.Redis()
    name = unique_name("units")
    job = Queue(name, connection=conn).enqueue_call("builtins.print", ttl=60)
    yield job, conn, name
    job.delete()
    cleanup_queue(conn, name, name)


def test_progress_reporter_throttles_and_sees_cancel(job_and_conn):
    job, conn, name = job_and_conn
    reporter = ProgressReporter(job, conn, f"{name}:cancel", interval=10.0)
    step = lambda i: SimpleNamespace(method="ga", fraction=i / 10, iteration=i, best_energy=1.0 / i,
                                     evaluations=i * 10, seconds=0.1 * i)
    assert reporter(step(1)) is False
    assert reporter(step(2)) is False  # within the interval: not written
    job.refresh()
    assert job.meta["progress"]["iteration"] == 1
    conn.set(f"{name}:cancel", 1)
    reporter.interval = 0.0
    assert reporter(step(3)) is True and reporter.cancelled
    job.refresh()
    assert job.meta["progress"]["iteration"] == 3


def test_status_document_accepts_partial_progress():
    # a fit that finished before its first progress callback leaves only the final fraction
    from service.schemas import FitStatus

    doc = FitStatus.model_validate({"id": "x", "status": "succeeded", "progress": {"fraction": 1.0},
                                    "timings": {}, "links": {"self": "/v1/fits/x"}})
    assert doc.progress.fraction == 1.0 and doc.progress.iteration == 0


def test_worker_and_cli_store_the_same_artefacts(job_and_conn, tmp_path, capsys):
    """A service fit's report.json is the one `facefit fit` writes (it used to say landmarks2d.source: null)."""
    import json

    import cv2
    import numpy as np

    from engine.io import read_pts, write_pts
    from engine.render import Camera, Light, render
    from facefit.cli import main as facefit_main
    from service import jobs
    from service.settings import Settings
    from service.store import FilesystemResultStore
    from worker.tasks import _run

    job, conn, name = job_and_conn
    model = synthetic_model()
    model.save(tmp_path / "synthetic.npz")
    camera = Camera(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, 600.0], 500.0, 127.5, 127.5, 256, 256)
    vertices = model.shape(np.random.default_rng(2).normal(0, 0.5, model.n_shape))
    photo = render(vertices, np.clip(model.colour(), 0, 1), model.triangles, camera, Light(),
                   background=(0.35, 0.4, 0.45)).to_uint8()
    cv2.imwrite(str(tmp_path / "face.png"), photo[..., ::-1])
    landmarks = camera.project(vertices[model.landmarks])
    write_pts(tmp_path / "face.pts", landmarks)
    options = {"population": 8, "generations": 4, "seed": 5}

    settings = Settings(model_dir=tmp_path, result_store="filesystem", result_dir=tmp_path / "results")
    store = FilesystemResultStore(settings.result_dir)
    store.put(job.id, jobs.INPUT_NAME, (tmp_path / "face.png").read_bytes(), 60)
    request = {"model": "synthetic", "method": "ga", "landmarks": read_pts(tmp_path / "face.pts").tolist(),
               "options": options}
    _run(job, request, settings, store, ProgressReporter(job, conn, f"{name}:cancel", interval=10.0))

    code = facefit_main(["fit", str(tmp_path / "face.png"), "--landmarks", str(tmp_path / "face.pts"),
                         "--model", str(tmp_path / "synthetic.npz"), "--population", "8", "--generations", "4",
                         "--seed", "5", "--quiet", "--out", str(tmp_path / "cli")])
    assert code == 0, capsys.readouterr().err
    worker_report = json.loads(store.get(job.id, "report.json"))
    cli_report = json.loads((tmp_path / "cli" / "report.json").read_text())
    assert worker_report["landmarks2d"]["source"] == cli_report["landmarks2d"]["source"] == "given"
    # the service names its photos by place, the command line by path (its warnings and errors say which)
    assert [p["name"] for p in worker_report["photos"]] == ["photo 1"]
    assert [p["name"] for p in cli_report["photos"]] == [str(tmp_path / "face.png")]
    for report in (worker_report, cli_report):   # wall times differ between two runs of one fit
        report.pop("seconds")
        report.pop("timings")
        report["photos"][0].pop("name")
    assert worker_report == cli_report
    for name in ("mesh.glb", "neutral.glb", "overlay.png"):
        assert store.get(job.id, name) == (tmp_path / "cli" / name).read_bytes(), name


@pytest.mark.parametrize("setting, expected", [(1, 1), (2, 2)])
def test_a_job_fits_on_the_threads_its_setting_names(setting, expected):
    from engine.objective import _objective
    from service.settings import Settings
    from worker.tasks import _population_threads

    before = _objective.set_population_threads(1)
    try:
        with _population_threads(Settings(fit_threads=setting)):
            assert _objective._POPULATION_THREADS == expected
        assert _objective._POPULATION_THREADS == 1                  # restored after the job
        with _population_threads(Settings(fit_threads=0)):          # auto: what the CPUs allow now
            assert _objective._POPULATION_THREADS in (1, 2)
    finally:
        _objective.set_population_threads(before)

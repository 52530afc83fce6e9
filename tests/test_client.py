"""``facefit fit … --server URL`` against a real deployment: a private ``redis-server``, ``facefit serve``
and a ``facefit worker`` (``service.testing.ServiceStack``) with API keys on, the small synthetic model
fitted to the ``dev`` benchmark photos with their landmarks (the e2e tests' short GA)."""

from __future__ import annotations

import json
import re
import socket
import urllib.request

import cv2
import numpy as np
import pytest

from engine.io import read_pts
from facefit.cli import main
from facefit.client import FitClient, ServiceProblem
from service.testing import ServiceStack, free_port

pytestmark = pytest.mark.slow

KEY = "client-test-key"
SHORT = ["--population", "16", "--generations", "4", "--seed", "3"]     # as test_service_e2e.py
LOCAL_FILES = ["mesh.glb", "neutral.glb", "overlay.png", "report.json"]  # what a local fit of one photo writes


@pytest.fixture(scope="module")
def stack(small_model_dir):
    with ServiceStack(small_model_dir, workers=1, env={"FACEFIT_API_KEYS": KEY, "FACEFIT_FIT_THREADS": "1"}) as s:
        yield s


@pytest.fixture(scope="module")
def dev(shared):
    return shared / "data" / "benchmark" / "dev"


def _error_line(capsys) -> str:
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines, "expected an error message on stderr"
    return lines[-1]


def _get(stack, path: str) -> bytes:
    request = urllib.request.Request(stack.url + path, headers={"Authorization": f"Bearer {KEY}"})
    with urllib.request.urlopen(request, timeout=10) as answer:
        return answer.read()


def _fit_id(stdout: str) -> str:
    found = re.search(r"; fit ([0-9a-f]+)\)", stdout)
    assert found, stdout
    return found.group(1)


def test_fit_on_the_service_writes_what_the_service_returns(stack, dev, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("FACEFIT_API_KEY", KEY)                 # the key from the environment
    out = tmp_path / "out"
    code = main(["fit", str(dev / "face_00_frontal.jpg"), "--landmarks", str(dev / "face_00_frontal.pts"),
                 *SHORT, "--texture", "model", "--server", stack.url, "--out", str(out)])
    captured = capsys.readouterr()
    assert code == 0, captured.err + stack.logs()
    assert "fit (ga)" in captured.err and "100%" in captured.err       # the local fit's progress bar
    assert sorted(p.name for p in out.iterdir()) == LOCAL_FILES
    job_id = _fit_id(captured.out)
    status = json.loads(_get(stack, f"/v1/fits/{job_id}"))
    assert status["status"] == "succeeded"
    assert status["options"] == {"population": 16, "generations": 4, "seed": 3}    # the options were sent
    for name in LOCAL_FILES:
        assert (out / name).read_bytes() == _get(stack, f"/v1/fits/{job_id}/{name}"), name
        assert f"  {name:12s} {out / name}" in captured.out
    report = json.loads((out / "report.json").read_text())
    assert report["landmarks2d"]["source"] == "given" and report["method"] == "ga"
    assert report["energy"] == pytest.approx(status["result"]["energy"])
    assert cv2.imread(str(out / "overlay.png")).shape == (512, 512, 3)


def test_several_photos_and_their_landmarks_in_order(stack, dev, tmp_path, capsys):
    out = tmp_path / "out"
    photos = [dev / "face_00_frontal.jpg", dev / "face_00_turned.jpg"]
    code = main(["fit", *map(str, photos), "--landmarks", *(str(p.with_suffix(".pts")) for p in photos),
                 *SHORT, "--same-moment", "--keep-all-photos", "--server", stack.url, "--api-key", KEY, "--quiet",
                 "--out", str(out)])
    captured = capsys.readouterr()
    assert code == 0, captured.err + stack.logs()
    assert "fit (ga" not in captured.err                            # --quiet: no bar
    assert sorted(p.name for p in out.iterdir()) == sorted(LOCAL_FILES + ["overlay_2.png"])
    job_id = _fit_id(captured.out)
    options = json.loads(_get(stack, f"/v1/fits/{job_id}"))["options"]
    assert options["same_moment"] is True and options["identity_check"] is False     # --keep-all-photos
    report = json.loads((out / "report.json").read_text())
    for entry, photo in zip(report["photos"], photos):
        points = read_pts(photo.with_suffix(".pts"))
        np.testing.assert_allclose(entry["landmarks2d"]["input"], points, atol=1e-6)      # each photo its own
    assert (out / "overlay_2.png").read_bytes() == _get(stack, f"/v1/fits/{job_id}/overlay_2.png")


def test_an_upload_the_service_refuses_shows_its_problem_detail(stack, tmp_path, capsys):
    fake = tmp_path / "face.jpg"
    fake.write_text("definitely not a photo")
    with pytest.raises(ServiceProblem) as refused:                  # what the API itself answers
        FitClient(stack.url, KEY).submit([("face.jpg", fake.read_bytes())])
    assert refused.value.status == 415 and refused.value.problem["type"].endswith(":unsupported-image-type")
    code = main(["fit", str(fake), "--server", stack.url, "--api-key", KEY, "--out", str(tmp_path / "o")])
    assert code == 2
    assert _error_line(capsys) == (f"facefit fit: error: {refused.value.title}: {refused.value.detail} (HTTP 415)")
    assert "not a JPEG, PNG, WebP, HEIC/HEIF or AVIF" in refused.value.detail
    assert not (tmp_path / "o").exists()


def test_an_option_the_service_refuses_shows_its_problem_detail(stack, dev, tmp_path, capsys):
    code = main(["fit", str(dev / "face_00_frontal.jpg"), "--iterations", "5", "--server", stack.url,
                 "--api-key", KEY, "--out", str(tmp_path / "o")])
    assert code == 2
    line = _error_line(capsys)
    assert line.startswith("facefit fit: error: Invalid request: ") and line.endswith("(HTTP 422)")
    assert "iterations only applies to method=sgd" in line


def test_options_the_api_does_not_take_are_refused_before_sending(stack, dev, tmp_path, capsys):
    photo = str(dev / "face_00_frontal.jpg")
    code = main(["fit", photo, "--focal", "900", "--threads", "1", "--server", stack.url, "--out", str(tmp_path)])
    assert code == 2
    line = _error_line(capsys)
    assert line.startswith("facefit fit: error: --focal and --threads are not options of the service's API")
    assert main(["fit", photo, "--model", "models/default.npz", "--server", stack.url, "--out", str(tmp_path)]) == 2
    assert "names one of the service's models" in _error_line(capsys)
    assert main(["fit", photo, "--api-key", KEY, "--out", str(tmp_path)]) == 2        # a key without a service
    assert _error_line(capsys) == "facefit fit: error: --api-key goes with --server URL (a local fit needs no key)"
    assert main(["fit", photo, "--server", "127.0.0.1:8000", "--out", str(tmp_path)]) == 2
    assert "--server must be the service's http:// or https:// URL" in _error_line(capsys)


def test_an_unknown_model_shows_the_services_list(stack, dev, tmp_path, capsys):
    code = main(["fit", str(dev / "face_00_frontal.jpg"), "--model", "nope", "--server", stack.url,
                 "--api-key", KEY, "--out", str(tmp_path / "o")])
    assert code == 2
    assert _error_line(capsys) == ("facefit fit: error: Unknown model: there is no model named 'nope'; available: "
                                   "default (HTTP 422)")


def test_a_fit_that_fails_on_the_worker_shows_why(stack, tmp_path, capsys):
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((200, 200, 3), 128, np.uint8))   # no face for the detector to find
    code = main(["fit", str(blank), *SHORT, "--server", stack.url, "--api-key", KEY, "--quiet",
                 "--out", str(tmp_path / "o")])
    line = _error_line(capsys)
    assert code == 2, line
    assert line.startswith("facefit fit: error: Cannot fit this photo: ") and "no face found" in line
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("key, detail", [
    ("wrong-key", "the API key is not valid for this service; check it, or ask its operator for one"),
    (None, "this service needs an API key: send 'Authorization: Bearer <your key>'")])
def test_a_wrong_or_missing_api_key_shows_the_401(stack, dev, tmp_path, capsys, monkeypatch, key, detail):
    monkeypatch.delenv("FACEFIT_API_KEY", raising=False)
    code = main(["fit", str(dev / "face_00_frontal.jpg"), "--server", stack.url, "--out", str(tmp_path / "o"),
                 *(["--api-key", key] if key else [])])
    assert code == 2
    assert _error_line(capsys) == f"facefit fit: error: API key required: {detail} (HTTP 401)"


def test_no_service_at_the_url(dev, tmp_path, capsys, monkeypatch):
    photo = str(dev / "face_00_frontal.jpg")
    port = free_port()                                              # nothing listens there
    assert main(["fit", photo, "--server", f"http://127.0.0.1:{port}", "--out", str(tmp_path)]) == 1
    assert _error_line(capsys) == (f"facefit fit: error: the facefit service at http://127.0.0.1:{port} refused the "
                                   "connection: is `facefit serve` running there, on that port?")
    with socket.socket() as silent:                                 # accepts connections, never answers
        silent.bind(("127.0.0.1", 0))
        silent.listen(4)
        url = f"http://127.0.0.1:{silent.getsockname()[1]}"
        monkeypatch.setenv("FACEFIT_CLIENT_TIMEOUT", "0.5")
        assert main(["fit", photo, "--server", url, "--out", str(tmp_path)]) == 1
    assert _error_line(capsys) == (f"facefit fit: error: the facefit service at {url} did not answer within 0.5 s "
                                   "(FACEFIT_CLIENT_TIMEOUT sets how long to wait)")

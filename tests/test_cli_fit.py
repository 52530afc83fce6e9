"""``facefit fit`` / ``facefit bench``: outputs written and loadable, one-line errors with exit code 2."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest
import trimesh

from engine.io import write_pts
from engine.model import synthetic_model
from engine.render import Camera, Light, render
from facefit.cli import main


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    """A synthetic model saved as .npz, a photo rendered from it (PNG) and its true landmarks (.pts)."""
    folder = tmp_path_factory.mktemp("cli")
    model = synthetic_model()
    model_path = folder / "synthetic.npz"
    model.save(model_path)
    rng = np.random.default_rng(11)
    alpha = rng.normal(0, 0.5, model.n_shape)
    camera = Camera(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, 600.0], 500.0, 127.5, 127.5, 256, 256)
    vertices = model.shape(alpha)
    photo = render(vertices, np.clip(model.colour(), 0, 1), model.triangles, camera,
                   Light(direction=[0.2, -0.3, -1.0]), background=(0.35, 0.4, 0.45)).to_uint8()
    photo_path = folder / "face.png"
    cv2.imwrite(str(photo_path), photo[..., ::-1])
    pts_path = folder / "face.pts"
    write_pts(pts_path, camera.project(vertices[model.landmarks]))
    return {"folder": folder, "model": model_path, "photo": photo_path, "pts": pts_path}


def _error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert err, "expected an error message on stderr"
    return err[-1]


def test_missing_photo(case, capsys, tmp_path):
    code = main(["fit", str(tmp_path / "nope.jpg"), "--model", str(case["model"]), "--out", str(tmp_path / "o")])
    assert code == 2
    assert _error_line(capsys) == f"facefit fit: error: no such image file: {tmp_path / 'nope.jpg'}"


def test_text_file_named_jpg(case, capsys, tmp_path):
    fake = tmp_path / "face.jpg"
    fake.write_text("definitely not a photo")
    code = main(["fit", str(fake), "--model", str(case["model"]), "--out", str(tmp_path / "o")])
    assert code == 2
    line = _error_line(capsys)
    assert line.startswith(f"facefit fit: error: {fake}: not a JPEG, PNG, WebP, HEIC/HEIF or AVIF image") and "text" in line
    assert not (tmp_path / "o").exists()


def test_bad_and_missing_model(case, capsys, tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"PK\x03\x04 not really a zip")
    assert main(["fit", str(case["photo"]), "--model", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert _error_line(capsys).startswith(f"facefit fit: error: bad model file {bad}")
    missing = tmp_path / "missing.npz"
    assert main(["fit", str(case["photo"]), "--model", str(missing), "--out", str(tmp_path / "o")]) == 2
    assert "no model file at" in _error_line(capsys)


def test_bad_landmarks_file(case, capsys, tmp_path):
    pts = tmp_path / "short.pts"
    pts.write_text("version: 1\nn_points: 67\n{\n" + "10 10\n" * 67 + "}\n")
    code = main(["fit", str(case["photo"]), "--landmarks", str(pts), "--model", str(case["model"]),
                 "--out", str(tmp_path / "o")])
    assert code == 2
    assert _error_line(capsys) == f"facefit fit: error: {pts}: expected 68 landmarks, got 67"


def test_landmark_flags_are_exclusive(case, tmp_path):
    with pytest.raises(SystemExit) as exc:
        main(["fit", str(case["photo"]), "--landmarks", str(case["pts"]), "--no-landmarks", "--out", str(tmp_path)])
    assert exc.value.code == 2


def test_bench_dispatch(monkeypatch, capsys):
    import engine.bench.landmarks as bench_landmarks

    seen = {}
    monkeypatch.setattr(bench_landmarks, "main", lambda argv: seen.setdefault("argv", argv) and 0)
    assert main(["bench", "landmarks", "--no-cnn", "--repeat", "1"]) == 0
    assert seen["argv"] == ["--no-cnn", "--repeat", "1"]


def test_faceless_photo(case, capsys, tmp_path):
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((200, 200, 3), 127, np.uint8))
    code = main(["fit", str(blank), "--model", str(case["model"]), "--out", str(tmp_path / "o"), "--quiet"])
    assert code == 2
    assert _error_line(capsys).startswith(f"facefit fit: error: {blank}: no face found")


@pytest.mark.parametrize("method, extra", [("ga", ["--population", "16", "--generations", "4"]),
                                           ("sgd", ["--iterations", "10"])])
def test_fit_writes_loadable_outputs(case, capsys, tmp_path, method, extra):
    out = tmp_path / "out"
    code = main(["fit", str(case["photo"]), "--landmarks", str(case["pts"]), "--model", str(case["model"]),
                 "--method", method, "--seed", "3", "--out", str(out), *extra])
    assert code == 0, capsys.readouterr().err
    printed = capsys.readouterr().out
    for name in ("mesh.glb", "report.json", "overlay.png", "neutral.glb"):   # neutral.glb for one photo too
        assert (out / name).exists() and str(out / name) in printed
    assert sorted(p.name for p in out.iterdir()) == ["mesh.glb", "neutral.glb", "overlay.png", "report.json"]
    for name in ("mesh.glb", "neutral.glb"):
        scene = trimesh.load(out / name, force="scene")
        mesh = list(scene.geometry.values())[0]
        assert len(mesh.faces) == len(synthetic_model().triangles), name
    report = json.loads((out / "report.json").read_text())
    assert report["method"] == method
    assert report["landmarks2d"]["source"] == "given"
    assert np.array(report["landmarks3d"]).shape == (68, 3)
    assert report["landmark_residuals_px"]["mean"] is not None
    assert cv2.imread(str(out / "overlay.png")).shape == (256, 256, 3)
    assert [(p["index"], p["overlay"]) for p in report["photos"]] == [(1, "overlay.png")]
    assert report["warnings"] == [] and report["consistency"] == {}


def test_fit_of_a_heic_phone_photo(case, capsys, tmp_path, phone_photos):
    """An iPhone-style HEIC (turned by its irot, focal in its EXIF): fitted upright with the EXIF focal."""
    from conftest import PHONE_FOCAL_35
    from engine.io._exif import FULL_FRAME_DIAGONAL_MM

    out = tmp_path / "out"
    code = main(["fit", str(phone_photos["heic_path"]), "--landmarks", str(phone_photos["pts_path"]),
                 "--model", str(case["model"]), "--population", "16", "--generations", "4", "--seed", "3",
                 "--quiet", "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    report = json.loads((out / "report.json").read_text())
    assert (report["camera"]["width"], report["camera"]["height"]) == (400, 512)
    assert report["camera"]["focal_source"] == "exif:FocalLengthIn35mmFilm"
    assert report["camera"]["focal"] == pytest.approx(PHONE_FOCAL_35 * np.hypot(400, 512) / FULL_FRAME_DIAGONAL_MM)
    assert cv2.imread(str(out / "overlay.png")).shape == (512, 400, 3)
    cut = tmp_path / "cut.heic"
    cut.write_bytes(phone_photos["heic"][:-64])
    assert main(["fit", str(cut), "--model", str(case["model"]), "--out", str(tmp_path / "o")]) == 2
    assert _error_line(capsys).startswith(f"facefit fit: error: {cut}: truncated HEIC: the file ends inside its 'mdat'")


def test_same_moment_reaches_the_fit(case, capsys, tmp_path):
    """``--same-moment`` (several photos of one instant) asks the fit for one shared expression, and the
    photos are compared with each other (a model with an expression space: without one the option has
    nothing to share)."""
    model_path = tmp_path / "expressive.npz"
    synthetic_model(n_expression=3).save(model_path)     # the same identity and colour arrays as case's
    out = tmp_path / "out"
    code = main(["fit", str(case["photo"]), str(case["photo"]), "--landmarks", str(case["pts"]), str(case["pts"]),
                 "--same-moment", "--model", str(model_path), "--population", "8", "--generations", "4",
                 "--seed", "1", "--quiet", "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    report = json.loads((out / "report.json").read_text())
    assert report["options"]["same_moment"] is True and len(report["photos"]) == 2
    first, second = (p["expression"] for p in report["photos"])
    assert len(first) == 3 and first == second                     # one expression for both
    assert report["consistency"]["consistency"]                    # the photos compared
    assert sorted(p.name for p in out.iterdir()) == ["mesh.glb", "neutral.glb", "overlay.png", "overlay_2.png",
                                                     "report.json"]


def test_a_photo_with_two_faces_prints_the_warning(case, capsys, tmp_path, two_faces, monkeypatch):
    """The landmarks come from the prefetch child that reads the photo itself: it reports the faces too."""
    from engine.landmarks import _detect, detect_face

    box = detect_face(two_faces["image"]).box

    def not_here(image, cnn_fallback):
        raise AssertionError("detected in the parent: the child's answer was not taken")

    monkeypatch.setattr(_detect, "_detect_here", not_here)
    out = tmp_path / "out"
    code = main(["fit", str(two_faces["path"]), "--model", str(case["model"]), "--population", "8",
                 "--generations", "2", "--seed", "1", "--quiet", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 0, err
    words = ", ".join(str(int(round(v))) for v in box)
    report = json.loads((out / "report.json").read_text())
    assert report["warnings"][0].startswith(f"photo 1 ({two_faces['path']}): 2 faces found; fitted the largest, "
                                            f"box [{words}] px")
    assert f"facefit fit: warning: {report['warnings'][0]}\n" in err
    assert report["photos"][0]["faces"]["count"] == 2 and report["photos"][0]["faces"]["box_used"] == box.tolist()


def test_keep_all_photos_reaches_the_fit(case, capsys, tmp_path):
    """``--keep-all-photos`` turns the identity check off (``FitOptions.identity_check``): no photo is
    checked, none left out, and report.json says so per photo; without it every photo has the
    check's decision with its statistic and thresholds."""
    reports = {}
    for flags in ([], ["--keep-all-photos"]):
        out = tmp_path / ("keep" if flags else "checked")
        code = main(["fit", str(case["photo"]), str(case["photo"]), "--landmarks", str(case["pts"]), str(case["pts"]),
                     *flags, "--model", str(case["model"]), "--population", "8", "--generations", "4", "--seed", "1",
                     "--quiet", "--out", str(out)])
        assert code == 0, capsys.readouterr().err
        reports[bool(flags)] = json.loads((out / "report.json").read_text())
    kept, checked = reports[True], reports[False]
    assert kept["options"]["identity_check"] is False and checked["options"]["identity_check"] is True
    assert [p["identity"]["decision"] for p in kept["photos"]] == ["not_checked", "not_checked"]
    assert not any(p["outlier"] for p in kept["photos"]) and kept["warnings"] == []
    for p in checked["photos"]:
        account = p["identity"]
        assert account["decision"] in ("same", "doubtful", "left_out")
        assert 1.0 <= account["cut"] <= account["strong"] and account["ratio"] >= 0
        assert account["compared_with"] == [str(case["photo"])]


def test_fit_photo_only(case, capsys, tmp_path):
    out = tmp_path / "out"
    code = main(["fit", str(case["photo"]), "--no-landmarks", "--model", str(case["model"]), "--quiet",
                 "--population", "12", "--generations", "3", "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    report = json.loads((out / "report.json").read_text())
    assert report["landmarks2d"]["input"] is None and report["landmarks2d"]["source"] == "none"


def test_bad_option(case, capsys, tmp_path):
    code = main(["fit", str(case["photo"]), "--landmarks", str(case["pts"]), "--model", str(case["model"]),
                 "--population", "2", "--out", str(tmp_path / "o")])
    assert code == 2
    assert _error_line(capsys).startswith("facefit fit: error: option population")


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity"), reason="needs Linux's CPU affinity and /proc")
def test_threads_follow_the_cpus_others_keep_busy_now(monkeypatch):
    """The second population thread is taken only when no other task is runnable on a 2-CPU share:
    a busy process counts at once (the 1-minute load average would still hold the past)."""
    from engine._threads import free_cpus as _free_cpus, runnable_others as _runnable_others

    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1})
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        deadline = time.monotonic() + 10
        while _runnable_others(1) < 1 and time.monotonic() < deadline:   # until the child runs
            time.sleep(0.01)
        assert _runnable_others(1) >= 1
        assert _free_cpus(1) == 1
    finally:
        busy.kill()
        busy.wait()
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0})
    assert _free_cpus(1) == 1

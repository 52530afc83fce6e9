"""engine.landmarks: validation, .pts/JSON parsing, dlib detection on a real photo, NoFaceError."""

from __future__ import annotations

import json

import numpy as np
import pytest

from engine.io import load_image, read_pts, write_pts
from engine.landmarks import NoFaceError, detect_landmarks, parse_landmarks, validate_landmarks

SHAPE = (200, 300, 3)


def _points(n=68, seed=0):
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(10, 290, n), rng.uniform(10, 190, n)])


def test_validate_accepts_and_returns_float64():
    pts = _points().tolist()
    out = validate_landmarks(pts, SHAPE)
    assert out.shape == (68, 2) and out.dtype == np.float64
    # The outer edges of the border pixels are on the image.
    edge = _points()
    edge[0] = (-0.5, -0.5)
    edge[1] = (299.5, 199.5)
    validate_landmarks(edge, SHAPE)


def test_validate_count_layout_nan_outside():
    with pytest.raises(ValueError, match="expected 68 landmarks, got 67"):
        validate_landmarks(_points(67), SHAPE)
    with pytest.raises(ValueError, match="pair"):
        validate_landmarks(np.zeros((68, 3)), SHAPE)
    with pytest.raises(ValueError, match=r"136 entries"):
        validate_landmarks(np.zeros(136), SHAPE)
    with pytest.raises(ValueError, match="pairs of numbers"):
        validate_landmarks([["a", "b"]] * 68, SHAPE)
    pts = _points()
    pts[12, 1] = np.nan
    with pytest.raises(ValueError, match=r"landmark 13 \(1-based\) is not a finite number"):
        validate_landmarks(pts, SHAPE)
    pts = _points()
    pts[5] = (300.0, 20.0)  # x = W is past the right edge (W - 0.5)
    with pytest.raises(ValueError, match=r"landmark 6 \(1-based\) at \(x=300, y=20\) is outside the 300x200 image"):
        validate_landmarks(pts, SHAPE)
    pts = _points()
    pts[7, 1] = -1
    with pytest.raises(ValueError, match=r"landmark 8 \(1-based\)"):
        validate_landmarks(pts, SHAPE)
    validate_landmarks(pts, None)  # no image: only count and finiteness


def test_parse_pts_is_one_based_and_json_zero_based(tmp_path):
    pts = _points()
    path = tmp_path / "face.pts"
    write_pts(path, pts)  # writes 1-based
    text = path.read_text()
    assert "n_points: 68" in text
    np.testing.assert_allclose(parse_landmarks(text.encode(), SHAPE), pts, atol=1e-3)
    np.testing.assert_allclose(parse_landmarks(text), pts, atol=1e-3)
    np.testing.assert_allclose(parse_landmarks(path), pts, atol=1e-3)
    as_json = json.dumps(pts.tolist())
    np.testing.assert_allclose(parse_landmarks(as_json.encode(), SHAPE), pts)  # 0-based, unchanged
    np.testing.assert_allclose(parse_landmarks(json.dumps({"landmarks": pts.tolist()})), pts)
    # The same numbers read as .pts come out 1 pixel up-left of the JSON reading.
    pts_text = "version: 1\nn_points: 68\n{\n" + "\n".join(f"{x} {y}" for x, y in pts) + "\n}\n"
    np.testing.assert_allclose(parse_landmarks(pts_text), pts - 1.0)


@pytest.mark.parametrize("data, message", [
    (b"", "empty"),
    (b"\xff\xd8\xff\xe0 binary", "not text"),
    (b"hello", "unrecognised landmarks format"),
    (b"[[1, 2], [3", "do not parse"),
    (b'{"points": []}', "'landmarks' key"),
    (b"[1, 2, 3]", "array of 68"),
    (b"[[1, 2, 3]]", "pair of numbers"),
    (json.dumps([[1.0, 2.0]] * 67).encode(), "expected 68 landmarks, got 67"),
    (b"[" + b",".join([b"[NaN, 1]"] + [b"[1, 1]"] * 67) + b"]", r"landmark 1 \(1-based\) is not a finite number"),
    (b"version: 1\nn_points: 67\n{\n" + b"1 1\n" * 67 + b"}\n", "expected 68 landmarks, got 67"),
    (b"version: 1\nn_points: 68\n{\n" + b"1 1\n" * 67 + b"}\n", "n_points says 68 but 67"),
])
def test_parse_refuses_bad_input(data, message):
    with pytest.raises(ValueError, match=message):
        parse_landmarks(data, SHAPE)


def test_parse_checks_image_bounds():
    pts = _points()
    pts[3] = (1000, 10)
    with pytest.raises(ValueError, match=r"landmark 4 \(1-based\) .* outside"):
        parse_landmarks(json.dumps(pts.tolist()), SHAPE)


@pytest.fixture(scope="module")
def real_photo(shared):
    base = shared / "data" / "photos" / "superviseddescent_lfpw" / "image_0001"
    return load_image(base.with_suffix(".png")), read_pts(base.with_suffix(".pts"))


def test_detect_landmarks_on_a_real_photo(real_photo):
    image, truth = real_photo
    found = detect_landmarks(image)
    assert found.shape == (68, 2) and found.dtype == np.float64
    iod = np.linalg.norm(truth[36] - truth[45])
    error = np.linalg.norm(found - truth, axis=1) / iod
    # Measured 0.013 IOD mean on this near-frontal LFPW photo; 0.05 is a typical "success" bound.
    assert error.mean() < 0.05 and error.max() < 0.15
    validate_landmarks(found, image.shape)


def test_detect_landmarks_in_a_larger_image_is_placed_at_full_resolution(real_photo):
    # Doubled photo (1200 px tall > the 800 px detection size): detection on a copy, landmarks in full size.
    image, truth = real_photo
    big = np.repeat(np.repeat(image, 2, axis=0), 2, axis=1)
    found = detect_landmarks(big)
    iod = np.linalg.norm(truth[36] - truth[45]) * 2
    assert (np.linalg.norm(found - (truth * 2 + 0.5), axis=1) / iod).mean() < 0.05


def test_no_face_error():
    rng = np.random.default_rng(0)
    for image in (np.full((256, 256, 3), 128, np.uint8), rng.integers(0, 256, (256, 256, 3), dtype=np.uint8)):
        with pytest.raises(NoFaceError, match="no face found in the 256x256 photo"):
            detect_landmarks(image)
    assert issubclass(NoFaceError, ValueError)
    with pytest.raises(ValueError, match="uint8 RGB"):
        detect_landmarks(np.zeros((10, 10), np.uint8))


def test_preload_models_caches():
    from engine.landmarks import _detect, preload_models

    preload_models()
    assert _detect._shape_predictor() is _detect._shape_predictor()
    assert _detect._hog_detector.cache_info().currsize == 1


def test_saved_detector_finds_what_dlibs_built_in_one_finds(real_photo, tmp_path, monkeypatch):
    import dlib

    from engine.landmarks import _detect

    monkeypatch.setenv("FACEFIT_CACHE_DIR", str(tmp_path))
    _detect._hog_detector.cache_clear()
    try:
        first = _detect._hog_detector()                    # built, then saved
        assert list(tmp_path.glob("frontal_face_detector-dlib*.svm"))
        _detect._hog_detector.cache_clear()
        saved = _detect._hog_detector()                    # read back from the saved copy
    finally:
        _detect._hog_detector.cache_clear()
    image = real_photo[0]
    built_in = dlib.get_frontal_face_detector()
    for detector in (first, saved):
        for upsample in (0, 1):
            rects, scores, kinds = detector.run(image, upsample, 0.0)
            want = built_in.run(image, upsample, 0.0)
            assert [(r.left(), r.top(), r.right(), r.bottom()) for r in rects] == \
                [(r.left(), r.top(), r.right(), r.bottom()) for r in want[0]]
            assert list(scores) == list(want[1]) and list(kinds) == list(want[2])


def test_prefetched_landmarks_are_the_ones_found_here(real_photo):
    from engine.landmarks import _detect

    image = real_photo[0]
    here = _detect._detect_here(image, True).points
    _detect.discard_prefetches()
    assert _detect.prefetch_landmarks(image)
    other = np.ascontiguousarray(image[::-1])
    assert _detect._claim_prefetch(other, True) is None            # another photo: not this prefetch
    job = _detect._PREFETCHES[0]
    assert np.array_equal(detect_landmarks(image.copy()), here)   # the child's answer, bit for bit
    assert job.reply is not None and job not in _detect._PREFETCHES
    assert _detect.prefetch_landmarks(np.full((256, 256, 3), 128, np.uint8))
    with pytest.raises(NoFaceError, match="no face found in the 256x256 photo"):
        detect_landmarks(np.full((256, 256, 3), 128, np.uint8))


def test_a_child_that_reads_the_photo_itself_is_taken_for_that_photo_only(shared):
    import subprocess

    from engine.landmarks import _detect

    path = shared / "data" / "photos" / "superviseddescent_lfpw" / "image_0001.png"
    image = load_image(path)
    here = _detect._detect_here(image, True).points
    _detect.discard_prefetches()
    child = subprocess.Popen(_detect.child_command("prefetch_file_child") + [str(path), "none"],
                             stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=_detect.child_environment())
    _detect.adopt_prefetch(child)
    flipped = np.ascontiguousarray(image[:, ::-1])
    assert _detect._claim_prefetch(flipped, True) is None          # other pixels: the digest differs
    assert np.array_equal(detect_landmarks(image.copy()), here)
    assert not _detect._PREFETCHES


def _same_detection(a, b) -> None:
    assert a.count == b.count and a.detector == b.detector
    for name in ("points", "boxes", "scores"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name


def test_detect_face_counts_two_faces_and_gives_the_larger_ones_box(two_faces):
    from engine.landmarks import detect_face

    found = detect_face(two_faces["image"])
    alone = detect_face(two_faces["single"])
    assert found.count == 2 and found.boxes.shape == (2, 4) and found.scores.shape == (2,)
    assert found.detector == "hog" and np.all(found.scores > 0)
    # the larger face (left) is the one used, at its place in its own photo; the other is right of the seam
    np.testing.assert_allclose(found.box, alone.box, atol=2)
    assert found.boxes[1][0] >= two_faces["split"] - 2 and found.box[2] < two_faces["split"]
    widths = found.boxes[:, 2] - found.boxes[:, 0]
    assert widths[0] > 1.4 * widths[1]
    assert np.array_equal(detect_landmarks(two_faces["image"]), found.points)
    iod = np.linalg.norm(two_faces["pts"][36] - two_faces["pts"][45])
    assert (np.linalg.norm(found.points - two_faces["pts"], axis=1) / iod).mean() < 0.05   # the larger face's
    assert alone.count == 1 and np.array_equal(alone.boxes[0], alone.box)


def test_a_detection_on_the_fitted_faces_landmarks_is_not_a_second_face(shared):
    # dev face_11_frontal: dlib's HOG also fires (score 0.07) on a box over the jaw and the clutter beside it
    from engine.landmarks import detect_face, detect_faces

    image = load_image(shared / "data" / "benchmark" / "dev" / "face_11_frontal.jpg")
    raw = detect_faces(image)
    found = detect_face(image)
    assert len(raw) == 2 and found.count == 1
    np.testing.assert_array_equal(found.box, raw[0]["box"])


def test_both_prefetch_children_report_the_faces_found_here(two_faces):
    import subprocess

    from engine.landmarks import _detect, detect_face

    image = two_faces["image"]
    here = _detect._detect_here(image, True)
    assert here.count == 2
    _detect.discard_prefetches()
    assert _detect.prefetch_landmarks(image)                       # the pixels sent to the child
    _same_detection(detect_face(image.copy()), here)
    assert not _detect._PREFETCHES
    child = subprocess.Popen(_detect.child_command("prefetch_file_child") + [str(two_faces["path"]), "none"],
                             stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=_detect.child_environment())
    _detect.adopt_prefetch(child)                                  # the child reads the PNG itself
    assert _detect._PREFETCHES
    _same_detection(detect_face(load_image(two_faces["path"])), here)
    assert not _detect._PREFETCHES

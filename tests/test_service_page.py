"""The web page and /docs in a real browser: Debian's headless chromium through chromedriver (Selenium).

One deployment for the module (private Redis, ``facefit serve``, one ``facefit worker``, API keys on,
the synthetic test model); the browser may resolve no host but 127.0.0.1, so anything the pages
tried to load from the internet would fail and show in the console. Without chromium the tests
skip on a developer machine and fail in CI (``CI`` or ``FACEFIT_REQUIRE_BROWSER``, set by .ci/run).
"""

from __future__ import annotations

import io
import os
import time

import httpx
import numpy as np
import pytest

from engine.model import synthetic_model
from service.routes.page import DOCS_ASSETS, PAGE_ASSETS, missing_assets
from service.testing import ServiceStack, chromium_driver, wait_for

pytestmark = [pytest.mark.slow, pytest.mark.browser]

KEY = "page-test-key-5f2c9a"
BACKGROUND = np.array([0x1D, 0x21, 0x27])  # the viewer's clear colour (page.js)


@pytest.fixture(scope="module")
def driver():
    try:
        d = chromium_driver(offline=True)
    except RuntimeError as exc:
        if os.environ.get("CI") or os.environ.get("FACEFIT_REQUIRE_BROWSER"):
            pytest.fail(str(exc))
        pytest.skip(str(exc))
    yield d
    d.quit()


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    missing = missing_assets(PAGE_ASSETS + DOCS_ASSETS)
    assert not missing, f"the page's npm assets are missing ({missing}): run `make setup`"
    folder = tmp_path_factory.mktemp("models")
    synthetic_model(n_expression=3).save(folder / "default.npz")   # an expression space: mesh.glb's morph targets
    with ServiceStack(folder, workers=1, env={"FACEFIT_API_KEYS": KEY}) as s:
        yield s


@pytest.fixture(scope="module")
def dev(shared):
    return shared / "data" / "benchmark" / "dev"


def viewer_pixels(driver) -> np.ndarray:
    """The #viewer element's pixels, cut from a screenshot of the page."""
    from PIL import Image

    el = driver.find_element("id", "viewer")
    shot = np.asarray(Image.open(io.BytesIO(driver.get_screenshot_as_png())).convert("RGB"))
    r = el.rect
    x, y, w, h = (int(round(r[k])) for k in ("x", "y", "width", "height"))
    return shot[y + 2:y + h - 2, x + 2:x + w - 2].astype(int)


def drawn_fraction(pixels: np.ndarray) -> float:
    """Share of pixels that differ clearly from the viewer's background."""
    return float((np.abs(pixels - BACKGROUND).max(axis=2) > 40).mean())


def status_text(driver) -> str:
    return driver.find_element("id", "status").text.strip()


def wait_over(driver, timeout: float) -> str:
    return wait_for(lambda: (lambda t: t if t.endswith(("succeeded", "failed")) else None)(status_text(driver)),
                    timeout, 0.25, "the page's #status to end in succeeded or failed")


def severe(logs) -> list[dict]:
    return [e for e in logs if e.get("level") == "SEVERE"]


def test_fit_through_the_page(driver, stack, dev):
    driver.get(stack.url + "/")
    wait_for(lambda: status_text(driver) == "choose a photo", 20, what="the page's script to start")
    assert driver.find_element("id", "key-box").is_displayed()  # the service has keys: the page asks first
    assert driver.find_element("id", "photo").get_attribute("multiple") is not None
    assert {"image/heic", ".heic", "image/avif"} <= set(driver.find_element("id", "photo").get_attribute("accept").split(","))
    assert drawn_fraction(viewer_pixels(driver)) < 0.01  # the empty view reads as blank: the check can fail

    driver.find_element("id", "apikey").send_keys(KEY)
    driver.find_element("id", "photo").send_keys(str(dev / "face_00_frontal.jpg"))
    driver.find_element("id", "landmarks").send_keys(str(dev / "face_00_frontal.pts"))
    driver.execute_script("document.querySelector('details').open = true")
    driver.find_element("id", "population").send_keys("16")
    driver.find_element("id", "generations").send_keys("10")
    driver.find_element("id", "submit").click()
    seen = set()
    t0 = time.monotonic()
    while time.monotonic() - t0 < 120 and not status_text(driver).endswith(("succeeded", "failed")):
        seen.add(status_text(driver).split(" ")[0])
        time.sleep(0.1)
    final = wait_over(driver, 5)
    problem = driver.find_element("id", "problem").text
    assert final == "succeeded", f"{final}: {problem}\n{stack.logs()}"
    assert seen & {"queued", "running", "uploading"}, seen  # the page showed the fit's progress
    assert float(driver.find_element("id", "progress").get_attribute("value")) == 1.0

    time.sleep(0.5)  # a few animation frames
    pixels = viewer_pixels(driver)
    drawn = drawn_fraction(pixels)
    face = pixels[np.abs(pixels - BACKGROUND).max(axis=2) > 40]
    assert drawn > 0.05, f"the 3D view looks blank: {drawn:.1%} of its pixels differ from the background"
    assert face.std(axis=0).max() > 8, "the face is drawn in one flat colour: no shading or texture"

    assert driver.execute_script("return document.getElementById('overlay').naturalWidth") > 0
    links = driver.find_elements("css selector", "#downloads a")
    assert [a.get_attribute("download").split("-", 1)[1] for a in links] == ["mesh.glb", "report.json", "overlay.png",
                                                                         "neutral.glb"]   # for one photo too
    errors = severe(driver.get_log("browser"))
    assert not errors, errors

    # the expression sliders: the synthetic model names a jaw component only, so only that slider shows
    from selenium.webdriver.common.keys import Keys

    assert driver.find_element("id", "expression").is_displayed()
    shown = {c: driver.find_element("id", f"slider-{c}").is_displayed() for c in ("smile", "jaw", "brows")}
    assert shown == {"smile": False, "jaw": True, "brows": False}, shown
    fitted = driver.execute_script("return window.facefit.influences")
    assert len(fitted) == 3
    before = viewer_pixels(driver)
    driver.find_element("id", "slider-jaw").send_keys(Keys.END)          # the jaw wide open: +1 on its component
    moved = driver.execute_script("return window.facefit.influences")
    np.testing.assert_allclose(moved, [fitted[0] + 1.0, fitted[1], fitted[2]], atol=1e-6)
    time.sleep(0.5)
    changed = float((np.abs(viewer_pixels(driver) - before).max(axis=2) > 24).mean())
    assert changed > 0.01, f"the render did not change with the jaw: {changed:.2%} of the pixels"
    driver.find_element("id", "as-fitted").click()
    np.testing.assert_allclose(driver.execute_script("return window.facefit.influences"), fitted, atol=1e-6)

    # erase: the page empties, and the service forgets the fit
    job_id = links[0].get_attribute("download").split("-", 1)[0]
    driver.find_element("id", "erase").click()
    wait_for(lambda: status_text(driver) == "erased from the server", 20, what="the erase to finish")
    r = httpx.get(f"{stack.url}/v1/fits/{job_id}", headers={"Authorization": f"Bearer {KEY}"})
    assert r.status_code == 404, r.text
    assert not driver.find_element("id", "result").is_displayed()


def test_refused_uploads_show_the_problem_detail(driver, stack, dev):
    # self-contained: the key is typed here (a key remembered from an earlier test's tab is not relied on)
    driver.get(stack.url + "/")
    wait_for(lambda: status_text(driver) == "choose a photo", 20, what="the page's script to start")
    key = driver.find_element("id", "apikey")
    key.clear()
    key.send_keys(KEY)
    # a photo that is not an image (a .pts file chosen as the photo): the service's 422, shown by the page
    driver.find_element("id", "photo").send_keys(str(dev / "face_00_frontal.pts"))
    assert len(driver.find_elements("css selector", "#chosen li")) == 1
    driver.find_element("id", "submit").click()
    assert wait_over(driver, 30).endswith("failed")
    assert "not a JPEG, PNG, WebP, HEIC/HEIF or AVIF image" in driver.find_element("id", "problem-detail").text
    # the key is remembered for this tab: a reload offers it again
    driver.refresh()
    wait_for(lambda: status_text(driver) == "choose a photo", 20, what="the page's script to start again")
    key = driver.find_element("id", "apikey")
    assert key.get_attribute("value") == KEY
    # a wrong key: the service's 401 problem, and the key field stays offered
    driver.find_element("id", "photo").send_keys(str(dev / "face_00_frontal.jpg"))
    key.clear()
    key.send_keys("not-the-key")
    driver.find_element("id", "submit").click()
    wait_for(lambda: "401" in status_text(driver), 30, what="the 401 to show")
    assert "API key" in driver.find_element("id", "problem").text
    assert driver.find_element("id", "key-box").is_displayed()


def test_several_photos_with_their_landmarks_through_the_page(driver, stack, dev, tmp_path):
    driver.get(stack.url + "/")
    driver.execute_script("sessionStorage.clear()")    # an earlier test left a wrong key there on purpose
    driver.get(stack.url + "/")
    driver.get_log("browser")                          # ... and its 401s in the log
    wait_for(lambda: status_text(driver) == "choose a photo", 20, what="the page's script to start")
    key = driver.find_element("id", "apikey")
    key.clear()
    key.send_keys(KEY)
    names = ("face_00_frontal", "face_00_turned")
    driver.find_element("id", "photo").send_keys("\n".join(str(dev / f"{n}.jpg") for n in names))
    # more landmark files than photos, not named like them: the page refuses before uploading
    strays = []
    for k in range(3):
        strays.append(tmp_path / f"other_{k}.pts")
        strays[-1].write_bytes((dev / f"{names[0]}.pts").read_bytes())
    driver.find_element("id", "landmarks").send_keys("\n".join(map(str, strays)))
    driver.find_element("id", "submit").click()
    wait_for(lambda: driver.find_element("id", "problem").is_displayed(), 10, what="the page's own problem")
    assert "3 landmark files for 2 photo(s)" in driver.find_element("id", "problem-detail").text
    assert status_text(driver) == "ready to fit"        # nothing was sent

    # chosen in the other order: each photo gets the file named like it, not the one at its place
    driver.find_element("id", "landmarks").clear()
    driver.find_element("id", "landmarks").send_keys("\n".join(str(dev / f"{n}.pts") for n in reversed(names)))
    items = [li.text for li in driver.find_elements("css selector", "#chosen li")]
    assert [i.split(" (")[0] for i in items] == [f"{n}.jpg" for n in names], items
    assert [f"landmarks {n}.pts" in i for n, i in zip(names, items)] == [True, True], items
    driver.find_element("id", "same-moment").click()      # one instant: one expression for both
    driver.find_element("id", "keep-all-photos").click()  # neither left out, whatever the check would say
    driver.execute_script("document.querySelector('details').open = true")
    for name, value in (("population", "16"), ("generations", "4")):
        driver.find_element("id", name).clear()
        driver.find_element("id", name).send_keys(value)
    driver.find_element("id", "submit").click()
    final = wait_over(driver, 180)
    assert final == "succeeded", f"{final}: {driver.find_element('id', 'problem').text}\n{stack.logs()}"
    assert len(driver.find_elements("css selector", "#more-overlays img")) == 1     # photo 2's overlay
    job_id = driver.find_elements("css selector", "#downloads a")[0].get_attribute("download").split("-", 1)[0]
    auth = {"Authorization": f"Bearer {KEY}"}
    doc = httpx.get(f"{stack.url}/v1/fits/{job_id}/report.json", headers=auth, timeout=10).json()
    from engine.io import read_pts

    assert doc["options"]["same_moment"] is True and doc["options"]["identity_check"] is False
    assert [p["identity"]["decision"] for p in doc["photos"]] == ["not_checked", "not_checked"]
    for n, photo in zip(names, doc["photos"]):     # the fit used each photo's own landmarks
        assert photo["landmarks2d"]["source"] == "given"
        np.testing.assert_allclose(photo["landmarks2d"]["input"], read_pts(dev / f"{n}.pts"), atol=1e-6)
    assert not severe(driver.get_log("browser"))
    httpx.delete(f"{stack.url}/v1/fits/{job_id}", headers=auth, timeout=10)


def test_a_photo_with_two_faces_shows_the_warning(driver, stack, two_faces):
    driver.get(stack.url + "/")
    # "choose a photo" is also the page's text before its script ran: wait for the key field it shows
    key = wait_for(lambda: (lambda k: k if k.is_displayed() else None)(driver.find_element("id", "apikey")), 20,
                   what="the page's script to offer the key field")
    key.clear()
    key.send_keys(KEY)
    driver.find_element("id", "photo").send_keys(str(two_faces["path"]))     # no landmarks: detected
    driver.execute_script("document.querySelector('details').open = true")
    for name, value in (("population", "8"), ("generations", "2")):
        driver.find_element("id", name).clear()
        driver.find_element("id", name).send_keys(value)
    driver.find_element("id", "submit").click()
    final = wait_over(driver, 120)
    assert final == "succeeded", f"{final}: {driver.find_element('id', 'problem').text}\n{stack.logs()}"
    warning = driver.find_element("id", "warnings")
    assert warning.is_displayed()
    assert warning.text.startswith("photo 1: 2 faces found; fitted the largest, box ["), warning.text
    job_id = driver.find_elements("css selector", "#downloads a")[0].get_attribute("download").split("-", 1)[0]
    auth = {"Authorization": f"Bearer {KEY}"}
    doc = httpx.get(f"{stack.url}/v1/fits/{job_id}/report.json", headers=auth, timeout=10).json()
    assert warning.text == " ".join(doc["warnings"]) and doc["photos"][0]["faces"]["count"] == 2
    httpx.delete(f"{stack.url}/v1/fits/{job_id}", headers=auth, timeout=10)
    # the next fit, of one face, hides the warning again
    driver.find_element("id", "photo").clear()                              # a file input adds to its list
    driver.find_element("id", "photo").send_keys(str(two_faces["single_path"]))
    assert len(driver.find_elements("css selector", "#chosen li")) == 1
    driver.find_element("id", "submit").click()
    wait_for(lambda: not driver.find_element("id", "warnings").is_displayed(), 20, what="the old warning to go")
    assert wait_over(driver, 120) == "succeeded"
    assert not driver.find_element("id", "warnings").is_displayed()
    assert not severe(driver.get_log("browser"))
    job_id = driver.find_elements("css selector", "#downloads a")[0].get_attribute("download").split("-", 1)[0]
    httpx.delete(f"{stack.url}/v1/fits/{job_id}", headers=auth, timeout=10)


def test_a_failed_fit_shows_its_reason(driver, stack, tmp_path):
    import cv2

    grey = tmp_path / "grey.png"
    cv2.imwrite(str(grey), np.full((128, 128, 3), 128, np.uint8))  # no face to detect
    driver.get(stack.url + "/")
    wait_for(lambda: status_text(driver) == "choose a photo", 20, what="the page's script to start")
    key = driver.find_element("id", "apikey")
    key.clear()
    key.send_keys(KEY)
    driver.find_element("id", "photo").send_keys(str(grey))
    driver.find_element("id", "submit").click()
    assert wait_over(driver, 90) == "failed"
    assert driver.find_element("id", "problem-title").text == "Cannot fit this photo"
    assert "face" in driver.find_element("id", "problem-detail").text.lower()
    assert not driver.find_element("id", "result").is_displayed()


def test_docs_render_offline(driver, stack):
    html = httpx.get(f"{stack.url}/docs").text
    assert "/static/vendor/swagger-ui/swagger-ui-bundle.js" in html and "cdn" not in html.lower()
    driver.get_log("browser")  # drop earlier pages' messages
    driver.get(stack.url + "/docs")
    ops = wait_for(lambda: driver.find_elements("css selector", ".swagger-ui .opblock"), 30,
                   what="Swagger UI to render the operations")
    assert len(ops) >= 8
    text = driver.find_element("css selector", ".swagger-ui").text
    assert "/v1/fits" in text and "facefit" in text
    assert driver.find_elements("css selector", ".swagger-ui .btn.authorize")  # the bearer scheme is offered
    errors = severe(driver.get_log("browser"))
    assert not errors, errors

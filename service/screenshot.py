"""A screenshot of the web page with a finished fit: ``python -m service.screenshot --out docs/page.png``.

Starts a private deployment (``redis-server``, ``facefit serve``, one ``facefit worker``), opens
the page in headless chromium, uploads a photo with its landmarks, waits for ``succeeded``, turns
the 3D view a little and saves the page.

By default the photo is a face rendered from :func:`engine.model.synthetic_model` (with its true
landmarks) and fitted with that model: nothing in the picture comes from ``../shared``, so it may
be committed. ``--photo``/``--landmarks``/``--model-dir`` take a real photo instead (e.g. a dev
benchmark photo with ``models/``): such a picture is built from shared data and must not be
committed.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def synthetic_photo(folder: Path) -> tuple[Path, Path, Path]:
    """A 384x384 photo of a random face of the synthetic model, its .pts landmarks, and a model folder."""
    import cv2

    from engine.io import write_pts
    from engine.model import synthetic_model
    from engine.render import Camera, Light, render

    model = synthetic_model()
    models = folder / "models"
    models.mkdir()
    model.save(models / "default.npz")
    rng = np.random.default_rng(7)
    alpha, beta = rng.normal(0, 0.6, model.n_shape), rng.normal(0, 0.6, model.n_colour)
    turn = np.deg2rad(18.0)  # a little to one side, so the 3D shape shows in the overlay
    R = np.diag([1.0, -1.0, -1.0]) @ np.array([[np.cos(turn), 0, np.sin(turn)], [0, 1, 0],
                                               [-np.sin(turn), 0, np.cos(turn)]])
    camera = Camera(R, [0.0, 0.0, 650.0], 700.0, 191.5, 191.5, 384, 384)
    vertices = model.shape(alpha)
    photo = render(vertices, np.clip(model.colour(beta), 0, 1), model.triangles, camera,
                   Light(direction=[0.3, -0.4, -1.0]), background=(0.55, 0.6, 0.66)).to_uint8()
    photo_path, pts_path = folder / "synthetic-face.png", folder / "synthetic-face.pts"
    cv2.imwrite(str(photo_path), photo[..., ::-1])
    write_pts(pts_path, camera.project(vertices[model.landmarks]))
    return photo_path, pts_path, models


def take(out: Path, photo: Path, landmarks: Path | None, model_dir: Path, fields: dict[str, str]) -> None:
    from service.testing import ServiceStack, chromium_driver, wait_for

    with ServiceStack(model_dir, workers=1) as stack:
        driver = chromium_driver(1280, 1000, offline=True)
        try:
            driver.get(stack.url + "/")
            wait_for(lambda: driver.find_element("id", "status").text == "choose a photo", 20, what="the page")
            driver.find_element("id", "photo").send_keys(str(photo))
            if landmarks is not None:
                driver.find_element("id", "landmarks").send_keys(str(landmarks))
            driver.execute_script("document.querySelector('details').open = true")
            for name, value in fields.items():
                driver.find_element("id", name).send_keys(value)
            driver.find_element("id", "submit").click()
            status = wait_for(lambda: (lambda t: t if t.endswith(("succeeded", "failed")) else None)(
                driver.find_element("id", "status").text), 300, 0.25, "the fit")
            if status != "succeeded":
                raise RuntimeError(f"the fit {status}: {driver.find_element('id', 'problem').text}\n{stack.logs()}")
            driver.execute_script("document.querySelector('details').open = false")
            # orbit a little with the mouse, as a visitor would, to show it is 3D
            from selenium.webdriver import ActionChains

            viewer = driver.find_element("id", "viewer")
            ActionChains(driver).move_to_element(viewer).click_and_hold().move_by_offset(-70, -20).release().perform()
            time.sleep(1.0)
            out.parent.mkdir(parents=True, exist_ok=True)
            driver.save_screenshot(str(out))
        finally:
            driver.quit()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="docs/page.png", help="PNG to write (default docs/page.png)")
    ap.add_argument("--photo", help="a photo instead of the synthetic face (not committable if from ../shared)")
    ap.add_argument("--landmarks", help="its .pts or JSON landmarks (default: detected)")
    ap.add_argument("--model-dir", help="models for the deployment (default: the synthetic model; with --photo: "
                                        "$FACEFIT_MODEL_DIR or models/)")
    ap.add_argument("--generations", default="120", help="GA generations of the fit (default 120)")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="facefit-shot-") as tmp:
        if args.photo:
            import os

            photo, landmarks = Path(args.photo), Path(args.landmarks) if args.landmarks else None
            model_dir = Path(args.model_dir or os.environ.get("FACEFIT_MODEL_DIR", "models"))
        else:
            photo, landmarks, model_dir = synthetic_photo(Path(tmp))
            model_dir = Path(args.model_dir) if args.model_dir else model_dir
        take(Path(args.out), photo, landmarks, model_dir.resolve(), {"generations": args.generations, "seed": "0"})
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

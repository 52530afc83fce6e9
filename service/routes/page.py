"""The web page at ``/`` and the API docs at ``/docs``, both served from files in the package.

The JavaScript libraries (three.js, Swagger UI) are copied from npm into ``service/static/vendor``
by ``make setup`` (``service/web/``); nothing is fetched from a CDN at run time, so both pages work
on an offline or intranet deployment. Without those files the pages answer 503 saying so.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, Depends, Request
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import HTMLResponse

from ..auth import KeyRing
from ..deps import get_keyring

STATIC_DIR = Path(__file__).resolve().parent.parent / "static"
VENDOR_DIR = STATIC_DIR / "vendor"
#: The files each page needs from npm (``service/web/copy_vendor.mjs`` puts them there).
PAGE_ASSETS = ("three/three.module.js", "three/addons/loaders/GLTFLoader.js",
               "three/addons/controls/OrbitControls.js")
DOCS_ASSETS = ("swagger-ui/swagger-ui-bundle.js", "swagger-ui/swagger-ui.css")

router = APIRouter(include_in_schema=False)


def missing_assets(names: tuple[str, ...]) -> list[str]:
    return [n for n in names if not (VENDOR_DIR / n).is_file()]


def _assets_missing_page(missing: list[str]) -> HTMLResponse:
    items = "".join(f"<li><code>service/static/vendor/{m}</code></li>" for m in missing)
    return HTMLResponse(f"<!doctype html><title>facefit: page assets missing</title><h1>Page assets missing</h1>"
                        f"<p>This installation lacks the JavaScript files the page needs:</p><ul>{items}</ul>"
                        f"<p>Run <code>make setup</code> (it installs them from npm).</p>", status_code=503)


@router.get("/")
def page(keys: KeyRing = Depends(get_keyring)):
    missing = missing_assets(PAGE_ASSETS)
    if missing:
        return _assets_missing_page(missing)
    html = (STATIC_DIR / "index.html").read_text(encoding="utf-8")
    # the page asks for a key up front when the service has keys, instead of after a 401
    auth = "api-key" if keys.enabled else "none"
    return HTMLResponse(html.replace("<body>", f'<body data-auth="{auth}">', 1))


@router.get("/docs")
def docs(request: Request):
    missing = missing_assets(DOCS_ASSETS)
    if missing:
        return _assets_missing_page(missing)
    return get_swagger_ui_html(openapi_url=request.app.openapi_url, title="facefit API",
                               swagger_js_url="/static/vendor/swagger-ui/swagger-ui-bundle.js",
                               swagger_css_url="/static/vendor/swagger-ui/swagger-ui.css",
                               swagger_favicon_url="/static/favicon.svg",
                               swagger_ui_parameters={"validatorUrl": None})  # no call to the online validator

"""Write the API's OpenAPI document: ``python -m service.openapi_export openapi/openapi.json``.

The document is built from the app with the documented default settings (not the environment),
so it is the same on every machine; ``tests/test_service_openapi.py`` fails when the committed
file is stale.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def openapi_document() -> dict:
    from .app import create_app
    from .settings import Settings

    return create_app(Settings.defaults()).openapi()


def render() -> str:
    return json.dumps(openapi_document(), indent=2, sort_keys=True) + "\n"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    out = Path(argv[0] if argv else "openapi/openapi.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(render())
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

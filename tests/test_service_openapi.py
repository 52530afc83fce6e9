"""openapi/openapi.json is generated from the app; this fails when the committed file is stale."""

from __future__ import annotations

import json
from pathlib import Path

from service.openapi_export import openapi_document, render

OPENAPI = Path(__file__).resolve().parent.parent / "openapi" / "openapi.json"


def test_committed_openapi_is_current():
    assert OPENAPI.exists(), "openapi/openapi.json is missing: run `make openapi`"
    assert OPENAPI.read_text() == render(), "openapi/openapi.json is stale: run `make openapi` and commit it"


def test_openapi_documents_the_api():
    doc = openapi_document()
    paths = doc["paths"]
    assert {"/v1/fits", "/v1/fits/{job_id}", "/v1/fits/{job_id}/mesh.glb", "/v1/fits/{job_id}/report.json",
            "/v1/fits/{job_id}/overlay.png", "/v1/models", "/healthz", "/readyz"} <= set(paths)
    form = paths["/v1/fits"]["post"]["requestBody"]["content"]["multipart/form-data"]["schema"]
    assert form["required"] == ["image"]
    assert form["properties"]["method"]["enum"] == ["ga", "sgd"]
    assert form["properties"]["generations"]["maximum"] == 5000
    assert "application/problem+json" in paths["/v1/fits"]["post"]["responses"]["413"]["content"]
    assert set(paths["/v1/fits/{job_id}"]) == {"get", "delete"}
    # every artefact of every fit is a download with the engine's media type (engine.output's table)
    from engine.output import MEDIA_TYPES, OUTPUT_NAMES

    assert set(OUTPUT_NAMES) == {"mesh.glb", "report.json", "overlay.png", "neutral.glb"}
    for name in OUTPUT_NAMES:
        assert set(paths[f"/v1/fits/{{job_id}}/{name}"]["get"]["responses"]["200"]["content"]) == {MEDIA_TYPES[name]}
    assert "/v1/fits/{job_id}/overlay_{index}.png" in paths
    json.dumps(doc)  # serialisable


def test_export_is_independent_of_the_environment(monkeypatch):
    before = render()
    monkeypatch.setenv("FACEFIT_MAX_GENERATIONS", "7")
    assert render() == before

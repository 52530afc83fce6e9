"""OpenAPI fragments shared by the routes: problem+json responses and the multipart form of ``POST /v1/fits``."""

from __future__ import annotations

from typing import Any

from ..errors import PROBLEM_JSON
from ..schemas import ProblemDetails

_DESCRIPTIONS = {400: "malformed request", 401: "API key missing or not valid (when the service has keys)",
                 404: "unknown job id (or expired, erased, or another key's)", 409: "not finished / not cancellable",
                 413: "upload larger than FACEFIT_MAX_UPLOAD_BYTES", 415: "not a JPEG, PNG, WebP, HEIC/HEIF or AVIF image",
                 422: "invalid image, landmarks or fields",
                 429: "this API key has FACEFIT_MAX_ACTIVE_FITS_PER_KEY fits queued or running",
                 503: "Redis unavailable or queue full"}


def problem_responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    return {code: {"model": ProblemDetails, "content": {PROBLEM_JSON: {}}, "description": _DESCRIPTIONS.get(code, "error")}
            for code in codes}


def multipart_schema(params_model, max_photos: int = 8) -> dict[str, Any]:
    schema = params_model.model_json_schema()
    props = {
        "image": {"type": "array", "minItems": 1, "maxItems": max_photos,
                  "items": {"type": "string", "format": "binary"},
                  "description": f"the photo: JPEG, PNG, WebP, HEIC/HEIF (an iPhone's default) or AVIF (content is "
                  f"sniffed, the file name is ignored); the orientation is honoured (a JPEG's EXIF tag, a HEIC's or "
                  f"AVIF's irot/imir), and the EXIF focal length is read from all three. 1 to {max_photos} 'image' parts (FACEFIT_MAX_PHOTOS) are several "
                  "photos of one person, one fit: one identity, per photo its own pose, light and expression; "
                  "results mesh.glb, neutral.glb, report.json, overlay.png (photo 1), overlay_2.png, …. Every per-photo limit applies "
                  "to each"},
        "landmarks": {"type": "array", "items": {"type": "string", "format": "binary"},
                      "description": "optional: an iBUG .pts file (1-based "
                      "pixels) or a JSON array of 68 [x, y] (0-based pixels), as a file or a text field; "
                      "'detect' (the default when left out) finds them in the photo, 'none' fits the "
                      "photo alone (no landmark term). With several photos: none, or one part per 'image' "
                      "part in the same order"},
    }
    for name, prop in schema["properties"].items():
        prop = {k: v for k, v in prop.items() if k != "title"}
        if "anyOf" in prop:  # Optional[int] → int (a form field is simply left out when unset)
            options = [o for o in prop.pop("anyOf") if o.get("type") != "null"]
            prop.update(options[0])
        props[name] = prop
    return {"requestBody": {"required": True, "content": {"multipart/form-data": {"schema": {
        "type": "object", "required": ["image"], "properties": props}}}}}

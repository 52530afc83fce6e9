"""Request body limit enforced while the body is read (pure ASGI, so nothing is spooled first).

Starlette's multipart parser would happily write an unbounded upload to a temporary file before
the endpoint sees it. This middleware refuses a declared ``Content-Length`` over the limit
before reading a byte, and otherwise counts the bytes as they arrive and aborts the read (→ 413)
as soon as the count passes the limit, whether or not the client declared a length.
"""

from __future__ import annotations

import json

from .errors import PROBLEM_JSON, Problem

#: What a multipart body may carry besides the image: boundaries, part headers, landmarks, fields.
FORM_OVERHEAD_BYTES = 256 * 1024


class UploadTooLarge(Problem):
    def __init__(self, max_bytes: int):
        from .inputs import _too_large

        p = _too_large(max_bytes)
        super().__init__(p.status, p.slug, p.title, p.detail, **p.extra)


class BodyLimitMiddleware:
    """Limit the body of ``POST``/``PUT``/``PATCH`` requests to ``max_body_bytes``."""

    def __init__(self, app, max_body_bytes: int, max_upload_bytes: int):
        self.app = app
        self.max_body_bytes = max_body_bytes
        self.max_upload_bytes = max_upload_bytes  # the figure the client is told about

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or scope["method"] not in ("POST", "PUT", "PATCH"):
            await self.app(scope, receive, send)
            return
        declared = None
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    declared = None
                break
        if declared is not None and declared > self.max_body_bytes:
            await self._refuse(scope, send)
            return
        received = 0

        async def limited_receive():
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_body_bytes:
                    raise UploadTooLarge(self.max_upload_bytes)
            return message

        await self.app(scope, limited_receive, send)

    async def _refuse(self, scope, send):
        body = json.dumps(UploadTooLarge(self.max_upload_bytes).body(scope.get("path", ""))).encode()
        await send({"type": "http.response.start", "status": 413,
                    "headers": [(b"content-type", PROBLEM_JSON.encode()), (b"content-length", str(len(body)).encode()),
                                (b"connection", b"close")]})
        await send({"type": "http.response.body", "body": body})

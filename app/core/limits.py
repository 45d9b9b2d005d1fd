"""Request-body size limits, enforced before and while the body is read.

:class:`BodyLimitMiddleware` answers 413 (problem+json) at once when ``Content-Length`` exceeds
the limit, and, for bodies without a length (chunked) or lying about it, counts the bytes as
they stream in and stops with 413 as soon as the limit is passed: an oversized body is never
buffered whole, let alone parsed. Uploads (``POST`` to a path in ``upload_paths``) get
``max_upload_bytes``; every other request ``max_body_bytes``.
"""

from __future__ import annotations

import json
from collections.abc import Sequence

from starlette.exceptions import HTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.core.errors import PROBLEM_JSON

__all__ = ["BodyLimitMiddleware"]


class BodyLimitMiddleware:
    """Pure ASGI middleware limiting request bodies (see the module docstring)."""

    def __init__(
        self,
        app: ASGIApp,
        *,
        max_body_bytes: int,
        max_upload_bytes: int,
        upload_paths: Sequence[str],
    ) -> None:
        self.app = app
        self.max_body_bytes = max_body_bytes
        self.max_upload_bytes = max_upload_bytes
        self.upload_paths = tuple(upload_paths)

    def _limit(self, scope: Scope) -> int:
        path = str(scope.get("path", ""))
        if scope.get("method") in {"POST", "PUT"} and path.rstrip("/") in self.upload_paths:
            return self.max_upload_bytes
        return self.max_body_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self._limit(scope)
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    declared = -1
                if declared > limit:
                    await _reject(scope, send, limit, declared)
                    return
        received = 0

        async def limited_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    raise HTTPException(
                        413, detail=f"request body exceeds the limit of {limit} bytes"
                    )
            return message

        await self.app(scope, limited_receive, send)


async def _reject(scope: Scope, send: Send, limit: int, declared: int) -> None:
    body = json.dumps(
        {
            "type": "https://hpinn.dev/problems/payload-too-large",
            "title": "Payload too large",
            "status": 413,
            "detail": f"Content-Length {declared} exceeds the limit of {limit} bytes",
            "instance": str(scope.get("path", "")),
            "errors": [],
        }
    ).encode()
    await send(
        {
            "type": "http.response.start",
            "status": 413,
            "headers": [
                (b"content-type", PROBLEM_JSON.encode()),
                (b"content-length", str(len(body)).encode()),
                (b"connection", b"close"),
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})

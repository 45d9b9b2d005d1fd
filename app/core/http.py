"""HTTP hygiene middleware: security headers, media types, text the database cannot store.

* :class:`SecurityHeadersMiddleware` adds ``X-Content-Type-Options: nosniff``,
  ``Referrer-Policy: no-referrer``, ``X-Frame-Options: DENY`` and
  ``Content-Security-Policy: frame-ancestors 'none'`` to every response, and
  ``Cache-Control: no-store`` to every response under ``/v1`` (created keys included); it drops
  any ``Server`` header.
* :class:`InputGuardMiddleware` answers before any route runs:

  - 422 (problem+json naming the parameter) for a NUL character in the path or in a query
    parameter, and for a ``\\u0000`` escape in a JSON body (PostgreSQL cannot store NUL in
    text; SQLite would store it silently truncated by many readers);
  - 415 for a body that is not ``application/json`` on a JSON route of the API (paths under
    ``api_prefixes``: ``/v1/``), or not ``multipart/form-data`` on an upload route
    (``upload_paths``); a route of ``binary_paths`` also takes its binary media type
    (``POST /v1/predictions:batch``: ``application/vnd.apache.arrow.stream``, whose body is
    not scanned for JSON escapes); the dashboard's HTML forms
    (``application/x-www-form-urlencoded``) and the Open Inference Protocol's ``/v2`` (JSON
    or its binary tensor form, often sent without a Content-Type by its clients) are not
    checked here.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from urllib.parse import parse_qsl

from starlette.exceptions import HTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.core.errors import FieldError, problem_response

__all__ = [
    "FieldHTTPException",
    "InputGuardMiddleware",
    "SecurityHeadersMiddleware",
    "nul_in_json",
    "secure_headers",
]

_SECURITY_HEADERS = (
    (b"x-content-type-options", b"nosniff"),
    (b"referrer-policy", b"no-referrer"),
    (b"x-frame-options", b"DENY"),
    (b"content-security-policy", b"frame-ancestors 'none'"),
)
_NO_STORE = (b"cache-control", b"no-store")
_BODY_METHODS = {"POST", "PUT", "PATCH"}
_NUL_ESCAPE = re.compile(rb"(\\+)u0000")
BINARY_PATHS = (("/v1/predictions:batch", "application/vnd.apache.arrow.stream"),)
"""POST routes that take a binary body beside JSON, and its media type."""


class FieldHTTPException(HTTPException):
    """An HTTP error raised while a request body streams in, carrying the offending fields
    (FastAPI re-raises HTTPExceptions from body reading unchanged)."""

    def __init__(self, status_code: int, detail: str, errors: Sequence[FieldError]) -> None:
        super().__init__(status_code, detail=detail)
        self.errors = tuple(errors)


class SecurityHeadersMiddleware:
    """Pure ASGI middleware adding the security headers (module docstring)."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        api = str(scope.get("path", "")).startswith("/v1")

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                message = {**message, "headers": secure_headers(message.get("headers", []), api)}
            await send(message)

        await self.app(scope, receive, send_with_headers)


def secure_headers(headers: Iterable[tuple[bytes, bytes]], api: bool) -> list[tuple[bytes, bytes]]:
    """A response's headers as :class:`SecurityHeadersMiddleware` sends them (``api``: a path
    under ``/v1``, which also gets ``Cache-Control: no-store``)."""
    drop = {b"server", b"cache-control"} if api else {b"server"}
    out = [(k, v) for k, v in headers if k.lower() not in drop]
    present = {k.lower() for k, _ in out}
    out += [h for h in _SECURITY_HEADERS if h[0] not in present]
    if api:
        out.append(_NO_STORE)
    return out


def _media_type(scope: Scope) -> str | None:
    for name, value in scope.get("headers", ()):
        if name == b"content-type":
            return value.decode("latin-1").split(";", 1)[0].strip().lower()
    return None


def _has_body(scope: Scope) -> bool:
    for name, value in scope.get("headers", ()):
        if name == b"content-length":
            return value.strip() not in {b"0", b""}
        if name == b"transfer-encoding":
            return True
    return False


def _nul_parameter(scope: Scope) -> str | None:
    """The name of the path or query parameter holding a NUL character, if any."""
    path = str(scope.get("path", ""))
    if "\x00" in path:
        return "path"
    query = scope.get("query_string", b"").decode("latin-1")
    if "%00" in query or "\x00" in query:
        for key, value in parse_qsl(query, keep_blank_values=True):
            if "\x00" in key or "\x00" in value:
                return f"query.{key.replace(chr(0), '')}"
        return "query"
    return None


def nul_in_json(data: bytes) -> bool:
    """True when ``data`` (JSON text) holds a ``\\u0000`` escape (an odd run of backslashes
    before ``u0000``; ``\\\\u0000`` is a backslash followed by text)."""
    if b"u0000" not in data:  # the common case, without the regular expression's scan
        return False
    return any(len(m.group(1)) % 2 == 1 for m in _NUL_ESCAPE.finditer(data))


class InputGuardMiddleware:
    """Pure ASGI middleware refusing NUL characters and wrong media types (module docstring).

    Args:
        app: the wrapped application.
        upload_paths: POST targets that take ``multipart/form-data``; every other API request
            with a body takes ``application/json``.
        api_prefixes: path prefixes of the JSON API whose media type is checked.
        binary_paths: (path, media type) of POST routes that take a binary body beside JSON.
    """

    def __init__(
        self,
        app: ASGIApp,
        *,
        upload_paths: Sequence[str],
        api_prefixes: Sequence[str] = ("/v1/",),
        binary_paths: Sequence[tuple[str, str]] = BINARY_PATHS,
    ) -> None:
        self.app = app
        self.binary_paths = dict(binary_paths)
        self.upload_paths = tuple(upload_paths)
        self.api_prefixes = tuple(api_prefixes)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        instance = str(scope.get("path", "")).replace("\x00", "")
        where = _nul_parameter(scope)
        if where is not None:
            detail = f"{where} holds a NUL character (\\u0000); remove it"
            response = problem_response(
                status=422,
                title="Invalid input",
                detail=detail,
                instance=instance,
                slug="invalid-input",
                errors=[FieldError(where, detail)],
            )
            await response(scope, receive, send)
            return
        method = str(scope.get("method", "GET"))
        path = str(scope.get("path", ""))
        if (
            method not in _BODY_METHODS
            or not _has_body(scope)
            or not path.startswith(self.api_prefixes)
        ):
            await self.app(scope, receive, send)
            return
        media = _media_type(scope)
        upload = str(scope.get("path", "")).rstrip("/") in self.upload_paths and method == "POST"
        wanted = "multipart/form-data" if upload else "application/json"
        binary = self.binary_paths.get(path.rstrip("/")) if method == "POST" else None
        if binary is not None and media == binary:
            await self.app(scope, receive, send)
            return
        if media != wanted and not (not upload and media is not None and media.endswith("+json")):
            also = f" or {binary}" if binary is not None else ""
            detail = f"send the body as {wanted}{also} (Content-Type: {media or 'none'})"
            response = problem_response(
                status=415,
                title="Unsupported media type",
                detail=detail,
                instance=instance,
                slug="unsupported-media-type",
                errors=[FieldError("header.content-type", detail)],
            )
            await response(scope, receive, send)
            return
        if upload:
            await self.app(scope, receive, send)
            return
        tail = b""

        async def guarded_receive() -> Message:
            nonlocal tail
            message = await receive()
            if message["type"] == "http.request":
                chunk = message.get("body", b"")
                if nul_in_json(tail + chunk):
                    detail = "the JSON body holds a NUL character (\\u0000) in a string; remove it"
                    raise FieldHTTPException(422, detail, [FieldError("body", detail)])
                tail = (tail + chunk)[-64:]
            return message

        await self.app(scope, guarded_receive, send)

"""Service errors and their one mapping to RFC 9457 ``application/problem+json``.

One module (over 400 lines): the exception tree and its handlers are the one place errors map
to HTTP; splitting them would put the mapping in two places.

Exception tree (raise these from service functions; routers never build error responses)::

    ServiceError                 500  base; carries detail and errors
    ├── InvalidInput             422  names the offending field (``field``)
    ├── NotFound                 404
    ├── Conflict                 409
    ├── PayloadTooLarge          413
    ├── Unauthorized             401  (adds ``WWW-Authenticate: Bearer``)
    ├── Forbidden                403
    ├── Overloaded               429  the work queue is full (adds ``Retry-After``)
    └── ServiceUnavailable       503
        └── DeadlineExceeded     503  a prediction missed its deadline (adds ``Retry-After``)

Every problem document has ``type, title, status, detail, instance`` and ``errors``, a list of
``{field, message}`` (empty when no single field is at fault). Request validation errors of
FastAPI/pydantic become 422 problems whose ``field`` is the dotted path into the body, e.g.
``windows[2].psi[5]``; unmatched routes and wrong methods become 404/405 problems (405 with
``Allow`` listing every method of the path); a database that cannot be reached (connection
refused or lost, pool exhausted, SQLite locked) becomes 503 with ``Retry-After``; a value the
database refuses (out of its integer range) 422; anything else becomes a 500 problem without
internals (the traceback is logged), answered by :class:`CatchAllMiddleware` so that the
connection stays open (Starlette's server-error layer would re-raise and make the server drop
a keep-alive connection).

Under ``/v2`` (the Open Inference Protocol) the same errors keep their status but the body is
the protocol's ``{"error": "<detail>"}`` (``application/json``), and invalid input is 400.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy.exc import (
    DataError,
    DBAPIError,
    InterfaceError,
    OperationalError,
    StatementError,
)
from sqlalchemy.exc import TimeoutError as PoolTimeoutError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import compile_path
from starlette.types import ASGIApp, Message, Receive, Scope, Send

__all__ = [
    "DATABASE_RETRY_AFTER_S",
    "PROBLEM_JSON",
    "CatchAllMiddleware",
    "Conflict",
    "DeadlineExceeded",
    "FieldError",
    "Forbidden",
    "InvalidInput",
    "NotFound",
    "Overloaded",
    "PayloadTooLarge",
    "ServiceError",
    "ServiceUnavailable",
    "Unauthorized",
    "document_problem_responses",
    "error_response",
    "install_error_handlers",
    "problem_response",
    "problem_responses",
]

PROBLEM_JSON = "application/problem+json"
_TYPE_BASE = "https://hpinn.dev/problems/"
_log = logging.getLogger("hpinn.service.errors")
DATABASE_RETRY_AFTER_S = 5
"""``Retry-After`` (s) of a 503 answered while the database cannot be reached."""


@dataclass(frozen=True)
class FieldError:
    """One offending field: ``field`` is a dotted path (``windows[0].psi[3]``)."""

    field: str
    message: str


class ServiceError(Exception):
    """Base of every error the service reports to its callers."""

    status: ClassVar[int] = 500
    title: ClassVar[str] = "Internal error"
    slug: ClassVar[str] = "internal"

    def __init__(self, detail: str, *, errors: Sequence[FieldError] = ()) -> None:
        super().__init__(detail)
        self.detail = detail
        self.errors: tuple[FieldError, ...] = tuple(errors)


class InvalidInput(ServiceError):  # noqa: N818 (names fixed by the service contract)
    """The request is well-formed JSON but a value is wrong; ``field`` names it."""

    status = 422
    title = "Invalid input"
    slug = "invalid-input"

    def __init__(self, field: str, detail: str, *, errors: Sequence[FieldError] = ()) -> None:
        super().__init__(detail, errors=errors or (FieldError(field, detail),))
        self.field = field


class NotFound(ServiceError):  # noqa: N818 (names fixed by the service contract)
    status = 404
    title = "Not found"
    slug = "not-found"


class Conflict(ServiceError):  # noqa: N818 (names fixed by the service contract)
    status = 409
    title = "Conflict"
    slug = "conflict"


class PayloadTooLarge(ServiceError):  # noqa: N818 (names fixed by the service contract)
    status = 413
    title = "Payload too large"
    slug = "payload-too-large"


class Unauthorized(ServiceError):  # noqa: N818 (names fixed by the service contract)
    status = 401
    title = "Unauthorized"
    slug = "unauthorized"


class Forbidden(ServiceError):  # noqa: N818 (names fixed by the service contract)
    status = 403
    title = "Forbidden"
    slug = "forbidden"


class ServiceUnavailable(ServiceError):  # noqa: N818 (names fixed by the service contract)
    status = 503
    title = "Service unavailable"
    slug = "unavailable"


class Overloaded(ServiceError):  # noqa: N818 (names fixed by the service contract)
    """Load shedding: the model's work queue is full; retry after ``retry_after`` seconds."""

    status = 429
    title = "Too many requests"
    slug = "overloaded"

    def __init__(self, detail: str, *, retry_after: int) -> None:
        super().__init__(detail)
        self.retry_after = retry_after


class DeadlineExceeded(ServiceUnavailable):
    """The prediction was not done within its deadline (nothing is stored)."""

    slug = "deadline-exceeded"

    def __init__(self, detail: str, *, retry_after: int) -> None:
        super().__init__(detail)
        self.retry_after = retry_after


def problem_response(
    *,
    status: int,
    title: str,
    detail: str,
    instance: str,
    slug: str,
    errors: Sequence[FieldError] = (),
    headers: dict[str, str] | None = None,
) -> JSONResponse:
    """Build one RFC 9457 problem document."""
    body: dict[str, Any] = {
        "type": _TYPE_BASE + slug,
        "title": title,
        "status": status,
        "detail": detail,
        "instance": instance,
        "errors": [{"field": e.field, "message": e.message} for e in errors],
    }
    return JSONResponse(body, status_code=status, media_type=PROBLEM_JSON, headers=headers)


def _field_path(loc: Sequence[int | str]) -> str:
    parts = list(loc)
    if parts and parts[0] in {"body", "query", "path", "header", "cookie", "form"}:
        kind = parts.pop(0)
        if kind != "body" and parts:
            parts[0] = f"{kind}.{parts[0]}"
    out = ""
    for part in parts:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out or "body"


def _instance(request: Request) -> str:
    return request.url.path


_HTTP_TITLES = {
    400: ("Bad request", "bad-request"),
    401: ("Unauthorized", "unauthorized"),
    403: ("Forbidden", "forbidden"),
    404: ("Not found", "not-found"),
    405: ("Method not allowed", "method-not-allowed"),
    413: ("Payload too large", "payload-too-large"),
    415: ("Unsupported media type", "unsupported-media-type"),
    422: ("Invalid input", "invalid-input"),
    429: ("Too many requests", "too-many-requests"),
    503: ("Service unavailable", "unavailable"),
}


def _is_v2(request: Request) -> bool:
    """Open Inference Protocol routes answer ``{"error": ...}`` instead of problem+json."""
    return request.url.path == "/v2" or request.url.path.startswith("/v2/")


def _v2_response(status: int, detail: str, headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse({"error": detail}, status_code=status, headers=headers)


async def _service_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, ServiceError)
    headers = {"WWW-Authenticate": "Bearer"} if isinstance(exc, Unauthorized) else None
    retry_after = getattr(exc, "retry_after", None)
    if retry_after is not None:
        headers = {**(headers or {}), "Retry-After": str(int(retry_after))}
    if _is_v2(request):  # the protocol's "bad request" is 400
        return _v2_response(400 if exc.status == 422 else exc.status, exc.detail, headers)
    return problem_response(
        status=exc.status,
        title=exc.title,
        detail=exc.detail,
        instance=_instance(request),
        slug=exc.slug,
        errors=exc.errors,
        headers=headers,
    )


async def _validation_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    errors = [
        FieldError(_field_path(err.get("loc", ())), str(err.get("msg", "invalid value")))
        for err in exc.errors()
    ]
    detail = "; ".join(f"{e.field}: {e.message}" for e in errors[:5]) or "invalid request"
    if _is_v2(request):
        return _v2_response(400, detail)
    return problem_response(
        status=422,
        title="Invalid input",
        detail=detail,
        instance=_instance(request),
        slug="invalid-input",
        errors=errors,
    )


def _allowed_methods(request: Request) -> list[str]:
    """Every method the app's OpenAPI schema serves at the request's path."""
    app = request.app
    table: list[tuple[re.Pattern[str], set[str]]] | None = getattr(
        app.state, "hpinn_method_table", None
    )
    if table is None:
        table = []
        for template, item in app.openapi().get("paths", {}).items():
            regex, _, _ = compile_path(template)
            table.append((regex, {m.upper() for m in item}))
        app.state.hpinn_method_table = table
    methods: set[str] = set()
    for regex, allowed in table:
        if regex.match(request.url.path):
            methods |= allowed
    return sorted(methods)


async def _http_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, StarletteHTTPException)
    title, slug = _HTTP_TITLES.get(exc.status_code, ("HTTP error", f"http-{exc.status_code}"))
    detail = exc.detail if isinstance(exc.detail, str) else title
    headers = dict(exc.headers) if exc.headers else {}
    if exc.status_code == 405:
        allowed = _allowed_methods(request)
        if allowed:
            headers["Allow"] = ", ".join(allowed)
            detail = f"{request.method} is not allowed here; use {', '.join(allowed)}"
    if _is_v2(request):
        return _v2_response(exc.status_code, detail, headers or None)
    return problem_response(
        status=exc.status_code,
        title=title,
        detail=detail,
        instance=_instance(request),
        slug=slug,
        errors=tuple(getattr(exc, "errors", ())),
        headers=headers or None,
    )


def _is_connection_failure(exc: DBAPIError) -> bool:
    return isinstance(exc, OperationalError | InterfaceError) or exc.connection_invalidated


async def _database_error(request: Request, exc: Exception) -> JSONResponse:
    """Connection failures -> 503 with Retry-After; refused values -> 422; others -> 500."""
    if isinstance(exc, PoolTimeoutError) or (
        isinstance(exc, DBAPIError) and _is_connection_failure(exc)
    ):
        _log.warning("database unavailable on %s %s: %s", request.method, request.url.path, exc)
        if _is_v2(request):
            return _v2_response(
                503,
                "the database cannot be reached or is busy; retry shortly",
                {"Retry-After": str(DATABASE_RETRY_AFTER_S)},
            )
        return problem_response(
            status=503,
            title="Service unavailable",
            detail="the database cannot be reached or is busy; retry shortly (the service "
            "reconnects on its own)",
            instance=_instance(request),
            slug="database-unavailable",
            headers={"Retry-After": str(DATABASE_RETRY_AFTER_S)},
        )
    if isinstance(exc, DataError):
        _log.info("database refused a value on %s %s: %s", request.method, request.url.path, exc)
        return problem_response(
            status=422,
            title="Invalid input",
            detail="a value lies outside what the database stores (an integer beyond 32 bits, "
            "text with control characters); check the parameters",
            instance=_instance(request),
            slug="invalid-input",
        )
    return _internal(request, exc)


def _internal(request: Request, exc: BaseException) -> JSONResponse:
    _log.error("unhandled error on %s %s", request.method, request.url.path, exc_info=exc)
    if _is_v2(request):
        return _v2_response(500, "the server failed to handle the request; the error is logged")
    return problem_response(
        status=500,
        title="Internal error",
        detail="the server failed to handle the request; the error is logged",
        instance=_instance(request),
        slug="internal",
    )


class CatchAllMiddleware:
    """Pure ASGI middleware answering any unhandled exception with a 500 problem document
    (traceback logged) while keeping the connection: unlike Starlette's server-error layer it
    does not re-raise. Added as the innermost user middleware (around the exception layer)."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = False

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, receive, tracking_send)
        except Exception as exc:
            if started:  # the response is under way: nothing sensible can be sent any more
                _log.error("error after the response started", exc_info=exc)
                raise
            request = Request(scope)
            if isinstance(exc, DBAPIError | PoolTimeoutError):
                response = await _database_error(request, exc)
            elif isinstance(exc, OverflowError | StatementError):
                response = await _overflow_error(request, exc)
            else:
                response = _internal(request, exc)
            await response(scope, receive, send)


async def _overflow_error(request: Request, exc: Exception) -> JSONResponse:
    """An integer the database driver cannot bind (SQLite: beyond 64 bits) -> 422."""
    cause = exc.orig if isinstance(exc, StatementError) else exc
    if not isinstance(cause, OverflowError):
        return _internal(request, exc)
    return problem_response(
        status=422,
        title="Invalid input",
        detail="an integer parameter lies beyond what the database stores (32-bit ids and "
        "offsets); check the parameters",
        instance=_instance(request),
        slug="invalid-input",
    )


_PROBLEM_SCHEMA: dict[str, Any] = {
    "type": "object",
    "required": ["type", "title", "status", "detail", "instance", "errors"],
    "properties": {
        "type": {"type": "string"},
        "title": {"type": "string"},
        "status": {"type": "integer"},
        "detail": {"type": "string"},
        "instance": {"type": "string"},
        "errors": {
            "type": "array",
            "items": {
                "type": "object",
                "required": ["field", "message"],
                "properties": {"field": {"type": "string"}, "message": {"type": "string"}},
            },
        },
    },
}
_STATUS_TEXT = {
    400: "Malformed request body",
    401: "No API key, or an unknown or revoked one",
    403: "The API key lacks the scope",
    404: "Not found (the field names what)",
    405: "Method not allowed (Allow lists the methods)",
    409: "Conflict with the current state",
    413: "Body larger than the limit",
    415: "Body not of the expected media type",
    422: "Invalid input (errors[].field names the field and index)",
    429: "Too many requests; retry after Retry-After seconds",
    500: "Internal error (logged, no internals in the body)",
    503: "Unavailable: database unreachable (Retry-After) or model not loadable",
}


def problem_responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` for problem documents of ``codes`` (``application/problem+json``)."""
    return {
        code: {
            "description": _STATUS_TEXT.get(code, "Problem"),
            "content": {PROBLEM_JSON: {"schema": _PROBLEM_SCHEMA}},
        }
        for code in codes
    }


_V2_ERROR_SCHEMA: dict[str, Any] = {
    "type": "object",
    "required": ["error"],
    "properties": {"error": {"type": "string"}},
}
"""An Open Inference Protocol v2 error body."""


def _problem_codes(path: str, method: str, operation: dict[str, Any]) -> set[int]:
    codes = {422, 500, 503}
    keyed = path.startswith(("/v1", "/v2"))  # both behind the API keys
    has_body = "requestBody" in operation
    if keyed:
        codes |= {401, 403}
    if "{" in path or path.startswith("/v1/predictions") or has_body:
        codes.add(404)
    if has_body or method in {"post", "put", "patch"}:
        codes |= {400, 413, 415}
    if keyed and method in {"post", "put", "patch", "delete"}:
        codes.add(409)
    if path.startswith("/v1/predictions") and method == "post":
        codes.add(429)
    if path.startswith("/v2/") and path.endswith("/infer"):
        codes |= {400, 404, 429}
    return codes


def document_problem_responses(app: FastAPI) -> None:
    """Make the app's OpenAPI schema list the problem statuses each operation can return, as
    ``application/problem+json`` (FastAPI's own 422 ``HTTPValidationError`` entry is replaced:
    the service answers every 422 with a problem document).

    Every operation: 422, 500 and 503; under ``/v1``: 401 and 403; one with path parameters,
    a body, or under ``/v1/predictions``: 404; one with a body or a write: 400, 413, 415;
    every write under ``/v1``: 409; prediction POSTs: 429."""
    from fastapi.openapi.utils import get_openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        schema = get_openapi(
            title=app.title,
            version=app.version,
            summary=app.summary,
            description=app.description,
            routes=app.routes,
        )
        for path, item in schema.get("paths", {}).items():
            for method, operation in item.items():
                responses = operation.setdefault("responses", {})
                documented = problem_responses(*sorted(_problem_codes(path, method, operation)))
                for code, doc in documented.items():
                    if path == "/v2" or path.startswith("/v2/"):
                        # the protocol's {"error": ...}; the layers in front of the routes
                        # (body limit, NUL guard) still answer with problem documents
                        doc["content"] = {"application/json": {"schema": _V2_ERROR_SCHEMA}}
                        doc["content"][PROBLEM_JSON] = {"schema": _PROBLEM_SCHEMA}
                    responses[str(code)] = doc
        schema.get("components", {}).get("schemas", {}).pop("HTTPValidationError", None)
        schema.get("components", {}).get("schemas", {}).pop("ValidationError", None)
        app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]


_HANDLERS: dict[type[Exception], Any] = {
    ServiceError: _service_error,
    RequestValidationError: _validation_error,
    StarletteHTTPException: _http_error,
    DBAPIError: _database_error,
    PoolTimeoutError: _database_error,
    OverflowError: _overflow_error,
    StatementError: _overflow_error,
}
"""The one mapping of exceptions to responses: registered on the app
(:func:`install_error_handlers`) and used by :func:`error_response`."""


async def error_response(request: Request, exc: Exception) -> JSONResponse:
    """The response the app's handlers give ``exc`` (looked up along its class's MRO, as
    Starlette does), or the catch-all 500: for a path served outside the FastAPI stack
    (``app.predictions.fast``), so that its errors are those of the declared routes."""
    for cls in type(exc).__mro__:
        handler = _HANDLERS.get(cls)
        if handler is not None:
            response: JSONResponse = await handler(request, exc)
            return response
    return _internal(request, exc)


def install_error_handlers(app: FastAPI) -> None:
    """Register the problem+json handlers and the catch-all middleware on ``app`` (the one
    place errors are mapped). Call before adding other middleware."""
    for cls, handler in _HANDLERS.items():
        app.add_exception_handler(cls, handler)
    app.add_middleware(CatchAllMiddleware)

"""Service errors and their one mapping to RFC 9457 ``application/problem+json``.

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
``windows[2].psi[5]``; unmatched routes and wrong methods become 404/405 problems; anything
else becomes a 500 problem without internals (the traceback is logged).

Under ``/v2`` (the Open Inference Protocol) the same errors keep their status but the body is
the protocol's ``{"error": "<detail>"}`` (``application/json``), and invalid input is 400.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

__all__ = [
    "PROBLEM_JSON",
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
    "install_error_handlers",
    "problem_response",
]

PROBLEM_JSON = "application/problem+json"
_TYPE_BASE = "https://hpinn.dev/problems/"
_log = logging.getLogger("hpinn.service.errors")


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


async def _http_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, StarletteHTTPException)
    title, slug = _HTTP_TITLES.get(exc.status_code, ("HTTP error", f"http-{exc.status_code}"))
    detail = exc.detail if isinstance(exc.detail, str) else title
    if _is_v2(request):
        return _v2_response(exc.status_code, detail, dict(exc.headers) if exc.headers else None)
    return problem_response(
        status=exc.status_code,
        title=title,
        detail=detail,
        instance=_instance(request),
        slug=slug,
        headers=dict(exc.headers) if exc.headers else None,
    )


async def _unhandled_error(request: Request, exc: Exception) -> JSONResponse:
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


def install_error_handlers(app: FastAPI) -> None:
    """Register the problem+json handlers on ``app`` (the one place errors are mapped)."""
    app.add_exception_handler(ServiceError, _service_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(Exception, _unhandled_error)

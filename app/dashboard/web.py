"""Plumbing shared by the dashboard's pages: templates, the session and scope dependencies,
CSRF checks, page rendering and redirects, time-range parsing (routes in ``router`` and the
``pages_*`` modules)."""

from __future__ import annotations

import math
import urllib.parse
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated, Any

from fastapi import Depends, Form, Request
from fastapi.responses import HTMLResponse, RedirectResponse
from fastapi.templating import Jinja2Templates
from starlette.exceptions import HTTPException

from app.core.auth import Principal, authorize
from app.core.deps import SessionDep, StateDep
from app.core.errors import InvalidInput
from app.dashboard import service
from app.dashboard.sessions import BrowserSession, SessionSigner, load_secret

__all__ = [
    "AdminDep",
    "BrowserDep",
    "CsrfField",
    "SignerDep",
    "UserDep",
    "parse_range",
    "parse_time",
    "redirect",
    "render",
    "require_csrf",
    "safe_next",
    "templates",
]

templates = Jinja2Templates(directory=str(Path(__file__).parent / "templates"))


def _signer(request: Request, state: StateDep) -> SessionSigner:
    signer: SessionSigner | None = getattr(request.app.state, "dashboard_signer", None)
    if signer is None:
        signer = SessionSigner(load_secret(state.settings.data_dir))
        request.app.state.dashboard_signer = signer
    return signer


SignerDep = Annotated[SessionSigner, Depends(_signer)]


def _browser(
    request: Request, session: SessionDep, state: StateDep, signer: SignerDep
) -> BrowserSession:
    return signer.read(request, session=session, auth_enabled=state.settings.auth_enabled)


BrowserDep = Annotated[BrowserSession, Depends(_browser)]


def _user(request: Request, browser: BrowserDep) -> Principal:
    if browser.principal is None:
        target = request.url.path + (f"?{request.url.query}" if request.url.query else "")
        location = "/?" + urllib.parse.urlencode({"next": target})
        raise HTTPException(303, detail="sign in first", headers={"Location": location})
    return browser.principal


UserDep = Annotated[Principal, Depends(_user)]


def _admin(user: UserDep) -> Principal:
    return authorize(user, "admin")


AdminDep = Annotated[Principal, Depends(_admin)]
CsrfField = Annotated[str | None, Form()]


def require_csrf(signer: SessionSigner, browser: BrowserSession, token: str | None) -> None:
    if browser.fresh or not signer.check_csrf(browser.nonce, token):
        raise HTTPException(
            403, detail="the form's CSRF token is missing or stale: reload the page and retry"
        )


def render(
    request: Request,
    template: str,
    /,
    *,
    browser: BrowserSession,
    signer: SessionSigner,
    state: Any,
    status_code: int = 200,
    **context: Any,
) -> HTMLResponse:
    principal = browser.principal
    response = templates.TemplateResponse(
        request,
        template,
        {
            "principal": principal,
            "is_admin": principal is not None and principal.allows("admin"),
            "auth_enabled": state.settings.auth_enabled,
            "csrf_token": signer.csrf_token(browser.nonce),
            "flash": request.query_params.get("flash"),
            "error": request.query_params.get("error"),
            **context,
        },
        status_code=status_code,
    )
    if browser.fresh:
        key_id = principal.key_id if principal is not None else None
        signer.set_cookie(response, request, key_id=key_id, nonce=browser.nonce)
    return response


def redirect(path: str, **params: str) -> RedirectResponse:
    query = urllib.parse.urlencode({k: v for k, v in params.items() if v})
    return RedirectResponse(path + (f"?{query}" if query else ""), status_code=303)


def safe_next(value: str | None) -> str:
    if value and value.startswith("/") and not value.startswith("//") and "\\" not in value:
        return value
    return "/"


def parse_time(value: str | None, field: str) -> datetime | None:
    if not value:
        return None
    try:
        stamp = datetime.fromisoformat(value)
    except ValueError as exc:
        raise InvalidInput(field, f"{field} must be an ISO date-time, got {value!r}") from exc
    return stamp.replace(tzinfo=UTC) if stamp.tzinfo is None else stamp


def parse_range(
    name: str, start: str | None, end: str | None
) -> tuple[datetime | None, datetime | None, service.Bucket]:
    return service.time_range(
        name,
        now=datetime.now(UTC),
        start=parse_time(start, "start"),
        end=parse_time(end, "end"),
    )


def _fmt(value: Any, digits: int = 4) -> str:
    if value is None:
        return "–"
    if isinstance(value, float):
        if not math.isfinite(value):
            return "–"
        return f"{value:.{digits}g}"
    return str(value)


templates.env.filters["fmt"] = _fmt

"""Routes of the ops dashboard (server-rendered HTML; see docs/dashboard.md).

Pages: ``/`` (sign-in without a session, the overview with one), ``/dashboard/runs``,
``/dashboard/runs/{id}``, ``/dashboard/models``, ``/dashboard/jobs``, ``/dashboard/health``;
JSON for live updates under ``/dashboard/api``; assets under ``/dashboard/static`` (the
hand-written CSS/JS of this package and ``plotly.min.js`` from the installed ``plotly`` wheel:
nothing is loaded from another host).

Every page and data call needs a session (else a 303 to ``/``, no data); actions need an admin
key's session and the form's CSRF token (else 403).

This module: assets, sign-in/out, the overview and model health; the runs, models and jobs
pages are in ``pages_runs``, ``pages_models`` and ``pages_jobs`` (included below); the shared
dependencies and rendering in ``web``.
"""

from __future__ import annotations

import urllib.parse
from dataclasses import asdict
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Annotated, Any

import plotly
from fastapi import APIRouter, Form, Query, Request
from fastapi.responses import FileResponse, HTMLResponse, RedirectResponse, Response
from starlette.exceptions import HTTPException

from app.core.deps import SessionDep, StateDep
from app.core.errors import ServiceError
from app.dashboard import pages_jobs, pages_models, pages_runs, service
from app.dashboard.web import (
    BrowserDep,
    CsrfField,
    SignerDep,
    UserDep,
    parse_range,
    redirect,
    render,
    require_csrf,
    safe_next,
)
from app.jobs import service as jobs
from app.keys.service import authenticate
from app.predictions.filters import RunFilter
from app.predictions.queries import summarize
from app.registry import service as registry

__all__ = ["PLOTLY_JS", "router"]

_HERE = Path(__file__).parent
STATIC_DIR = _HERE / "static"
PLOTLY_JS = Path(plotly.__file__).parent / "package_data" / "plotly.min.js"
"""plotly.min.js as shipped inside the installed plotly wheel."""

router = APIRouter(include_in_schema=False)


# --- assets -------------------------------------------------------------------------------


@router.get("/dashboard/static/plotly.min.js")
def plotly_js() -> FileResponse:
    return FileResponse(
        PLOTLY_JS, media_type="text/javascript", headers={"Cache-Control": "max-age=86400"}
    )


@router.get("/dashboard/static/{name}")
def static_file(name: str) -> FileResponse:
    path = STATIC_DIR / name
    if name not in {p.name for p in STATIC_DIR.iterdir()}:
        raise HTTPException(404, detail=f"no static file {name!r}")
    media = "text/css" if name.endswith(".css") else "text/javascript"
    return FileResponse(path, media_type=media, headers={"Cache-Control": "max-age=300"})


@router.get("/", response_class=HTMLResponse)
def home(
    request: Request,
    session: SessionDep,
    state: StateDep,
    browser: BrowserDep,
    signer: SignerDep,
    range: str = "day",
    start: str | None = None,
    end: str | None = None,
    next: str | None = None,
) -> HTMLResponse:
    if browser.principal is None:
        return render(
            request,
            "signin.html",
            browser=browser,
            signer=signer,
            state=state,
            next=safe_next(next),
        )
    lo, hi, bucket = parse_range(range, start, end)
    filters = RunFilter(created_after=lo, created_before=hi)
    summary = summarize(session=session, filters=filters)
    series = service.time_series(session=session, filters=filters, bucket=bucket)
    return render(
        request,
        "overview.html",
        browser=browser,
        signer=signer,
        state=state,
        summary=summary,
        series=[{**asdict(p), "bucket": p.bucket.isoformat()} for p in series],
        bucket=bucket,
        range=range,
        start=start or "",
        end=end or "",
        readiness=_readiness(state),
        job_counts=jobs.count_jobs_by_status(session=session),
        summary_query=urllib.parse.urlencode(
            {k: v.isoformat() for k, v in (("created_after", lo), ("created_before", hi)) if v}
        ),
    )


def _readiness(state: Any) -> dict[str, Any]:
    name = state.default_model_name
    version = None
    if name is not None:
        try:
            with state.session_factory() as session:
                version = registry.resolve_version(
                    session=session,
                    selection=registry.ModelSelection(
                        name=name, alias=state.settings.default_alias
                    ),
                ).version
        except ServiceError:
            version = None
    return {
        "ready": bool(state.ready and version is not None),
        "model": name,
        "alias": state.settings.default_alias,
        "version": version,
        "errors": list(state.startup_errors),
    }


@router.post("/signin")
def sign_in(
    request: Request,
    session: SessionDep,
    state: StateDep,
    browser: BrowserDep,
    signer: SignerDep,
    api_key: Annotated[str, Form()] = "",
    csrf_token: CsrfField = None,
    next: Annotated[str, Form()] = "/",
) -> Response:
    require_csrf(signer, browser, csrf_token)
    if not state.settings.auth_enabled:
        return redirect("/")
    key = authenticate(session=session, presented=api_key.strip())
    if key is None:
        page = render(
            request,
            "signin.html",
            browser=browser,
            signer=signer,
            state=state,
            next=safe_next(next),
            status_code=401,
            signin_error="That API key is unknown or revoked.",
        )
        return page
    response = RedirectResponse(safe_next(next), status_code=303)
    signer.issue(response, request, key_id=key.id)
    return response


@router.post("/signout")
def sign_out(
    request: Request, browser: BrowserDep, signer: SignerDep, csrf_token: CsrfField = None
) -> Response:
    require_csrf(signer, browser, csrf_token)
    response = RedirectResponse("/", status_code=303)
    signer.issue(response, request, key_id=None)
    return response


# --- model health -------------------------------------------------------------------------


@router.get("/dashboard/health", response_class=HTMLResponse)
def health_page(
    request: Request,
    session: SessionDep,
    state: StateDep,
    browser: BrowserDep,
    signer: SignerDep,
    _user: UserDep,
    days: Annotated[int, Query(ge=1, le=3650)] = 30,
) -> HTMLResponse:
    today = datetime.now(UTC).replace(hour=0, minute=0, second=0, microsecond=0)
    since = today - timedelta(days=days - 1)
    rows = service.model_health(session=session, since=since)
    return render(
        request,
        "health.html",
        browser=browser,
        signer=signer,
        state=state,
        rows=[asdict(r) for r in rows],
        days=days,
        multiple=service.HEALTH_MULTIPLE,
    )


for _pages in (pages_runs, pages_models, pages_jobs):
    router.include_router(_pages.router)

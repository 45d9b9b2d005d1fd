"""Routes of the ops dashboard (server-rendered HTML; see docs/dashboard.md).

Pages: ``/`` (sign-in without a session, the overview with one), ``/dashboard/runs``,
``/dashboard/runs/{id}``, ``/dashboard/models``, ``/dashboard/jobs``, ``/dashboard/health``;
JSON for live updates under ``/dashboard/api``; assets under ``/dashboard/static`` (the
hand-written CSS/JS of this package and ``plotly.min.js`` from the installed ``plotly`` wheel:
nothing is loaded from another host).

Every page and data call needs a session (else a 303 to ``/``, no data); actions need an admin
key's session and the form's CSRF token (else 403).
"""

from __future__ import annotations

import math
import urllib.parse
from collections.abc import Callable
from dataclasses import asdict
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Annotated, Any

import plotly
from fastapi import APIRouter, Depends, Form, Query, Request, UploadFile
from fastapi.responses import FileResponse, HTMLResponse, RedirectResponse, Response
from fastapi.templating import Jinja2Templates
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException

from app.core.auth import Principal, authorize
from app.core.db import commit
from app.core.deps import SessionDep, StateDep
from app.core.errors import InvalidInput, ServiceError
from app.dashboard import run_page as runs_data
from app.dashboard import service
from app.dashboard.sessions import BrowserSession, SessionSigner, load_secret
from app.datasets import service as datasets
from app.jobs import service as jobs
from app.jobs.models import JobStatus
from app.jobs.schemas import HyperParameters, TrainingJobCreate, validate_hyperparameters
from app.keys.service import authenticate
from app.predictions.filters import RunFilter
from app.predictions.queries import summarize
from app.registry import service as registry
from app.registry.models import ModelAlias

__all__ = ["PLOTLY_JS", "router"]

_HERE = Path(__file__).parent
STATIC_DIR = _HERE / "static"
PLOTLY_JS = Path(plotly.__file__).parent / "package_data" / "plotly.min.js"
"""plotly.min.js as shipped inside the installed plotly wheel."""

templates = Jinja2Templates(directory=str(_HERE / "templates"))
router = APIRouter(include_in_schema=False)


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


def _require_csrf(signer: SessionSigner, browser: BrowserSession, token: str | None) -> None:
    if browser.fresh or not signer.check_csrf(browser.nonce, token):
        raise HTTPException(
            403, detail="the form's CSRF token is missing or stale: reload the page and retry"
        )


def _page(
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


def _redirect(path: str, **params: str) -> RedirectResponse:
    query = urllib.parse.urlencode({k: v for k, v in params.items() if v})
    return RedirectResponse(path + (f"?{query}" if query else ""), status_code=303)


def _safe_next(value: str | None) -> str:
    if value and value.startswith("/") and not value.startswith("//") and "\\" not in value:
        return value
    return "/"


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


# --- sign-in ------------------------------------------------------------------------------


def _parse_time(value: str | None, field: str) -> datetime | None:
    if not value:
        return None
    try:
        stamp = datetime.fromisoformat(value)
    except ValueError as exc:
        raise InvalidInput(field, f"{field} must be an ISO date-time, got {value!r}") from exc
    return stamp.replace(tzinfo=UTC) if stamp.tzinfo is None else stamp


def _range(
    name: str, start: str | None, end: str | None
) -> tuple[datetime | None, datetime | None, service.Bucket]:
    return service.time_range(
        name,
        now=datetime.now(UTC),
        start=_parse_time(start, "start"),
        end=_parse_time(end, "end"),
    )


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
        return _page(
            request,
            "signin.html",
            browser=browser,
            signer=signer,
            state=state,
            next=_safe_next(next),
        )
    lo, hi, bucket = _range(range, start, end)
    filters = RunFilter(created_after=lo, created_before=hi)
    summary = summarize(session=session, filters=filters)
    series = service.time_series(session=session, filters=filters, bucket=bucket)
    return _page(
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
    _require_csrf(signer, browser, csrf_token)
    if not state.settings.auth_enabled:
        return _redirect("/")
    key = authenticate(session=session, presented=api_key.strip())
    if key is None:
        page = _page(
            request,
            "signin.html",
            browser=browser,
            signer=signer,
            state=state,
            next=_safe_next(next),
            status_code=401,
            signin_error="That API key is unknown or revoked.",
        )
        return page
    response = RedirectResponse(_safe_next(next), status_code=303)
    signer.issue(response, request, key_id=key.id)
    return response


@router.post("/signout")
def sign_out(
    request: Request, browser: BrowserDep, signer: SignerDep, csrf_token: CsrfField = None
) -> Response:
    _require_csrf(signer, browser, csrf_token)
    response = RedirectResponse("/", status_code=303)
    signer.issue(response, request, key_id=None)
    return response


# --- runs ---------------------------------------------------------------------------------


@router.get("/dashboard/runs", response_class=HTMLResponse)
def runs(
    request: Request,
    session: SessionDep,
    state: StateDep,
    browser: BrowserDep,
    signer: SignerDep,
    _user: UserDep,
    range: str = "all",
    start: str | None = None,
    end: str | None = None,
    model_name: str | None = None,
    model_version: str | None = None,
    shovel_id: str | None = None,
    cycle_id: str | None = None,
    over_limit: bool = False,
    sort: str = "created_at",
    order: str = "desc",
    page: Annotated[int, Query(ge=1)] = 1,
    per_page: Annotated[int, Query(ge=1, le=500)] = 50,
) -> HTMLResponse:
    if sort not in service.SORT_KEYS:
        raise InvalidInput("sort", f"sort must be one of {', '.join(service.SORT_KEYS)}")
    lo, hi, _bucket = _range(range, start, end)
    filters = RunFilter(
        created_after=lo,
        created_before=hi,
        model_name=model_name or None,
        model_version=model_version or None,
        shovel_id=shovel_id or None,
        cycle_id=cycle_id or None,
    )
    result = service.runs_page(
        session=session,
        filters=filters,
        over_limit=over_limit,
        sort=sort,
        descending=order != "asc",
        page=page,
        per_page=per_page,
    )
    params = {
        "range": range,
        "start": start or "",
        "end": end or "",
        "model_name": model_name or "",
        "model_version": model_version or "",
        "shovel_id": shovel_id or "",
        "cycle_id": cycle_id or "",
        "over_limit": "true" if over_limit else "",
        "sort": sort,
        "order": order,
        "per_page": str(per_page),
    }

    def link(**changes: Any) -> str:
        merged = {**params, **{k: str(v) for k, v in changes.items()}}
        return "?" + urllib.parse.urlencode({k: v for k, v in merged.items() if v})

    return _page(
        request,
        "runs.html",
        browser=browser,
        signer=signer,
        state=state,
        result=result,
        params=params,
        link=link,
        sort_keys=service.SORT_KEYS,
    )


@router.get("/dashboard/runs/{run_id}", response_class=HTMLResponse)
def run_page(
    run_id: str,
    request: Request,
    session: SessionDep,
    state: StateDep,
    browser: BrowserDep,
    signer: SignerDep,
    _user: UserDep,
    window: Annotated[int, Query(ge=0)] = 0,
) -> HTMLResponse:
    detail = runs_data.run_detail(
        session=session, run_id=run_id, window_offset=window, window_limit=1
    )
    return _page(
        request,
        "run.html",
        browser=browser,
        signer=signer,
        state=state,
        run=detail.run,
        version=detail.version,
        plot=detail.windows[0] if detail.windows else None,
        window=window,
    )


@router.get("/dashboard/runs/{run_id}/download.json")
def run_download_json(run_id: str, session: SessionDep, _user: UserDep) -> Response:
    body = runs_data.run_json(session=session, run_id=run_id)
    return Response(
        body,
        media_type="application/json",
        headers={"Content-Disposition": f'attachment; filename="run-{run_id}.json"'},
    )


@router.get("/dashboard/runs/{run_id}/download.csv")
def run_download_csv(run_id: str, session: SessionDep, _user: UserDep) -> Response:
    body = runs_data.run_csv(session=session, run_id=run_id)
    return Response(
        body,
        media_type="text/csv",
        headers={"Content-Disposition": f'attachment; filename="run-{run_id}.csv"'},
    )


# --- models -------------------------------------------------------------------------------


@router.get("/dashboard/models", response_class=HTMLResponse)
def models(
    request: Request,
    session: SessionDep,
    state: StateDep,
    browser: BrowserDep,
    signer: SignerDep,
    _user: UserDep,
) -> HTMLResponse:
    listed = registry.list_models(session=session)
    rollback_to = {
        (m.name, a.alias): service.previous_version(session=session, model_id=m.id, alias=a.alias)
        for m in listed
        for a in m.aliases
    }
    return _page(
        request,
        "models.html",
        browser=browser,
        signer=signer,
        state=state,
        models=listed,
        rollback_to=rollback_to,
        audit=service.audit_log(session=session),
    )


@router.get("/dashboard/models/confirm", response_class=HTMLResponse)
def confirm_alias(
    request: Request,
    session: SessionDep,
    state: StateDep,
    browser: BrowserDep,
    signer: SignerDep,
    _admin: AdminDep,
    action: str,
    name: str,
    alias: str,
    version: str | None = None,
) -> Response:
    model = registry.get_model(session=session, name=name)
    current = next((a.version.version for a in model.aliases if a.alias == alias), None)
    if action == "rollback":
        target = service.previous_version(session=session, model_id=model.id, alias=alias)
        if target is None:
            return _redirect("/dashboard/models", error=f"{name}:{alias} has nothing to undo")
    elif action == "promote":
        if not version:
            raise InvalidInput("version", "choose the version to move the alias to")
        target = registry.get_version(session=session, name=name, version=version).version
    else:
        raise InvalidInput("action", "action must be promote or rollback")
    return _page(
        request,
        "confirm.html",
        browser=browser,
        signer=signer,
        state=state,
        action=action,
        name=name,
        alias=alias,
        current=current,
        target=target,
    )


def _change_alias(
    session: Session, state: Any, alias: str, change: Callable[[], ModelAlias]
) -> tuple[str | None, str | None]:
    """Move ``alias`` by ``change`` (a registry call returning the alias row), warm its new
    target and commit: ``(target version, None)``, or ``(None, error detail)`` rolled back."""
    try:
        row = change()
        target = row.version.version
        registry.warm_alias_target(
            state.model_cache, state.settings.data_dir, row.version, alias=alias
        )
        commit(session)
    except ServiceError as exc:
        session.rollback()
        return None, exc.detail
    return target, None


@router.post("/dashboard/models/promote")
def promote(
    session: SessionDep,
    state: StateDep,
    browser: BrowserDep,
    signer: SignerDep,
    admin: AdminDep,
    name: Annotated[str, Form()],
    alias: Annotated[str, Form()],
    version: Annotated[str, Form()],
    csrf_token: CsrfField = None,
) -> Response:
    _require_csrf(signer, browser, csrf_token)
    _, error = _change_alias(
        session,
        state,
        alias,
        lambda: registry.move_alias(
            session=session, name=name, alias=alias, version=version, key_id=admin.key_id
        ),
    )
    if error is not None:
        return _redirect("/dashboard/models", error=error)
    return _redirect("/dashboard/models", flash=f"{name}:{alias} now points at version {version}")


@router.post("/dashboard/models/rollback")
def rollback(
    session: SessionDep,
    state: StateDep,
    browser: BrowserDep,
    signer: SignerDep,
    admin: AdminDep,
    name: Annotated[str, Form()],
    alias: Annotated[str, Form()],
    csrf_token: CsrfField = None,
) -> Response:
    _require_csrf(signer, browser, csrf_token)
    target, error = _change_alias(
        session,
        state,
        alias,
        lambda: registry.rollback_alias(
            session=session, name=name, alias=alias, key_id=admin.key_id
        ),
    )
    if error is not None:
        return _redirect("/dashboard/models", error=error)
    return _redirect("/dashboard/models", flash=f"{name}:{alias} rolled back to version {target}")


# --- training jobs ------------------------------------------------------------------------


def _job_json(job: Any) -> dict[str, Any]:
    progress = job.progress or {}
    return {
        "id": job.id,
        "status": job.status,
        "model_kind": job.model_kind,
        "dataset_id": job.dataset_id,
        "created_at": job.created_at.isoformat(),
        "created_by": job.created_by,
        "cancel_requested": job.cancel_requested,
        "epoch": progress.get("epoch"),
        "epochs": progress.get("epochs"),
        "loss": progress.get("loss") or {},
        "validation": progress.get("validation") or {},
        # The per-epoch history (the loss curve), for running jobs only: the curve draws
        # running jobs, and the list refreshes every 2 s.
        "history": (progress.get("history") or []) if job.status == JobStatus.RUNNING.value else [],
        "error": job.error,
        "result": (
            f"{job.result_model_name}:{job.result_model_version}" if job.result_model_name else None
        ),
        "final": JobStatus(job.status).is_final,
    }


@router.get("/dashboard/jobs", response_class=HTMLResponse)
def jobs_page(
    request: Request,
    session: SessionDep,
    state: StateDep,
    browser: BrowserDep,
    signer: SignerDep,
    _user: UserDep,
) -> HTMLResponse:
    page = jobs.list_jobs(session=session, limit=100)
    return _page(
        request,
        "jobs.html",
        browser=browser,
        signer=signer,
        state=state,
        jobs=[_job_json(j) for j in page.items],
        total=page.total,
        datasets=datasets.list_datasets(session=session, limit=100).items,
    )


@router.get("/dashboard/api/jobs")
def jobs_json(session: SessionDep, _user: UserDep) -> dict[str, Any]:
    page = jobs.list_jobs(session=session, limit=100)
    return {"items": [_job_json(j) for j in page.items], "total": page.total}


@router.post("/dashboard/jobs/{job_id}/cancel")
def cancel_job(
    job_id: str,
    session: SessionDep,
    browser: BrowserDep,
    signer: SignerDep,
    _admin: AdminDep,
    csrf_token: CsrfField = None,
) -> Response:
    _require_csrf(signer, browser, csrf_token)
    try:
        outcome = jobs.cancel_job(session=session, job_id=job_id)
        commit(session)
    except ServiceError as exc:
        return _redirect("/dashboard/jobs", error=exc.detail)
    said = "cancelled" if outcome.immediate else "asked to stop at its next batch"
    return _redirect("/dashboard/jobs", flash=f"job {job_id} {said}")


@router.post("/dashboard/jobs/new")
async def new_job(
    session: SessionDep,
    state: StateDep,
    browser: BrowserDep,
    signer: SignerDep,
    admin: AdminDep,
    file: UploadFile,
    model_kind: Annotated[str, Form()] = "hpinn",
    epochs: Annotated[int, Form(ge=1)] = 20,
    model_name: Annotated[str, Form()] = "",
    promote_to: Annotated[str, Form()] = "",
    metadata: Annotated[str, Form()] = "",
    csrf_token: CsrfField = None,
) -> Response:
    _require_csrf(signer, browser, csrf_token)

    def store_and_submit() -> str:
        outcome = datasets.store_dataset(
            session=session,
            data_dir=state.settings.data_dir,
            max_bytes=state.settings.max_upload_bytes,
            file=datasets.UploadPart(file.filename or "upload", file.file),
            metadata=metadata or None,
            created_by=admin.name,
        )
        request_body = TrainingJobCreate(
            dataset_id=outcome.dataset.id,
            model_kind=model_kind,  # type: ignore[arg-type]
            hyperparameters=HyperParameters(epochs=epochs),
            model_name=model_name or None,
            promote_to=promote_to or None,
        )
        job = jobs.submit_job(
            session=session,
            dataset_id=outcome.dataset.id,
            model_kind=request_body.model_kind,
            hyperparameters=validate_hyperparameters(request_body),
            model_name=request_body.model_name,
            promote_to=request_body.promote_to,
            created_by=admin.name,
        )
        commit(session)
        return job.id

    try:
        job_id = await run_in_threadpool(store_and_submit)
    except (ServiceError, ValueError) as exc:
        detail = exc.detail if isinstance(exc, ServiceError) else str(exc)
        return _redirect("/dashboard/jobs", error=detail)
    return _redirect("/dashboard/jobs", flash=f"queued job {job_id}")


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
    return _page(
        request,
        "health.html",
        browser=browser,
        signer=signer,
        state=state,
        rows=[asdict(r) for r in rows],
        days=days,
        multiple=service.HEALTH_MULTIPLE,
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

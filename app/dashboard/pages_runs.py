"""Dashboard pages of the stored runs: the list (``/dashboard/runs``), one run's page and its
JSON/CSV downloads."""

from __future__ import annotations

import urllib.parse
from typing import Annotated, Any

from fastapi import APIRouter, Query, Request
from fastapi.responses import HTMLResponse, Response

from app.core.deps import SessionDep, StateDep
from app.core.errors import InvalidInput
from app.dashboard import run_page as runs_data
from app.dashboard import service
from app.dashboard.web import (
    BrowserDep,
    SignerDep,
    UserDep,
    parse_range,
    render,
)
from app.predictions.filters import RunFilter

__all__ = ["router"]

router = APIRouter(include_in_schema=False)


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
    lo, hi, _bucket = parse_range(range, start, end)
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

    return render(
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
    return render(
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

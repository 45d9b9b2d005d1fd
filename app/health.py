"""Liveness, readiness and Prometheus metrics (no authentication: probes and scrapers).

* ``GET /healthz`` — the process answers (200 always).
* ``GET /readyz`` — 200 when the database answers ``SELECT 1`` and the default model (the
  version its default alias points at *now*) is loaded and warmed — the probe loads and warms
  it when the alias has moved since; 503 with the failing checks otherwise (no default model,
  unknown alias, model files that cannot be loaded, database unreachable).
* ``GET /metrics`` — Prometheus text format (see ``app.core.metrics``); the training-job
  gauge is refreshed from the database at each scrape.
"""

from __future__ import annotations

import logging
from typing import Any

from fastapi import APIRouter
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST
from sqlalchemy import text
from sqlalchemy.exc import SQLAlchemyError

from app.core.deps import StateDep
from app.core.errors import ServiceError
from app.core.metrics import render
from app.jobs.service import count_jobs_by_status
from app.registry.service import ModelSelection, resolve_version

__all__ = ["router"]

router = APIRouter(tags=["health"])
_log = logging.getLogger("hpinn.service")


@router.get("/healthz", summary="Process alive")
def healthz() -> dict[str, str]:
    return {"status": "ok"}


@router.get("/readyz", summary="Database reachable and default model loaded and warmed")
def readyz(state: StateDep) -> JSONResponse:
    checks: dict[str, Any] = {}
    ok = True
    try:
        with state.session_factory() as session:
            session.execute(text("SELECT 1"))
            checks["database"] = "ok"
            name = state.default_model_name
            if name is None:
                checks["model"] = "no default model configured"
                ok = False
            else:
                version = resolve_version(
                    session=session,
                    selection=ModelSelection(name=name, alias=state.settings.default_alias),
                )
                # The alias may have moved (here or in another replica) since the last probe:
                # load and warm its target now, so that readiness never waits for traffic.
                loaded = state.model_cache.for_version(version, state.settings.data_dir)
                loaded.warm()
                checks["model"] = f"{name}:{version.version} loaded and warmed"
    except SQLAlchemyError as exc:
        checks["database"] = f"unreachable: {type(exc).__name__}"
        ok = False
    except ServiceError as exc:
        checks["model"] = exc.detail
        ok = False
    for error in state.startup_errors:
        checks.setdefault("startup", []).append(error)
    body = {"status": "ready" if ok else "not ready", "checks": checks}
    return JSONResponse(body, status_code=200 if ok else 503)


@router.get("/metrics", summary="Prometheus metrics", response_class=Response)
def metrics(state: StateDep) -> Response:
    try:
        with state.session_factory() as session:
            counts = count_jobs_by_status(session=session)
    except SQLAlchemyError as exc:  # keep the last values; the scrape itself must not fail
        _log.warning("metrics: cannot count training jobs: %s", exc)
    else:
        for status, n in counts.items():
            state.metrics.jobs_by_status.labels(status=status).set(n)
    return Response(render(state.metrics), media_type=CONTENT_TYPE_LATEST)

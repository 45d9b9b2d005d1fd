"""Liveness, readiness and Prometheus metrics (no authentication: probes and scrapers).

* ``GET /healthz`` — the process answers (200 always).
* ``GET /readyz`` — 200 when the database answers ``SELECT 1`` and the default model (the
  version its default alias points at) is loaded and warmed; 503 with the failing checks
  otherwise.
* ``GET /metrics`` — Prometheus text format (see ``app.core.metrics``).
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST
from sqlalchemy import text
from sqlalchemy.exc import SQLAlchemyError

from app.core.deps import StateDep
from app.core.errors import ServiceError
from app.core.metrics import render
from app.registry.service import ModelSelection, resolve_version

__all__ = ["router"]

router = APIRouter(tags=["health"])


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
                loaded = state.model_cache.peek(sha256=version.sha256, kind=version.kind)
                if loaded is not None and loaded.warmed:
                    checks["model"] = f"{name}:{version.version} loaded and warmed"
                else:
                    checks["model"] = f"{name}:{version.version} not loaded yet"
                    ok = False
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
    return Response(render(state.metrics), media_type=CONTENT_TYPE_LATEST)

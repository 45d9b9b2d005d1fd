"""Open Inference Protocol v2 routes (see :mod:`app.v2.service`).

Health routes answer without a key (like ``/healthz``); the model routes take the same API
keys as ``/v1`` (``Authorization: Bearer``, scope predict or admin). Errors are the protocol's
``{"error": "..."}`` (mapped in ``app.core.errors``).
"""

from __future__ import annotations

import time

from fastapi import APIRouter, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse

from app.core.deps import PredictKeyDep, SessionDep, StateDep
from app.predictions.router import service_means, store
from app.v2 import service

__all__ = ["router"]

router = APIRouter(prefix="/v2", tags=["open inference protocol v2"])


@router.get("/health/live", summary="Server live")
def live() -> dict[str, bool]:
    return {"live": True}


@router.get("/health/ready", summary="Server ready (database and default model, as /readyz)")
def ready(state: StateDep) -> JSONResponse:
    return JSONResponse({"ready": state.ready}, status_code=200 if state.ready else 503)


@router.get("", summary="Server metadata")
def server_metadata() -> dict[str, object]:
    return service.server_metadata()


def _metadata(
    session: SessionDep, state: StateDep, name: str, version: str | None
) -> dict[str, object]:
    chosen = service.resolve(session=session, settings=state.settings, name=name, version=version)
    return service.model_metadata(chosen)


@router.get("/models/{name}", summary="Model metadata (default alias)")
def model_metadata(
    name: str, session: SessionDep, state: StateDep, _key: PredictKeyDep
) -> dict[str, object]:
    return _metadata(session, state, name, None)


@router.get("/models/{name}/versions/{version}", summary="Model version metadata")
def version_metadata(
    name: str, version: str, session: SessionDep, state: StateDep, _key: PredictKeyDep
) -> dict[str, object]:
    return _metadata(session, state, name, version)


def _ready(
    session: SessionDep, state: StateDep, name: str, version: str | None
) -> dict[str, object]:
    chosen = service.resolve(session=session, settings=state.settings, name=name, version=version)
    ok = service.model_ready(cache=state.model_cache, settings=state.settings, version=chosen)
    return {"name": chosen.model.name, "version": chosen.version, "ready": ok}


@router.get("/models/{name}/ready", summary="Model ready (default alias)")
def model_ready(
    name: str, session: SessionDep, state: StateDep, _key: PredictKeyDep
) -> dict[str, object]:
    return _ready(session, state, name, None)


@router.get("/models/{name}/versions/{version}/ready", summary="Model version ready")
def version_ready(
    name: str, version: str, session: SessionDep, state: StateDep, _key: PredictKeyDep
) -> dict[str, object]:
    return _ready(session, state, name, version)


async def _infer(
    request: Request,
    session: SessionDep,
    state: StateDep,
    key: PredictKeyDep,
    name: str,
    version: str | None,
) -> Response:
    started = time.perf_counter()
    body = await request.body()

    def work() -> Response:
        result, outcome = service.infer(
            session=session,
            means=service_means(state),
            name=name,
            version=version,
            body=body,
            header_length=request.headers.get("inference-header-content-length"),
            api_key_id=key.key_id,
            started=started,
        )
        content, header_length = result.body()
        headers = {}
        media = "application/json"
        if header_length is not None:
            headers["Inference-Header-Content-Length"] = str(header_length)
            media = "application/octet-stream"
        response = Response(content=content, media_type=media, headers=headers)
        # stored exactly when the response is produced: by the group commits of the /v1
        # routes (app.predictions.writer), or the request's own commit without a writer
        store(state, session, outcome)
        labels = {"model_name": outcome.model.name, "model_version": outcome.model.version}
        state.metrics.predictions.labels(**labels, endpoint="v2").inc()
        state.metrics.predicted_windows.labels(**labels).inc(len(outcome.results))
        state.metrics.model_seconds.labels(endpoint="v2").observe(outcome.run.model_ms / 1e3)
        return response

    # the body is read on the event loop; validation, the queue wait and storage in a thread
    return await run_in_threadpool(work)


@router.post("/models/{name}/infer", summary="Inference (default alias)")
async def infer(
    name: str, request: Request, session: SessionDep, state: StateDep, key: PredictKeyDep
) -> Response:
    return await _infer(request, session, state, key, name, None)


@router.post("/models/{name}/versions/{version}/infer", summary="Inference on a version")
async def version_infer(
    name: str,
    version: str,
    request: Request,
    session: SessionDep,
    state: StateDep,
    key: PredictKeyDep,
) -> Response:
    return await _infer(request, session, state, key, name, version)

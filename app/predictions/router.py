"""Prediction routes. Each POST renders its response to JSON bytes, then commits its stored
run, then returns the bytes: a run is stored exactly when its response is produced (a failure
before the commit stores nothing and answers with a problem document)."""

from __future__ import annotations

import re
import time
from datetime import datetime
from typing import Annotated

import orjson
from fastapi import APIRouter, Depends, Header, Query, Request, Response
from fastapi.routing import APIRoute
from pydantic import BaseModel, BeforeValidator
from sqlalchemy.orm import Session
from starlette.routing import Match
from starlette.types import Scope

from app.core import heap
from app.core.auth import Principal, authorize, resolve_principal
from app.core.db import commit, rollback
from app.core.deps import PredictKeyDep, SessionDep, StateDep
from app.core.heap import collections_paused
from app.core.metrics import Metrics, observe_prediction
from app.core.serving import Stamp
from app.core.state import AppState
from app.predictions import arrow, idempotency, queries, render, service, storage
from app.predictions.schemas import (
    INT32_MAX,
    TEXT_PATTERN,
    BatchPredictionOut,
    BatchPredictionRequest,
    PredictionList,
    PredictionOut,
    PredictionRequest,
    PredictionSummary,
    RunSummary,
    StoredRun,
    StoredWindow,
    WindowIn,
    WindowResult,
)

TextQuery = Annotated[str | None, Query(min_length=1, max_length=100, pattern=TEXT_PATTERN)]
"""A text filter: 1-100 printable characters."""

_ISO_DATE = re.compile(r"^\d{4}-\d{2}-\d{2}")


def _iso_time(value: object) -> object:
    """Refuse what pydantic's lax mode would read as a Unix timestamp ("0.78"): the filters
    take ISO 8601 date-times only, as documented."""
    if isinstance(value, str) and not _ISO_DATE.match(value):
        raise ValueError("must be an ISO 8601 date-time, e.g. 2026-12-16T08:00:00Z")
    return value


TimeQuery = Annotated[datetime | None, BeforeValidator(_iso_time), Query()]
"""A time filter: an ISO 8601 date-time (a time zone is recommended; naive means UTC)."""

__all__ = [
    "body_call",
    "observe",
    "predict_lean",
    "render_outcome",
    "router",
    "service_means",
    "store",
    "to_batch_response",
    "to_single_response",
]

router = APIRouter(prefix="/v1", tags=["predictions"])
_WINDOW_FIELDS = tuple(WindowIn.model_fields)


def to_single_response(outcome: service.PredictionOutcome) -> PredictionOut:
    """The response body of a single-window prediction."""
    run = outcome.run
    result = outcome.results[0]
    return render.construct(  # the service's checked values: no second validation
        PredictionOut,
        **{name: getattr(result, name) for name in WindowResult.model_fields},
        id=run.id,
        created_at=run.created_at,
        model=outcome.model,
        latency_ms=run.latency_ms,
        model_ms=run.model_ms,
    )


def to_batch_response(outcome: service.PredictionOutcome) -> BatchPredictionOut:
    """The response body of a batch prediction."""
    run = outcome.run
    return render.construct(  # the service's checked values: no second validation
        BatchPredictionOut,
        id=run.id,
        created_at=run.created_at,
        model=outcome.model,
        latency_ms=run.latency_ms,
        model_ms=run.model_ms,
        windows=outcome.results,
        warnings=[
            *outcome.warnings,
            *(
                f"windows[{r.index}]: {w}"
                for r in outcome.results
                for w in r.warnings[len(outcome.warnings) :]  # the window's own messages
            ),
        ],
    )


def _render(
    body: PredictionOut | BatchPredictionOut,
    *,
    as_arrow: bool = False,
    fragments: dict[int, orjson.Fragment] | None = None,
) -> Response:
    """The response, serialised to bytes now (JSON, or the Arrow stream of
    :mod:`app.predictions.arrow`), *before* the run is committed: a response that cannot be
    rendered fails the request while nothing is stored yet. JSON by :func:`render.dumps`: the
    text of ``model_dump_json``, written from the results' numpy arrays (``fragments``: the
    drive-limit records' text written for the stored rows, :func:`storage.limits_fragments`)."""
    if as_arrow and isinstance(body, BatchPredictionOut):
        return Response(
            content=arrow.write_batch(body, fragments=fragments),
            media_type=arrow.ARROW_MEDIA_TYPE,
        )
    return Response(content=render.dumps(body, fragments=fragments), media_type="application/json")


def observe(metrics: Metrics, outcome: service.PredictionOutcome) -> None:
    """Count a served prediction in ``/metrics``."""
    own = sum(len(r.warnings) - len(outcome.warnings) for r in outcome.results)
    observe_prediction(
        metrics,
        outcome.model.name,
        outcome.model.version,
        outcome.run.endpoint,
        windows=len(outcome.results),
        model_seconds=outcome.run.model_ms / 1e3,
        warnings=len(outcome.warnings) + own,
    )


IdempotencyKey = Annotated[
    str | None,
    Header(
        alias="Idempotency-Key",
        min_length=1,
        max_length=200,
        pattern=TEXT_PATTERN,
        description="retry-safe requests: the same key (per API key) with the same body is "
        "answered with the run its first try stored, never predicted or stored twice; a key "
        "sent with another body is refused (409)",
    ),
]


def service_means(state: AppState) -> service.ServiceMeans:
    """What ``state``'s application lends a prediction (:class:`service.ServiceMeans`)."""
    return service.ServiceMeans(
        cache=state.model_cache,
        settings=state.settings,
        default_model_name=state.default_model_name,
        executor=state.executor,
        serving=state.serving,
        defer_store=state.run_writer is not None,
    )


def body_call(
    body: PredictionRequest | BatchPredictionRequest,
    *,
    api_key_id: int | None,
    started: float,
    stamp: Stamp | None = None,
) -> service.PredictionCall:
    """The :class:`service.PredictionCall` of a single-window or JSON batch request body."""
    if isinstance(body, BatchPredictionRequest):
        windows, endpoint = body.windows, "batch"
    else:
        # a validated WindowIn already (PredictionRequest extends it): no second pass
        fields = {name: getattr(body, name) for name in _WINDOW_FIELDS}
        windows, endpoint = [WindowIn.model_construct(**fields)], "single"
    return service.PredictionCall(
        windows=windows,
        endpoint=endpoint,
        api_key_id=api_key_id,
        selector=body.model,
        material=body.material,
        shovel=body.shovel,
        intervals=body.intervals,
        started=started,
        stamp=stamp,
    )


def lean_principal(request: Request, state: AppState, session: Session) -> Principal:
    """The request's authorised ``predict`` key, through the app's key cache (what
    ``PredictKeyDep`` gives the declared routes)."""
    principal = resolve_principal(
        session=session,
        conn=request,
        auth_enabled=state.settings.auth_enabled,
        cache=state.serving,
    )
    request.state.principal = principal
    return authorize(principal, "predict")


def predict_lean(
    request: Request, body: PredictionRequest | BatchPredictionRequest, started: float
) -> Response:
    """A valid JSON body without ``Idempotency-Key`` of ``POST /v1/predictions`` or
    ``POST /v1/predictions:batch``, served in the calling (pool) thread with the state, a
    session of its own and the app's key cache instead of FastAPI's dependencies (the
    threaded half of :mod:`app.predictions.fast`); the session is rolled back if left in a
    transaction, and closed."""
    state: AppState = request.app.state.hpinn
    session = state.session_factory()
    try:
        key = lean_principal(request, state, session)
        stamp = getattr(request.state, "alias_stamp", None)
        call = body_call(body, api_key_id=key.key_id, started=started, stamp=stamp)
        batch = isinstance(body, BatchPredictionRequest)
        as_arrow = batch and arrow.wants_arrow(request.headers.get("accept"))
        with collections_paused(len(call.windows)):
            return _predict(
                call, request_body=body, session=session, state=state, idempotency_key=None,
                as_arrow=as_arrow,
            )  # fmt: skip
    finally:
        if session.in_transaction():
            rollback(session)
        session.close()


def predict_window(
    body: PredictionRequest,
    session: SessionDep,
    state: StateDep,
    key: PredictKeyDep,
    idempotency_key: IdempotencyKey = None,
) -> Response:
    call = body_call(body, api_key_id=key.key_id, started=time.perf_counter())
    return _predict(
        call, request_body=body, session=session, state=state, idempotency_key=idempotency_key,
        as_arrow=False,
    )  # fmt: skip


router.add_api_route(
    "/predictions",
    predict_window,
    methods=["POST"],
    response_model=PredictionOut,
    summary="Predict one window",
)


class _ArrowBodyRoute(APIRoute):
    """A route that matches only requests whose body is an Arrow IPC stream: the Arrow form
    of ``POST /v1/predictions:batch`` is chosen by the request's media type, in front of the
    JSON route of the same path."""

    def matches(self, scope: Scope) -> tuple[Match, Scope]:
        for name, value in scope.get("headers", ()):
            if name == b"content-type":
                media = value.decode("latin-1").split(";", 1)[0].strip().lower()
                if media == arrow.ARROW_MEDIA_TYPE:
                    return super().matches(scope)
                break
        return Match.NONE, {}


async def _raw_body(request: Request) -> bytes:
    return await request.body()


def render_outcome(outcome: service.PredictionOutcome, *, as_arrow: bool = False) -> Response:
    """The response of ``outcome``, rendered to bytes (:func:`_render`)."""
    single = outcome.run.endpoint == "single"
    body = to_single_response(outcome) if single else to_batch_response(outcome)
    fragments = storage.limits_fragments(outcome.results, outcome.rows) if outcome.rows else None
    return _render(body, as_arrow=as_arrow, fragments=fragments)


def _predict(
    call: service.PredictionCall,
    *,
    request_body: BaseModel | bytes,
    session: Session,
    state: AppState,
    idempotency_key: str | None,
    as_arrow: bool,
) -> Response:
    """Predict (once per idempotency key), render, commit, count: the body of every
    prediction route (``request_body``: what an idempotency key's fingerprint is taken of)."""
    outcome = idempotency.predict_once(
        call, service_means(state), session=session, key=idempotency_key, body=request_body
    )
    rendered = render_outcome(outcome, as_arrow=as_arrow)
    if outcome.replayed:  # stored by the first try: nothing new to commit or count
        rendered.headers["Idempotent-Replayed"] = "true"
        return rendered
    store(state, session, outcome)
    observe(state.metrics, outcome)
    return rendered


def store(state: AppState, session: Session, outcome: service.PredictionOutcome) -> None:
    """Make ``outcome``'s run durable: committed with other requests' runs by the group
    commits of :mod:`app.predictions.writer` (a run :func:`service.predict` left to the
    caller), else the request's own session's commit. Returns once it is committed."""
    if not outcome.stored:
        assert state.run_writer is not None
        if session.in_transaction():  # end the request's read transaction before the wait
            rollback(session)
        state.run_writer.store(outcome.run, outcome.rows)
        return
    commit(session)


def predict_batch_arrow(
    request: Request,
    body: Annotated[bytes, Depends(_raw_body)],
    session: SessionDep,
    state: StateDep,
    key: PredictKeyDep,
    idempotency_key: IdempotencyKey = None,
) -> Response:
    """The Arrow IPC form of the batch route (:mod:`app.predictions.arrow`)."""
    started = time.perf_counter()
    pause = heap.PAUSE_COLLECTIONS_WINDOWS if len(body) >= heap.PAUSE_COLLECTIONS_BYTES else 0
    with collections_paused(pause):  # the table's window count is not known yet: its size
        return _predict_arrow(request, body, session, state, key, idempotency_key, started)


def _predict_arrow(
    request: Request,
    body: bytes,
    session: Session,
    state: AppState,
    key: Principal,
    idempotency_key: str | None,
    started: float,
) -> Response:
    decoded = arrow.read_batch(body)
    call = service.PredictionCall(
        windows=decoded.windows,
        endpoint="batch",
        api_key_id=key.key_id,
        selector=decoded.options.model,
        material=decoded.options.material,
        shovel=decoded.options.shovel,
        intervals=decoded.options.intervals,
        started=started,
    )
    return _predict(
        call, request_body=body, session=session, state=state, idempotency_key=idempotency_key,
        as_arrow=arrow.wants_arrow(request.headers.get("accept")),
    )  # fmt: skip


router.add_api_route(  # before the JSON route of the same path: matched by media type first
    "/predictions:batch",
    predict_batch_arrow,
    methods=["POST"],
    include_in_schema=False,  # documented in docs/service.md ("Arrow batches")
    route_class_override=_ArrowBodyRoute,
)


def predict_batch(
    request: Request,
    body: BatchPredictionRequest,
    session: SessionDep,
    state: StateDep,
    key: PredictKeyDep,
    idempotency_key: IdempotencyKey = None,
) -> Response:
    call = body_call(body, api_key_id=key.key_id, started=time.perf_counter())
    with collections_paused(len(call.windows)):
        return _predict(
            call, request_body=body, session=session, state=state,
            idempotency_key=idempotency_key,
            as_arrow=arrow.wants_arrow(request.headers.get("accept")),
        )  # fmt: skip


router.add_api_route(
    "/predictions:batch",
    predict_batch,
    methods=["POST"],
    response_model=BatchPredictionOut,
    summary="Predict many windows in one forward pass",
    description="JSON here; the same route takes and answers Apache Arrow IPC streams "
    f"(Content-Type / Accept: {arrow.ARROW_MEDIA_TYPE}; docs/service.md, Arrow batches).",
)


def _filters(
    created_after: datetime | None,
    created_before: datetime | None,
    model_name: str | None,
    model_version: str | None,
    shovel_id: str | None,
    cycle_id: str | None,
) -> queries.RunFilter:
    return queries.RunFilter(
        created_after=created_after,
        created_before=created_before,
        model_name=model_name,
        model_version=model_version,
        shovel_id=shovel_id,
        cycle_id=cycle_id,
    )


@router.get("/predictions", response_model=PredictionList, summary="List stored predictions")
def list_predictions(
    session: SessionDep,
    _key: PredictKeyDep,
    created_after: TimeQuery = None,
    created_before: TimeQuery = None,
    model_name: TextQuery = None,
    model_version: TextQuery = None,
    shovel_id: TextQuery = None,
    cycle_id: TextQuery = None,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    cursor: Annotated[str | None, Query(min_length=1, max_length=500)] = None,
) -> PredictionList:
    runs, next_cursor = queries.list_runs(
        session=session,
        filters=_filters(
            created_after, created_before, model_name, model_version, shovel_id, cycle_id
        ),
        limit=limit,
        cursor=cursor,
    )
    items = [
        RunSummary(
            id=r.id,
            created_at=r.created_at,
            endpoint="batch" if r.endpoint == "batch" else "single",
            model=service.model_ref(r),
            latency_ms=r.latency_ms,
            n_windows=r.n_windows,
            n_steps=r.n_steps,
            limit_exceeded=r.limit_exceeded,
        )
        for r in runs
    ]
    return PredictionList(items=items, next_cursor=next_cursor)


@router.get(
    "/predictions/summary",
    response_model=PredictionSummary,
    summary="Counts, latency percentiles and residual statistics by model version",
)
def prediction_summary(
    session: SessionDep,
    _key: PredictKeyDep,
    created_after: TimeQuery = None,
    created_before: TimeQuery = None,
    model_name: TextQuery = None,
    model_version: TextQuery = None,
    shovel_id: TextQuery = None,
    cycle_id: TextQuery = None,
) -> PredictionSummary:
    return queries.summarize(
        session=session,
        filters=_filters(
            created_after, created_before, model_name, model_version, shovel_id, cycle_id
        ),
    )


@router.get("/predictions/{prediction_id}", response_model=StoredRun, summary="One stored run")
def get_prediction(
    prediction_id: str,
    session: SessionDep,
    _key: PredictKeyDep,
    window_offset: Annotated[int, Query(ge=0, le=INT32_MAX)] = 0,
    window_limit: Annotated[int, Query(ge=1, le=1024)] = 100,
    include_arrays: bool = True,
) -> StoredRun:
    run, windows = queries.get_run(
        session=session,
        run_id=prediction_id,
        window_offset=window_offset,
        window_limit=window_limit,
        include_arrays=include_arrays,
    )
    return StoredRun(
        id=run.id,
        created_at=run.created_at,
        endpoint="batch" if run.endpoint == "batch" else "single",
        model=service.model_ref(run),
        api_key_id=run.api_key_id,
        latency_ms=run.latency_ms,
        model_ms=run.model_ms,
        n_windows=run.n_windows,
        n_steps=run.n_steps,
        material=run.material,
        limit_exceeded=run.limit_exceeded,
        warnings=run.warnings or [],
        window_offset=window_offset,
        windows=[StoredWindow.model_validate(w) for w in windows],
    )

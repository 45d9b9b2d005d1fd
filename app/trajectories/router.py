"""Trajectory planner routes. Each POST renders its response to JSON bytes, then commits its
stored call, then returns the bytes (as the prediction routes: a stored call always goes with a
response). An optimisation that would exceed the request time budget (or asks
``run_as_job``) is queued as an optimize job instead: 202 with the job and its Location."""

from __future__ import annotations

import time
from typing import Annotated, Literal

from fastapi import APIRouter, Query, Response

from app.core.db import commit
from app.core.deps import MetricsDep, PredictKeyDep, SessionDep, StateDep
from app.core.metrics import observe_job_status
from app.jobs.models import JobStatus
from app.jobs.schemas import TrainingJobOut
from app.trajectories import calls, jobs, optimize, service
from app.trajectories.models import TrajectoryCall
from app.trajectories.schemas import (
    OptimizeOut,
    OptimizeRequest,
    ScoreOut,
    ScoreRequest,
    StoredTrajectoryCall,
    TraceEntry,
    TrajectoryCallList,
    TrajectoryCallSummary,
)

__all__ = ["router"]

router = APIRouter(prefix="/v1", tags=["trajectories"])


@router.post(
    "/trajectories:score",
    response_model=ScoreOut,
    summary="Score and rank candidate dig trajectories against a pile",
)
def score_trajectories(
    body: ScoreRequest, session: SessionDep, state: StateDep, key: PredictKeyDep
) -> Response:
    started = time.perf_counter()
    outcome = service.score(
        session=session,
        cache=state.model_cache,
        settings=state.settings,
        default_model_name=state.default_model_name,
        selector=body.model,
        pile=body.pile,
        candidates=body.candidates,
        objective=body.objective,
        include_series=body.include_series,
        store_series=body.store_series,
        api_key_id=key.key_id,
        started=started,
        executor=state.executor,
    )
    out = ScoreOut(
        id=outcome.call.id,
        created_at=outcome.call.created_at,
        model=outcome.model,
        objective=body.objective,
        ranking=outcome.ranking,
        candidates=outcome.candidates,
        latency_ms=outcome.call.latency_ms,
    )
    rendered = Response(content=out.model_dump_json(), media_type="application/json")
    commit(session)
    return rendered


@router.post(
    "/trajectories:optimize",
    response_model=OptimizeOut,
    summary="Optimise a dig trajectory for energy per tonne (synchronous, or queued as a job)",
    responses={
        202: {
            "model": TrainingJobOut,
            "description": "Queued as an optimize job (run_as_job, or a time budget above "
            "HPINN_TRAJECTORY_TIME_BUDGET_S): follow GET /v1/jobs/{id} (the Location).",
            "headers": {"Location": {"schema": {"type": "string"}}},
        }
    },
)
def optimize_trajectory(
    body: OptimizeRequest,
    session: SessionDep,
    state: StateDep,
    metrics: MetricsDep,
    key: PredictKeyDep,
) -> Response:
    started = time.perf_counter()
    if optimize.runs_as_job(body, state.settings):
        job = jobs.submit(
            session=session,
            settings=state.settings,
            default_model_name=state.default_model_name,
            request=body,
            api_key_id=key.key_id,
            created_by=key.name,
        )
        commit(session)
        observe_job_status(metrics, JobStatus.QUEUED.value)
        queued = TrainingJobOut.of(job)
        return Response(
            content=queued.model_dump_json(),
            status_code=202,
            media_type="application/json",
            headers={"Location": queued.links.self},
        )
    outcome = optimize.optimize(
        session=session,
        cache=state.model_cache,
        settings=state.settings,
        default_model_name=state.default_model_name,
        request=body,
        api_key_id=key.key_id,
        started=started,
    )
    out = optimize.optimize_out(outcome)
    rendered = Response(content=out.model_dump_json(), media_type="application/json")
    commit(session)
    return rendered


def _summary(call: TrajectoryCall) -> TrajectoryCallSummary:
    return TrajectoryCallSummary(
        id=call.id,
        created_at=call.created_at,
        endpoint="optimize" if call.endpoint == "optimize" else "score",
        model=service.model_ref(call),
        objective=call.objective,
        n_candidates=call.n_candidates,
        n_feasible=call.n_feasible,
        best_id=call.best_id,
        latency_ms=call.latency_ms,
    )


@router.get("/trajectories", response_model=TrajectoryCallList, summary="List stored planner calls")
def list_trajectory_calls(
    session: SessionDep,
    _key: PredictKeyDep,
    endpoint: Literal["score", "optimize"] | None = None,
    model_name: str | None = None,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    cursor: str | None = None,
) -> TrajectoryCallList:
    page, next_cursor = calls.list_calls(
        session=session, limit=limit, cursor=cursor, endpoint=endpoint, model_name=model_name
    )
    return TrajectoryCallList(items=[_summary(c) for c in page], next_cursor=next_cursor)


@router.get(
    "/trajectories/{call_id}", response_model=StoredTrajectoryCall, summary="One stored call"
)
def get_trajectory_call(
    call_id: str, session: SessionDep, _key: PredictKeyDep
) -> StoredTrajectoryCall:
    call, candidates = calls.get_call(session=session, call_id=call_id)
    trace = [TraceEntry.model_validate(t) for t in call.trace] if call.trace is not None else None
    return StoredTrajectoryCall(
        **_summary(call).model_dump(),
        ranking=call.ranking,
        candidates=candidates,
        trace=trace,
        has_series=call.series is not None,
    )

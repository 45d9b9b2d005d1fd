"""Routes ``/v1/training-jobs``: submit and cancel (admin), list and get (predict or admin).

* ``POST /v1/training-jobs`` -> 202 with the queued job and ``Location``.
* ``GET /v1/training-jobs?status=running`` -> a page of jobs, newest first.
* ``GET /v1/training-jobs/{id}`` -> status, progress, error, resulting model version.
* ``POST /v1/training-jobs/{id}/cancel`` -> 200 when a queued job was cancelled at once, 202
  when a running job was asked to stop (it ends ``cancelled`` at its next batch), 409 when the
  job already ended.

Routes ``/v1/jobs``: every job, of any ``kind`` (``train``, or ``optimize``: a long
``POST /v1/trajectories:optimize`` queued as a job):

* ``GET /v1/jobs?kind=optimize&status=running`` -> a page of jobs, newest first (predict).
* ``GET /v1/jobs/{id}`` -> the job, with the optimize result once it succeeded (predict).
* ``POST /v1/jobs/{id}/cancel`` -> as above; an optimize job needs the predict scope (the one
  that submits it), a training job the admin scope.

``/v1/training-jobs`` lists training jobs only. The routes only read and write rows; jobs run
elsewhere (``app.jobs.runtime``), so the API never waits on them.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Response

from app.core.auth import authorize
from app.core.db import commit
from app.core.deps import AdminKeyDep, MetricsDep, PredictKeyDep, SessionDep
from app.core.metrics import observe_job_status
from app.jobs import service
from app.jobs.models import JobKind, JobStatus
from app.jobs.schemas import (
    TrainingJobCreate,
    TrainingJobOut,
    TrainingJobPageOut,
    validate_hyperparameters,
)

__all__ = ["router"]

router = APIRouter(prefix="/v1", tags=["training jobs"])


@router.post(
    "/training-jobs",
    status_code=202,
    response_model=TrainingJobOut,
    summary="Queue a training job",
    responses={
        202: {"headers": {"Location": {"schema": {"type": "string"}}}},
        422: {"description": "Unknown dataset, or invalid hyper-parameters (field named)."},
    },
)
def submit_training_job(
    body: TrainingJobCreate,
    response: Response,
    session: SessionDep,
    metrics: MetricsDep,
    principal: AdminKeyDep,
) -> TrainingJobOut:
    hyperparameters = validate_hyperparameters(body)
    job = service.submit_job(
        session=session,
        dataset_id=body.dataset_id,
        model_kind=body.model_kind,
        hyperparameters=hyperparameters,
        model_name=body.model_name,
        promote_to=body.promote_to,
        created_by=principal.name,
    )
    commit(session)
    observe_job_status(metrics, JobStatus.QUEUED.value)
    response.headers["Location"] = f"/v1/training-jobs/{job.id}"
    return TrainingJobOut.of(job)


@router.get("/training-jobs", response_model=TrainingJobPageOut, summary="List training jobs")
def list_training_jobs(
    session: SessionDep,
    _principal: PredictKeyDep,
    status: Annotated[JobStatus | None, Query(description="Only jobs in this status.")] = None,
    dataset_id: Annotated[
        str | None, Query(min_length=1, max_length=100, description="Only jobs on this dataset.")
    ] = None,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    offset: Annotated[int, Query(ge=0, le=2**31 - 1)] = 0,
) -> TrainingJobPageOut:
    page = service.list_jobs(
        session=session,
        status=status,
        dataset_id=dataset_id,
        limit=limit,
        offset=offset,
        kind=JobKind.TRAIN,
    )
    return _page(page, limit, offset)


@router.get(
    "/training-jobs/{job_id}", response_model=TrainingJobOut, summary="Get one training job"
)
def get_training_job(job_id: str, session: SessionDep, _principal: PredictKeyDep) -> TrainingJobOut:
    return TrainingJobOut.of(service.get_job(session=session, job_id=job_id))


@router.post(
    "/training-jobs/{job_id}/cancel",
    response_model=TrainingJobOut,
    summary="Cancel a training job",
    responses={
        200: {"description": "The queued job was cancelled."},
        202: {"description": "The running job was asked to stop at its next batch."},
        409: {"description": "The job already ended."},
    },
)
def cancel_training_job(
    job_id: str,
    response: Response,
    session: SessionDep,
    metrics: MetricsDep,
    _principal: AdminKeyDep,
) -> TrainingJobOut:
    return _cancel(session, metrics, response, job_id)


@router.get("/jobs", response_model=TrainingJobPageOut, summary="List jobs of every kind")
def list_jobs(
    session: SessionDep,
    _principal: PredictKeyDep,
    kind: Annotated[JobKind | None, Query(description="Only jobs of this kind.")] = None,
    status: Annotated[JobStatus | None, Query(description="Only jobs in this status.")] = None,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    offset: Annotated[int, Query(ge=0, le=2**31 - 1)] = 0,
) -> TrainingJobPageOut:
    page = service.list_jobs(session=session, status=status, kind=kind, limit=limit, offset=offset)
    return _page(page, limit, offset)


@router.get("/jobs/{job_id}", response_model=TrainingJobOut, summary="Get one job")
def get_job(job_id: str, session: SessionDep, _principal: PredictKeyDep) -> TrainingJobOut:
    return TrainingJobOut.of(service.get_job(session=session, job_id=job_id))


@router.post(
    "/jobs/{job_id}/cancel",
    response_model=TrainingJobOut,
    summary="Cancel a job",
    responses={
        200: {"description": "The queued job was cancelled."},
        202: {"description": "The running job was asked to stop (next batch or iteration)."},
        403: {"description": "A training job needs an admin key."},
        409: {"description": "The job already ended."},
    },
)
def cancel_job(
    job_id: str,
    response: Response,
    session: SessionDep,
    metrics: MetricsDep,
    principal: PredictKeyDep,
) -> TrainingJobOut:
    if service.get_job(session=session, job_id=job_id).kind != JobKind.OPTIMIZE.value:
        authorize(principal, "admin")
    return _cancel(session, metrics, response, job_id)


def _page(page: service.JobPage, limit: int, offset: int) -> TrainingJobPageOut:
    return TrainingJobPageOut(
        items=[TrainingJobOut.of(j) for j in page.items],
        total=page.total,
        limit=limit,
        offset=offset,
    )


def _cancel(
    session: SessionDep, metrics: MetricsDep, response: Response, job_id: str
) -> TrainingJobOut:
    """Cancel ``job_id`` and commit: 200 when it was queued (cancelled now), 202 when it runs
    (asked to stop at its next batch or iteration)."""
    outcome = service.cancel_job(session=session, job_id=job_id)
    commit(session)
    if outcome.immediate:
        observe_job_status(metrics, JobStatus.CANCELLED.value)
    else:
        response.status_code = 202
    return TrainingJobOut.of(outcome.job)

"""Training jobs, the router's side: submit, get, list, cancel, count.

Every function is keyword-only and works in the session it is given; the caller commits
(``app.core.db.session_scope`` / ``commit``).

States and transitions (docs/service.md draws them)::

    queued ──claim──> running ──> succeeded | failed | cancelled
       │                 │
       └──cancel──> cancelled    running ──owner dead, attempts < max──> queued (requeued)
                                 running ──owner dead, attempts = max──> failed

Who runs a queued job: on PostgreSQL with ``job_executor="worker"`` the task engine
(:mod:`app.jobs.engine`, procrastinate: :func:`submit_job` defers its task in the same
transaction); otherwise the in-process queue, whose claim/heartbeat/recover is in
:mod:`app.jobs.queue`. The child's fenced writes are in :mod:`app.jobs.fenced`, the restart
policy in :mod:`app.jobs.policy`.
"""

from __future__ import annotations

import uuid
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.core.db import utcnow
from app.core.errors import Conflict, InvalidInput, NotFound
from app.datasets.models import Dataset
from app.jobs import engine
from app.jobs.models import JobKind, JobStatus, TrainingJob
from app.jobs.records import is_postgres, jsonable

__all__ = [
    "CancelOutcome",
    "JobPage",
    "cancel_job",
    "count_jobs_by_status",
    "get_job",
    "list_jobs",
    "submit_job",
]


@dataclass(frozen=True)
class JobPage:
    """One page of :func:`list_jobs`."""

    items: list[TrainingJob]
    total: int


@dataclass(frozen=True)
class CancelOutcome:
    """Result of :func:`cancel_job`: ``immediate`` is True when the job was cancelled at once
    (it was queued), False when a running job was asked to stop."""

    job: TrainingJob
    immediate: bool


def submit_job(
    *,
    session: Session,
    dataset_id: str | None,
    model_kind: str,
    hyperparameters: Mapping[str, Any],
    model_name: str | None,
    promote_to: str | None,
    created_by: str | None,
    kind: JobKind = JobKind.TRAIN,
) -> TrainingJob:
    """Queue a job. ``hyperparameters`` must already be validated
    (``app.jobs.schemas.validate_hyperparameters``; an ``optimize`` job's spec by
    ``app.trajectories.jobs``).

    Raises:
        InvalidInput: a training job's ``dataset_id`` names no uploaded dataset.
    """
    if kind is JobKind.TRAIN and (dataset_id is None or session.get(Dataset, dataset_id) is None):
        raise InvalidInput(
            "dataset_id",
            f"no dataset {dataset_id!r}; upload one with POST /v1/datasets and use its id",
        )
    job = TrainingJob(
        id=str(uuid.uuid4()),
        status=JobStatus.QUEUED.value,
        kind=kind.value,
        dataset_id=dataset_id,
        model_kind=model_kind,
        hyperparameters=jsonable(dict(hyperparameters)),
        model_name=model_name,
        promote_to=promote_to,
        created_at=utcnow(),
        created_by=created_by[:200] if created_by else None,
        attempts=0,
        cancel_requested=False,
    )
    session.add(job)
    session.flush()
    if engine.uses_engine(session):  # procrastinate: the task commits with the row
        engine.defer_job(session, job.id)
    return job


def get_job(*, session: Session, job_id: str) -> TrainingJob:
    """The job ``job_id``; raises NotFound naming it."""
    job = session.get(TrainingJob, job_id)
    if job is None:
        raise NotFound(f"no training job {job_id!r}")
    return job


def list_jobs(
    *,
    session: Session,
    status: JobStatus | None = None,
    dataset_id: str | None = None,
    limit: int = 50,
    offset: int = 0,
    kind: JobKind | None = None,
) -> JobPage:
    """Jobs, newest first, optionally of one ``status``, ``dataset_id`` and/or ``kind``."""
    conditions = []
    if kind is not None:
        conditions.append(TrainingJob.kind == kind.value)
    if status is not None:
        conditions.append(TrainingJob.status == status.value)
    if dataset_id is not None:
        conditions.append(TrainingJob.dataset_id == dataset_id)
    total = session.scalar(select(func.count()).select_from(TrainingJob).where(*conditions)) or 0
    rows = session.scalars(
        select(TrainingJob)
        .where(*conditions)
        .order_by(TrainingJob.created_at.desc(), TrainingJob.id)
        .limit(limit)
        .offset(offset)
    ).all()
    return JobPage(items=list(rows), total=int(total))


def cancel_job(*, session: Session, job_id: str) -> CancelOutcome:
    """Cancel a job: a queued job becomes ``cancelled`` at once; a running job gets
    ``cancel_requested`` and its process stops at the next batch. Cancelling a running job
    twice is harmless.

    Raises:
        NotFound: no such job.
        Conflict: the job already ended (succeeded, failed or cancelled).
    """
    job = session.get(TrainingJob, job_id, with_for_update=is_postgres(session))
    if job is None:
        raise NotFound(f"no training job {job_id!r}")
    status = JobStatus(job.status)
    if status.is_final:
        raise Conflict(f"training job {job_id!r} already ended ({status.value}); nothing to cancel")
    if status is JobStatus.QUEUED:
        job.status = JobStatus.CANCELLED.value
        job.cancel_requested = True
        job.finished_at = utcnow()
        job.error = "cancelled before it started"
        session.flush()
        _abort_task(session, job_id)
        return CancelOutcome(job=job, immediate=True)
    job.cancel_requested = True
    session.flush()
    _abort_task(session, job_id)
    return CancelOutcome(job=job, immediate=False)


def _abort_task(session: Session, job_id: str) -> None:
    """procrastinate: cancel the queued task or ask the running one to abort (the child
    also polls ``cancel_requested``)."""
    if engine.uses_engine(session):
        engine.abort_job(session, job_id)


def count_jobs_by_status(*, session: Session) -> dict[str, int]:
    """Number of jobs in each status (every status present, zeros included)."""
    counts = {s.value: 0 for s in JobStatus}
    for status, n in session.execute(
        select(TrainingJob.status, func.count()).group_by(TrainingJob.status)
    ):
        counts[str(status)] = int(n)
    return counts

"""Training-job service: the database is the queue.

Every function is keyword-only and works in the session it is given; the caller commits
(``app.core.db.session_scope`` / ``commit``), except :func:`recover_interrupted_jobs`, which
opens its own transaction because it runs at start-up, before any request.

States and transitions (docs/service.md draws them)::

    queued ──claim──> running ──> succeeded | failed | cancelled
       │                 │
       └──cancel──> cancelled    running ──owner dead, attempts < max──> queued (requeued)
                                 running ──owner dead, attempts = max──> failed

Claiming is one ``UPDATE ... WHERE id = (SELECT id ... LIMIT 1) RETURNING id`` statement: on
PostgreSQL the sub-select takes ``FOR UPDATE SKIP LOCKED``, so concurrent claimers skip each
other's rows instead of queueing behind them; on SQLite the single statement is atomic because
SQLite serialises writers. Either way a job is claimed by exactly one owner.

Liveness: the claimer records itself as owner (host, pid, and a random per-process token) and
refreshes ``heartbeat_at`` while it supervises the job. An owner is dead when it is on this
host and its pid is gone (or is this very pid with another token: a restarted container is
PID 1 again), or when its heartbeat is older than ``stale_after_s``. Writes from the child
process are fenced by the token: a late child of a dead owner cannot overwrite a requeued job.
"""

from __future__ import annotations

import math
import os
import socket
import uuid
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, is_dataclass
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import func, select, text, update
from sqlalchemy.orm import Session, sessionmaker

from app.core.db import session_scope, utcnow
from app.core.errors import Conflict, InvalidInput, NotFound
from app.datasets.models import Dataset
from app.jobs.models import JobKind, JobStatus, TrainingJob

__all__ = [
    "DEFAULT_MAX_ATTEMPTS",
    "DEFAULT_STALE_AFTER_S",
    "HISTORY_LIMIT",
    "JOBS_CHANNEL",
    "CancelOutcome",
    "JobOwner",
    "JobPage",
    "JobResult",
    "RecoveryReport",
    "cancel_job",
    "cancel_requested",
    "claim_next_job",
    "count_jobs_by_status",
    "finish_job",
    "get_job",
    "heartbeat",
    "jsonable",
    "list_jobs",
    "notify_job_queued",
    "record_progress",
    "recover_interrupted_jobs",
    "release_jobs",
    "set_child_pid",
    "submit_job",
    "with_history",
]

HISTORY_LIMIT = 2000
"""Most per-epoch entries a job's ``progress["history"]`` keeps (the latest ones)."""

_HISTORY_KEYS = ("epoch", "loss", "validation", "learning_rate", "elapsed_s")

DEFAULT_MAX_ATTEMPTS = 2
"""A job is run at most this often: an interrupted first attempt is requeued once, an
interrupted second attempt fails ("requeue once, then fail")."""

DEFAULT_STALE_AFTER_S = 60.0
"""An owner whose heartbeat is older than this is taken for dead by other hosts (owners
refresh it every few seconds; hosts' clocks must agree to well within this)."""

_ERROR_MAX_CHARS = 4000

JOBS_CHANNEL = "hpinn_jobs"
"""PostgreSQL notification channel: a job was queued (``app.jobs.notify`` listens)."""

_PROCESS_TOKEN = uuid.uuid4().hex
"""Identity of this process as a job owner (see the module docstring)."""


@dataclass(frozen=True)
class JobOwner:
    """A process that claims and supervises jobs."""

    host: str
    pid: int
    token: str

    @classmethod
    def current(cls) -> JobOwner:
        """The calling process."""
        return cls(host=socket.gethostname(), pid=os.getpid(), token=_PROCESS_TOKEN)

    def __str__(self) -> str:
        return f"{self.host}:{self.pid}"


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


@dataclass(frozen=True)
class JobResult:
    """What a succeeded job produced: the registered model version."""

    model_name: str
    model_version: str
    sha256: str


@dataclass(frozen=True)
class RecoveryReport:
    """Job ids changed by :func:`recover_interrupted_jobs`, by the state they were moved to."""

    requeued: list[str] = field(default_factory=list)
    failed: list[str] = field(default_factory=list)
    cancelled: list[str] = field(default_factory=list)

    @property
    def changed(self) -> int:
        return len(self.requeued) + len(self.failed) + len(self.cancelled)


# ---------------------------------------------------------------------------------------------
# API-side functions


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
    notify_job_queued(session)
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
    job = session.get(TrainingJob, job_id, with_for_update=_for_update(session))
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
        return CancelOutcome(job=job, immediate=True)
    job.cancel_requested = True
    session.flush()
    return CancelOutcome(job=job, immediate=False)


def count_jobs_by_status(*, session: Session) -> dict[str, int]:
    """Number of jobs in each status (every status present, zeros included)."""
    counts = {s.value: 0 for s in JobStatus}
    for status, n in session.execute(
        select(TrainingJob.status, func.count()).group_by(TrainingJob.status)
    ):
        counts[str(status)] = int(n)
    return counts


# ---------------------------------------------------------------------------------------------
# Owner-side functions (JobRuntime / worker)


def claim_next_job(*, session: Session, owner: JobOwner) -> TrainingJob | None:
    """Move the oldest queued job to ``running`` under ``owner`` and return it, or None.

    One statement (see the module docstring), so two claimers never get the same job. The
    caller commits; on PostgreSQL the row stays locked until then.
    """
    candidate = (
        select(TrainingJob.id)
        .where(TrainingJob.status == JobStatus.QUEUED.value)
        .order_by(TrainingJob.created_at, TrainingJob.id)
        .limit(1)
    )
    if _for_update(session):
        candidate = candidate.with_for_update(skip_locked=True)
    now = utcnow()
    claimed_id = session.execute(
        update(TrainingJob)
        .where(
            TrainingJob.id == candidate.scalar_subquery(),
            TrainingJob.status == JobStatus.QUEUED.value,
        )
        .values(
            status=JobStatus.RUNNING.value,
            owner_host=owner.host,
            owner_pid=owner.pid,
            owner_token=owner.token,
            child_pid=None,
            started_at=now,
            heartbeat_at=now,
            attempts=TrainingJob.attempts + 1,
        )
        .returning(TrainingJob.id)
        .execution_options(synchronize_session=False)
    ).scalar_one_or_none()
    if claimed_id is None:
        return None
    return session.get(TrainingJob, claimed_id, populate_existing=True)


def set_child_pid(*, session: Session, job_id: str, owner: JobOwner, child_pid: int) -> None:
    """Record the pid of the process running ``job_id``."""
    session.execute(
        update(TrainingJob)
        .where(TrainingJob.id == job_id, TrainingJob.owner_token == owner.token)
        .values(child_pid=child_pid)
        .execution_options(synchronize_session=False)
    )


def heartbeat(*, session: Session, owner: JobOwner, job_ids: Sequence[str]) -> set[str]:
    """Refresh the heartbeat of the running jobs ``job_ids`` owned by ``owner``.

    Returns the ids of those jobs whose cancellation was requested.
    """
    if not job_ids:
        return set()
    owned = (
        TrainingJob.id.in_(list(job_ids)),
        TrainingJob.owner_token == owner.token,
        TrainingJob.status == JobStatus.RUNNING.value,
    )
    session.execute(
        update(TrainingJob)
        .where(*owned)
        .values(heartbeat_at=utcnow())
        .execution_options(synchronize_session=False)
    )
    rows = session.scalars(select(TrainingJob.id).where(*owned, TrainingJob.cancel_requested))
    return set(rows)


def release_jobs(
    *,
    session: Session,
    owner: JobOwner,
    job_ids: Sequence[str],
    reason: str,
    max_attempts: int = DEFAULT_MAX_ATTEMPTS,
    count_attempt: bool = True,
) -> RecoveryReport:
    """Apply the restart policy to running jobs of ``owner`` whose process has stopped.

    With ``count_attempt=False`` (the child stopped cleanly for a shutdown and saved its
    state) the interrupted start is not counted and the job is requeued. Returns what changed.
    """
    report = RecoveryReport()
    if not job_ids:
        return report
    stmt = select(TrainingJob).where(
        TrainingJob.id.in_(list(job_ids)),
        TrainingJob.owner_token == owner.token,
        TrainingJob.status == JobStatus.RUNNING.value,
    )
    if _for_update(session):
        stmt = stmt.with_for_update()
    jobs = session.scalars(stmt).all()
    for job in jobs:
        if not count_attempt:
            job.attempts = max(0, job.attempts - 1)
        _apply_restart_policy(job, reason=reason, max_attempts=max_attempts, report=report)
    session.flush()
    return report


def recover_interrupted_jobs(
    session_factory: sessionmaker[Session],
    *,
    owner: JobOwner | None = None,
    stale_after_s: float = DEFAULT_STALE_AFTER_S,
    max_attempts: int = DEFAULT_MAX_ATTEMPTS,
    reason: str = "interrupted by service restart",
) -> RecoveryReport:
    """Find ``running`` jobs whose owner is dead and apply the restart policy to each:

    * cancellation requested -> ``cancelled``;
    * ``attempts < max_attempts`` -> back to ``queued`` (it will be resumed from its last
      epoch checkpoint when the trainer supports it), the reason kept in ``error``;
    * otherwise -> ``failed`` with ``error = "<reason> ...; gave up after N attempts"``.

    Called at start-up by the API (local executor) and by every worker, and periodically by
    running owners, so a job is never left ``running`` without a live owner. Jobs of a live
    owner (``owner`` itself, or a fresh heartbeat elsewhere) are left alone.
    """
    me = owner or JobOwner.current()
    report = RecoveryReport()
    with session_scope(session_factory) as session:
        stmt = select(TrainingJob).where(TrainingJob.status == JobStatus.RUNNING.value)
        if _for_update(session):
            stmt = stmt.with_for_update(skip_locked=True)
        now = utcnow()
        for job in session.scalars(stmt).all():
            why = _dead_owner_reason(job, me=me, now=now, stale_after_s=stale_after_s)
            if why is not None:
                _apply_restart_policy(
                    job, reason=f"{reason}: {why}", max_attempts=max_attempts, report=report
                )
        if report.requeued:
            notify_job_queued(session)
    return report


# ---------------------------------------------------------------------------------------------
# Child-side functions (app.jobs.runner); every write is fenced by the owner token.


def _fenced(job_id: str, token: str) -> tuple[Any, ...]:
    return (
        TrainingJob.id == job_id,
        TrainingJob.owner_token == token,
        TrainingJob.status == JobStatus.RUNNING.value,
    )


def record_progress(
    *, session: Session, job_id: str, token: str, progress: Mapping[str, Any]
) -> bool:
    """Store the latest progress record (with its ``history``, see :func:`with_history`); False
    when the job is no longer ours to write."""
    result = session.execute(
        update(TrainingJob)
        .where(*_fenced(job_id, token))
        .values(progress=jsonable(dict(progress)))
        .execution_options(synchronize_session=False)
    )
    return bool(result.rowcount)  # type: ignore[attr-defined]


def with_history(
    record: Mapping[str, Any], previous: Mapping[str, Any] | None, *, limit: int = HISTORY_LIMIT
) -> dict[str, Any]:
    """``record`` (one epoch's progress) with ``history``: the per-epoch entries of
    ``previous`` (the job's stored progress, earlier attempts included) plus this epoch's.

    An entry holds the record's ``epoch``, ``loss``, ``validation``, ``learning_rate`` and
    ``elapsed_s``. Entries of ``previous`` at or after this epoch are dropped (a resumed attempt
    redoes the epochs after its saved state), and only the latest ``limit`` entries are kept.
    """
    earlier = (previous or {}).get("history") or []
    epoch = record.get("epoch")
    kept = [
        dict(e)
        for e in earlier
        if isinstance(e, Mapping)
        and isinstance(e.get("epoch"), int)
        and (not isinstance(epoch, int) or e["epoch"] < epoch)
    ]
    kept.append({k: record[k] for k in _HISTORY_KEYS if k in record})
    return {k: v for k, v in record.items() if k != "history"} | {"history": kept[-limit:]}


def cancel_requested(*, session: Session, job_id: str, token: str) -> bool:
    """True when the job was asked to stop, or is no longer ours (fenced off)."""
    row = session.execute(
        select(TrainingJob.cancel_requested, TrainingJob.owner_token, TrainingJob.status).where(
            TrainingJob.id == job_id
        )
    ).one_or_none()
    if row is None:
        return True
    requested, owner_token, status = row
    return bool(requested) or owner_token != token or status != JobStatus.RUNNING.value


def finish_job(
    *,
    session: Session,
    job_id: str,
    token: str,
    status: JobStatus,
    error: str | None = None,
    result: JobResult | None = None,
    progress: Mapping[str, Any] | None = None,
) -> bool:
    """Move a running job of ``token`` to a final ``status``; False when fenced off."""
    if not status.is_final:
        raise ValueError(f"finish_job: status must be final, got {status.value!r}")
    values: dict[str, Any] = {
        "status": status.value,
        "finished_at": utcnow(),
        "error": _clip(error),
    }
    if result is not None:
        values |= {
            "result_model_name": result.model_name,
            "result_model_version": result.model_version,
            "result_sha256": result.sha256,
        }
    if progress is not None:
        values["progress"] = jsonable(dict(progress))
    outcome = session.execute(
        update(TrainingJob)
        .where(*_fenced(job_id, token))
        .values(**values)
        .execution_options(synchronize_session=False)
    )
    return bool(outcome.rowcount)  # type: ignore[attr-defined]


# ---------------------------------------------------------------------------------------------
# helpers


def notify_job_queued(session: Session) -> None:
    """``NOTIFY hpinn_jobs`` in the session's transaction, delivered when it commits
    (PostgreSQL; nothing on SQLite)."""
    if _for_update(session):
        session.execute(text(f"NOTIFY {JOBS_CHANNEL}"))


def jsonable(value: Any) -> Any:
    """``value`` as plain JSON: dataclasses, NamedTuples and mappings become objects, tensors
    and numpy values numbers or lists; NaN and ±Inf become None (JSON has no such numbers)."""
    if value is None or isinstance(value, bool | str | int):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if is_dataclass(value) and not isinstance(value, type):
        return jsonable(asdict(value))
    if isinstance(value, tuple) and hasattr(value, "_asdict"):
        return jsonable(value._asdict())
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple | set | frozenset):
        return [jsonable(v) for v in value]
    if isinstance(value, datetime):
        return value.isoformat()
    tolist = getattr(value, "tolist", None)  # torch.Tensor, numpy arrays and scalars
    if callable(tolist):
        return jsonable(tolist())
    if hasattr(value, "__fspath__"):
        return os.fspath(value)
    return str(value)


def _clip(text: str | None) -> str | None:
    if text is None or len(text) <= _ERROR_MAX_CHARS:
        return text
    return text[: _ERROR_MAX_CHARS - 15] + " ... (clipped)"


def _for_update(session: Session) -> bool:
    return session.get_bind().dialect.name == "postgresql"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by another user
        return True
    return True


def _dead_owner_reason(
    job: TrainingJob, *, me: JobOwner, now: datetime, stale_after_s: float
) -> str | None:
    """Why the owner of the running ``job`` is taken for dead, or None when it may be alive."""
    if job.owner_token == me.token:
        return None
    where = f"{job.owner_host}:{job.owner_pid}"
    if job.owner_host is None or job.owner_pid is None:
        return "no owner recorded"
    if job.owner_host == me.host:
        if job.owner_pid == me.pid:
            return f"owner {where} was an earlier process with this pid"
        if not _pid_alive(job.owner_pid):
            return f"owner process {where} is gone"
    if job.heartbeat_at is None or now - job.heartbeat_at > timedelta(seconds=stale_after_s):
        beat = job.heartbeat_at.isoformat() if job.heartbeat_at else "never"
        return f"owner {where} sent no heartbeat for over {stale_after_s:g} s (last: {beat})"
    return None


def _apply_restart_policy(
    job: TrainingJob, *, reason: str, max_attempts: int, report: RecoveryReport
) -> None:
    now = utcnow()
    common = {"owner_host": None, "owner_pid": None, "owner_token": None, "child_pid": None}
    for key, value in common.items():
        setattr(job, key, value)
    if job.cancel_requested:
        job.status = JobStatus.CANCELLED.value
        job.finished_at = now
        job.error = _clip(f"cancelled; its process ended without reporting ({reason})")
        report.cancelled.append(job.id)
    elif job.attempts < max_attempts:
        job.status = JobStatus.QUEUED.value
        job.error = _clip(f"requeued ({job.attempts} of {max_attempts} attempts used): {reason}")
        report.requeued.append(job.id)
    else:
        job.status = JobStatus.FAILED.value
        job.finished_at = now
        job.error = _clip(f"{reason}; gave up after {job.attempts} of {max_attempts} attempts")
        report.failed.append(job.id)

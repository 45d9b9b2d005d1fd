"""The in-process job queue: the database row is the queue entry (``job_executor="local"``,
and SQLite in general; on PostgreSQL with ``worker`` the task engine of :mod:`app.jobs.engine`
dispatches instead).

Claiming is one ``UPDATE ... WHERE id = (SELECT id ... LIMIT 1) RETURNING id`` statement: on
PostgreSQL the sub-select takes ``FOR UPDATE SKIP LOCKED``, so concurrent claimers skip each
other's rows instead of queueing behind them; on SQLite the single statement is atomic because
SQLite serialises writers. Either way a job is claimed by exactly one owner.

Liveness: the claimer records itself as owner (host, pid, and a random per-process token) and
refreshes ``heartbeat_at`` while it supervises the job. An owner is dead when it is on this
host and its pid is gone (or is this very pid with another token: a restarted container is
PID 1 again), or when its heartbeat is older than ``stale_after_s``; its jobs then go through
the restart policy (:mod:`app.jobs.policy`). The child's writes are fenced by the token
(:mod:`app.jobs.fenced`).
"""

from __future__ import annotations

import os
import socket
import uuid
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime, timedelta

from sqlalchemy import select, update
from sqlalchemy.orm import Session, sessionmaker

from app.core.db import session_scope, utcnow
from app.jobs.models import JobStatus, TrainingJob
from app.jobs.policy import DEFAULT_MAX_ATTEMPTS, RecoveryReport, apply_restart_policy
from app.jobs.records import is_postgres

__all__ = [
    "DEFAULT_STALE_AFTER_S",
    "JobOwner",
    "claim_next_job",
    "heartbeat",
    "recover_interrupted_jobs",
    "release_jobs",
    "set_child_pid",
]

DEFAULT_STALE_AFTER_S = 60.0
"""An owner whose heartbeat is older than this is taken for dead by other hosts (owners
refresh it every few seconds; hosts' clocks must agree to well within this)."""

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
    if is_postgres(session):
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
    if is_postgres(session):
        stmt = stmt.with_for_update()
    jobs = session.scalars(stmt).all()
    for job in jobs:
        if not count_attempt:
            job.attempts = max(0, job.attempts - 1)
        apply_restart_policy(job, reason=reason, max_attempts=max_attempts, report=report)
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
    """Find ``running`` jobs whose owner is dead and apply the restart policy
    (:mod:`app.jobs.policy`) to each; opens its own transaction (it runs at start-up too).

    Called at start-up by the API (local executor) and by every in-process worker, and
    periodically by running owners, so a job is never left ``running`` without a live owner.
    Jobs of a live owner (``owner`` itself, or a fresh heartbeat elsewhere) are left alone.
    """
    me = owner or JobOwner.current()
    report = RecoveryReport()
    with session_scope(session_factory) as session:
        stmt = select(TrainingJob).where(TrainingJob.status == JobStatus.RUNNING.value)
        if is_postgres(session):
            stmt = stmt.with_for_update(skip_locked=True)
        now = utcnow()
        for job in session.scalars(stmt).all():
            why = _dead_owner_reason(job, me=me, now=now, stale_after_s=stale_after_s)
            if why is not None:
                apply_restart_policy(
                    job, reason=f"{reason}: {why}", max_attempts=max_attempts, report=report
                )
    return report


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

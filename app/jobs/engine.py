"""The task engine on PostgreSQL: procrastinate dispatches training jobs to ``hpinn worker``.

Used when ``Settings.uses_task_engine`` (PostgreSQL, ``HPINN_JOB_EXECUTOR=worker``,
``HPINN_JOB_ENGINE=procrastinate``); SQLite and the local executor keep the in-process
``JobRuntime`` (:mod:`app.jobs.runtime`, :mod:`app.jobs.queue`).

* :func:`defer_job` runs in the transaction of the job row (``submit_job``, and every requeue):
  procrastinate's ``defer`` is given the session's own psycopg connection, so the task and the
  row commit or roll back together; procrastinate's trigger sends the NOTIFY that wakes a
  listening worker. The task's ``queueing_lock`` is the job id: one queued task per job.
* :func:`train` (task ``hpinn.train``) claims *that* job row (``queued`` -> ``running``; a row
  still ``running`` belongs to an attempt whose worker stalled and goes through the restart
  policy first), spawns one child with the existing runner and supervises it until it exits;
  the job record (status, progress, result, reasons) stays ours. It runs whatever job the row
  is: the child dispatches. Retried by procrastinate with exponential backoff only for
  infrastructure faults (``OperationalError``/``InterfaceError`` before the child runs).
* Cancel: :func:`abort_job` asks procrastinate to abort (a queued task is cancelled) beside
  our ``cancel_requested`` flag, which the child polls; a child that ignores it is terminated
  after ``cancel_grace_s``. A worker's shutdown aborts with reason ``shutdown``: the child saves
  its state (SIGTERM), the job is requeued without using an attempt and deferred again.
* Stalled workers: procrastinate workers beat every third of ``HPINN_JOB_STALLED_AFTER_S``; the
  periodic task :func:`retry_stalled` (every 10 s) retries the tasks of workers silent for
  longer, so the job resumes elsewhere from its published state (attempts counted, at most
  ``DEFAULT_MAX_ATTEMPTS``). :func:`prune_outputs` (hourly) prunes old job outputs and
  procrastinate's finished tasks older than a day.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass
from typing import Any

import procrastinate
import psycopg
from procrastinate.exceptions import AlreadyEnqueued
from procrastinate.job_context import AbortReason, JobContext
from procrastinate.manager import JobManager
from procrastinate.tasks import configure_task
from sqlalchemy import text
from sqlalchemy.engine import make_url
from sqlalchemy.exc import InterfaceError, OperationalError
from sqlalchemy.orm import Session, sessionmaker

from app.core.db import session_scope, utcnow
from app.core.settings import Settings
from app.jobs.models import JobStatus, TrainingJob
from app.jobs.policy import DEFAULT_MAX_ATTEMPTS, RecoveryReport, apply_restart_policy
from app.jobs.queue import JobOwner, release_jobs, set_child_pid

__all__ = [
    "QUEUE",
    "TRAIN_TASK",
    "Supervisor",
    "abort_job",
    "claim_job",
    "configure",
    "connector_for",
    "defer_job",
    "libpq_url",
    "tasks",
    "uses_engine",
    "worker_options",
]

_log = logging.getLogger("hpinn.service.jobs.engine")

TRAIN_TASK = "hpinn.train"
QUEUE = "hpinn"
_INFO_KEY = "hpinn_task_engine"
TASKS_KEPT_H = 24
"""Hours procrastinate's finished tasks are kept (``prune_outputs`` deletes older ones)."""
_POLL_S = 0.5
"""Seconds between two looks at a supervised child (exit, abort request)."""

tasks = procrastinate.App(connector=procrastinate.PsycopgConnector())
"""The task definitions; the worker binds a real connector (``replace_connector``)."""

_in_session = JobManager(procrastinate.SyncPsycopgConnector())
"""Defers and aborts through a session's own connection (no pool of its own is opened), in
the API and in a worker alike (the worker's connector is asynchronous)."""


def libpq_url(database_url: str) -> str:
    """``database_url`` (SQLAlchemy's) as a libpq connection string for psycopg."""
    url = make_url(database_url).set(drivername="postgresql")
    return url.render_as_string(hide_password=False)


def configure(factory: sessionmaker[Session], settings: Settings) -> bool:
    """Make the sessions of ``factory`` dispatch jobs through procrastinate when
    ``settings.uses_task_engine``; returns whether they do."""
    info = dict(factory.kw.get("info") or {})
    info[_INFO_KEY] = settings.uses_task_engine
    factory.configure(info=info)
    return settings.uses_task_engine


def uses_engine(session: Session) -> bool:
    """True when the session's factory was configured for the task engine."""
    return bool(session.info.get(_INFO_KEY))


def _connection(session: Session) -> psycopg.Connection[Any]:
    """The psycopg connection under the session, in its open transaction."""
    raw = session.connection().connection.driver_connection
    assert isinstance(raw, psycopg.Connection)
    return raw


def defer_job(session: Session, job_id: str) -> None:
    """Queue the task of ``job_id`` in the session's transaction (a no-op when one is queued)."""
    try:
        # in a savepoint (emitted by session.connection() inside the block): the insert that the
        # queueing lock refuses must not abort the caller's transaction
        with session.begin_nested():
            configure_task(
                name=TRAIN_TASK,
                job_manager=_in_session,
                queue=QUEUE,
                queueing_lock=job_id,
                connection=_connection(session),
            ).defer(job_id=job_id)
    except AlreadyEnqueued:
        _log.info("job %s: a task is already queued", job_id)


def abort_job(session: Session, job_id: str) -> int:
    """Ask procrastinate to abort the tasks of ``job_id`` (queued: cancelled; running: abort
    requested), in the session's transaction. Returns how many tasks were asked."""
    rows = session.execute(
        text(
            "SELECT id FROM procrastinate_jobs WHERE task_name = :task "
            "AND args->>'job_id' = :job AND status IN ('todo', 'doing')"
        ),
        {"task": TRAIN_TASK, "job": job_id},
    ).scalars()
    conn = _connection(session)
    asked = 0
    for task_id in rows.all():
        asked += _in_session.cancel_job_by_id(int(task_id), abort=True, connection=conn)
    return asked


def claim_job(
    session: Session, job_id: str, owner: JobOwner, *, max_attempts: int = DEFAULT_MAX_ATTEMPTS
) -> TrainingJob | None:
    """Move the job ``job_id`` to ``running`` under ``owner`` and return it; None when there
    is nothing to run (gone, ended, or failed by the restart policy).

    A row still ``running`` was left by an attempt whose worker stalled (procrastinate retried
    its task): the restart policy decides first whether it runs again.
    """
    job = session.get(TrainingJob, job_id, with_for_update=True, populate_existing=True)
    if job is None or JobStatus(job.status).is_final:
        return None
    if job.status == JobStatus.RUNNING.value:
        was = f"{job.owner_host}:{job.owner_pid}"
        report = RecoveryReport()
        apply_restart_policy(
            job,
            reason=f"its worker {was} stopped without settling it (stalled or interrupted)",
            max_attempts=max_attempts,
            report=report,
        )
        if not report.requeued:
            session.flush()
            return None
    now = utcnow()
    job.status = JobStatus.RUNNING.value
    job.owner_host, job.owner_pid, job.owner_token = owner.host, owner.pid, owner.token
    job.child_pid = None
    job.started_at = job.heartbeat_at = now
    job.attempts += 1
    session.flush()
    return job


@dataclass
class Supervisor:
    """What a worker's tasks need (``additional_context["hpinn"]``)."""

    settings: Settings
    factory: sessionmaker[Session]
    torch_threads: int = 1
    max_attempts: int = DEFAULT_MAX_ATTEMPTS
    cancel_grace_s: float = 30.0

    def run(self, job_id: str, abort_reason: Any) -> str | None:
        """Claim ``job_id``, run its child to the end, settle it; returns the job's status."""
        from app.jobs.runtime import settle_exit, start_child

        owner = JobOwner.current()
        with session_scope(self.factory) as session:
            job = claim_job(session, job_id, owner, max_attempts=self.max_attempts)
            status = None if job is None else job.status
            if job is None:
                row = session.get(TrainingJob, job_id)
                status = None if row is None else row.status
        if job is None:
            _log.info("job %s: nothing to run (%s)", job_id, status or "gone")
            return status
        process = start_child(self.factory, job_id, owner, self.settings, self.torch_threads)
        if process is None:
            return JobStatus.FAILED.value
        _log.info("job %s started in process %s", job_id, process.pid)
        self._record_pid(job_id, owner, process.pid)
        self._wait(process, abort_reason)
        code = process.exitcode if process.exitcode is not None else -9
        outcome = settle_exit(self.factory, job_id, owner.token, code)
        if not outcome.release:
            _log.info("job %s ended: %s (exit code %s)", job_id, outcome.status, code)
            return outcome.status
        with session_scope(self.factory) as session:
            report = release_jobs(
                session=session,
                owner=owner,
                job_ids=[job_id],
                reason=outcome.reason,
                max_attempts=self.max_attempts,
                count_attempt=outcome.count_attempt,
            )
            if report.requeued:
                defer_job(session, job_id)
        _log.info("job %s released (%s): %s", job_id, outcome.reason, report)
        return JobStatus.QUEUED.value if report.requeued else None

    def _record_pid(self, job_id: str, owner: JobOwner, pid: int | None) -> None:
        if pid is None:
            return
        try:
            with session_scope(self.factory) as session:
                set_child_pid(session=session, job_id=job_id, owner=owner, child_pid=pid)
        except (OperationalError, InterfaceError) as exc:  # informative only
            _log.warning("job %s: could not record the child's pid: %s", job_id, exc)

    def _wait(self, process: Any, abort_reason: Any) -> None:
        """Until the child exits: a shutdown abort sends it SIGTERM (it saves its state and
        exits 3); a cancel abort gives it ``cancel_grace_s`` to see the flag and stop."""
        cancel_seen: float | None = None
        terminated = False
        while process.exitcode is None:
            process.join(timeout=_POLL_S)
            reason = abort_reason()
            if reason is None or terminated:
                continue
            if reason == AbortReason.SHUTDOWN:
                _log.info("worker shutting down: stopping the child %s", process.pid)
                process.terminate()
                terminated = True
            elif cancel_seen is None:
                cancel_seen = time.monotonic()
            elif time.monotonic() - cancel_seen > self.cancel_grace_s:
                _log.warning("child %s ignored its cancel request; terminating it", process.pid)
                process.terminate()
                terminated = True
        process.join()


_INFRA_FAULTS = [OperationalError, InterfaceError, psycopg.OperationalError, psycopg.InterfaceError]


@tasks.task(
    name=TRAIN_TASK,
    queue=QUEUE,
    pass_context=True,
    retry=procrastinate.RetryStrategy(
        max_attempts=6, exponential_wait=2, retry_exceptions=_INFRA_FAULTS
    ),
)
def train(context: JobContext, job_id: str) -> str | None:
    """Run the job ``job_id`` (any kind: the child dispatches) on this worker."""
    supervisor: Supervisor = context.additional_context["hpinn"]
    return supervisor.run(job_id, context.abort_reason)


# croniter takes the seconds as the LAST of six fields ("*/10 * * * * *" would be every second
# of every tenth minute)
@tasks.periodic(cron="* * * * * */10", periodic_id="stalled")
@tasks.task(
    name="hpinn.retry_stalled",
    queue=QUEUE,
    priority=10,
    queueing_lock="hpinn.retry_stalled",
    pass_context=True,
)
async def retry_stalled(context: JobContext, timestamp: int) -> int:
    """Retry the training tasks of workers that stopped beating (their jobs resume elsewhere)."""
    supervisor: Supervisor = context.additional_context["hpinn"]
    manager = context.app.job_manager
    stalled = await manager.get_stalled_jobs(
        task_name=TRAIN_TASK, seconds_since_heartbeat=supervisor.settings.job_stalled_after_s
    )
    for task in stalled:
        _log.warning("task %s of a stalled worker (%s): retrying", task.id, task.task_kwargs)
        await manager.retry_job(task)
    return len(list(stalled))


@tasks.periodic(cron="17 * * * *", periodic_id="prune")
@tasks.task(
    name="hpinn.prune_outputs",
    queue=QUEUE,
    priority=10,
    queueing_lock="hpinn.prune_outputs",
    pass_context=True,
)
async def prune_outputs(context: JobContext, timestamp: int) -> int:
    """Hourly: prune the outputs of jobs that ended over a week ago (:mod:`app.artifacts.prune`)
    and procrastinate's own finished tasks older than a day (the job records stay)."""
    import asyncio

    from app.artifacts.prune import prune_job_outputs

    supervisor: Supervisor = context.additional_context["hpinn"]

    def prune() -> int:
        with session_scope(supervisor.factory) as session:
            report = prune_job_outputs(session, supervisor.settings.data_dir)
        if report.jobs:
            _log.info(
                "pruned the outputs of %d finished job(s), %d unused blob(s)",
                len(report.jobs),
                report.blobs_deleted,
            )
        return len(report.jobs)

    pruned = await asyncio.to_thread(prune)
    await context.app.job_manager.delete_old_jobs(
        nb_hours=TASKS_KEPT_H, include_failed=True, include_cancelled=True, include_aborted=True
    )
    return pruned


def worker_options(settings: Settings, supervisor: Supervisor) -> dict[str, Any]:
    """procrastinate ``run_worker`` options of ``hpinn worker``."""
    return {
        "queues": [QUEUE],
        "name": f"hpinn-{os.getpid()}",
        # the periodic tasks share the slots (priority 10: a free slot takes them first)
        "concurrency": settings.job_max_concurrency,
        "fetch_job_polling_interval": max(settings.job_poll_interval_s, 5.0),  # NOTIFY first
        "abort_job_polling_interval": 1.0,
        "shutdown_graceful_timeout": 0.5,  # then abort(shutdown): the children save their state
        "update_heartbeat_interval": max(1.0, settings.job_stalled_after_s / 3),
        "stalled_worker_timeout": settings.job_stalled_after_s,
        "additional_context": {"hpinn": supervisor},
    }


def connector_for(settings: Settings) -> procrastinate.PsycopgConnector:
    """A procrastinate connector (its own small pool) on the service database."""
    return procrastinate.PsycopgConnector(
        conninfo=libpq_url(settings.database_url), min_size=1, max_size=4
    )


def run_worker(settings: Settings, factory: sessionmaker[Session], *, torch_threads: int) -> None:
    """Run procrastinate's worker on queue ``hpinn`` until SIGTERM/SIGINT; blocks."""
    supervisor = Supervisor(settings=settings, factory=factory, torch_threads=torch_threads)
    with tasks.replace_connector(connector_for(settings)) as app, app.open():
        _log.info(
            "worker %s:%d (procrastinate) running up to %d job(s)",
            JobOwner.current().host,
            os.getpid(),
            settings.job_max_concurrency,
        )
        app.run_worker(**worker_options(settings, supervisor))

"""``hpinn worker``: run training jobs in a stand-alone process (the compose ``worker``).

On PostgreSQL (``Settings.uses_task_engine``) it is procrastinate's worker
(:mod:`app.jobs.engine`): jobs arrive by LISTEN/NOTIFY, stalled workers' jobs are retried
elsewhere, SIGTERM lets the children save their state and requeues their jobs. Otherwise (SQLite,
or ``HPINN_JOB_ENGINE=builtin``) it is the :class:`app.jobs.runtime.JobRuntime` claim loop the
API runs in a thread with ``job_executor="local"``: at start it applies the restart policy to
jobs of dead owners; on SIGTERM or SIGINT it stops claiming, lets its children save their
state, requeues their jobs and returns. Scale out by starting more.
"""

from __future__ import annotations

import logging
import signal
import threading
from types import FrameType

from sqlalchemy.orm import Session, sessionmaker

from app.artifacts import store as artifacts
from app.core.db import make_engine, make_session_factory
from app.core.settings import Settings
from app.jobs.queue import recover_interrupted_jobs
from app.jobs.runtime import JobRuntime, RuntimeOptions

__all__ = ["run_worker"]

_log = logging.getLogger("hpinn.service.worker")


def run_worker(settings: Settings, *, options: RuntimeOptions | None = None) -> None:
    """Run the worker until SIGTERM/SIGINT; blocks.

    Args:
        settings: the service settings; the worker uses ``database_url``, ``data_dir``,
            ``artifacts_url``, ``job_max_concurrency``, ``job_poll_interval_s``, ``job_engine``
            and ``job_stalled_after_s`` (a worker always executes jobs, whatever
            ``job_executor`` says; procrastinate dispatches when ``job_executor=worker``).
        options: runtime tuning (torch threads per job, heartbeat, grace periods).
    """
    options = options or RuntimeOptions()
    engine = make_engine(settings.database_url)
    try:
        factory = make_session_factory(engine)
        artifacts.configure(factory, settings.artifacts_url)
        if settings.uses_task_engine:
            from app.jobs import engine as task_engine

            task_engine.configure(factory, settings)  # a requeue defers the task again
            task_engine.run_worker(settings, factory, torch_threads=options.torch_threads)
            _log.info("worker stopped")
            return
        _run_builtin(settings, factory, options)
    finally:
        engine.dispose()


def _run_builtin(
    settings: Settings, session_factory: sessionmaker[Session], options: RuntimeOptions
) -> None:
    report = recover_interrupted_jobs(session_factory)
    if report.changed:
        _log.warning(
            "recovered interrupted jobs: requeued %s, failed %s, cancelled %s",
            report.requeued,
            report.failed,
            report.cancelled,
        )
    runtime = JobRuntime(settings, session_factory, options=options)

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        _log.info("worker: signal %d, stopping", signum)
        runtime.request_stop()

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, on_signal)
        signal.signal(signal.SIGINT, on_signal)
    _log.info(
        "worker %s polling every %.1f s for up to %d job(s)",
        runtime.owner,
        settings.job_poll_interval_s,
        settings.job_max_concurrency,
    )
    runtime.run_until_stopped()
    runtime.stop()
    _log.info("worker stopped")

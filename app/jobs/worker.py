"""``hpinn worker``: claim training jobs from the database in a stand-alone process.

The same :class:`app.jobs.runtime.JobRuntime` loop that the API runs in a thread with
``job_executor="local"``, here in the main thread of its own process (the compose ``worker``
service; scale out by starting more). At start it applies the restart policy to jobs of dead
owners; on SIGTERM or SIGINT it stops claiming, lets its children save their state, requeues
their jobs and returns.
"""

from __future__ import annotations

import logging
import signal
import threading
from types import FrameType

from app.artifacts import store as artifacts
from app.core.db import make_engine, make_session_factory
from app.core.settings import Settings
from app.jobs.notify import NotifiedJobRuntime
from app.jobs.queue import recover_interrupted_jobs
from app.jobs.runtime import JobRuntime, RuntimeOptions

__all__ = ["run_worker"]

_log = logging.getLogger("hpinn.service.worker")


def run_worker(settings: Settings, *, options: RuntimeOptions | None = None) -> None:
    """Run the claim loop until SIGTERM/SIGINT; blocks.

    Args:
        settings: the service settings; the worker uses ``database_url``, ``data_dir``,
            ``job_max_concurrency`` and ``job_poll_interval_s`` (``job_executor`` is ignored:
            a worker always executes jobs).
        options: runtime tuning (torch threads per job, heartbeat, grace periods).
    """
    engine = make_engine(settings.database_url)
    try:
        factory = make_session_factory(engine)
        artifacts.configure(factory, settings.artifacts_url)  # the hourly prune of job outputs
        report = recover_interrupted_jobs(factory)
        if report.changed:
            _log.warning(
                "recovered interrupted jobs: requeued %s, failed %s, cancelled %s",
                report.requeued,
                report.failed,
                report.cancelled,
            )
        notified = settings.job_notify and not settings.is_sqlite
        runtime_class = NotifiedJobRuntime if notified else JobRuntime  # LISTEN/NOTIFY wake-up
        runtime = runtime_class(settings, factory, options=options)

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
    finally:
        engine.dispose()

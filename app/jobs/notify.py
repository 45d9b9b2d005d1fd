"""Job pick-up by PostgreSQL LISTEN/NOTIFY instead of waiting out the poll interval.

:func:`notify_job_queued` (called by :func:`app.jobs.service.submit_job` and by the restart
policy when it requeues; it lives in :mod:`app.jobs.queue`) sends ``NOTIFY hpinn_jobs`` in
the caller's transaction, so PostgreSQL delivers it when the job row commits.
:class:`NotifiedJobRuntime` is the worker's :class:`~app.jobs.runtime.JobRuntime` with one
more thread holding ``LISTEN hpinn_jobs`` on
its own autocommit connection: a notification wakes the supervisor loop at once, and the poll
interval remains the fallback (a notification lost while the listener reconnects is caught by
the next poll). SQLite has no notifications: nothing changes there. Once an hour the loop
also prunes the outputs of jobs that ended over a week ago (:mod:`app.artifacts.prune`).
"""

from __future__ import annotations

import logging
import threading
import time

from sqlalchemy.engine import make_url
from sqlalchemy.exc import SQLAlchemyError

from app.artifacts.prune import prune_job_outputs
from app.core.db import session_scope
from app.jobs.queue import JOBS_CHANNEL as CHANNEL
from app.jobs.queue import notify_job_queued
from app.jobs.runtime import JobRuntime

__all__ = ["CHANNEL", "NotifiedJobRuntime", "notify_job_queued"]

_log = logging.getLogger("hpinn.service.jobs")

PRUNE_INTERVAL_S = 3600.0
"""Seconds between two prunes of finished jobs' outputs by a worker."""


def _libpq_url(database_url: str) -> str:
    url = make_url(database_url).set(drivername="postgresql")
    return url.render_as_string(hide_password=False)


class NotifiedJobRuntime(JobRuntime):
    """A :class:`JobRuntime` whose loop also wakes on ``NOTIFY hpinn_jobs`` (PostgreSQL)."""

    def _init_wake(self) -> None:
        if not hasattr(self, "_wake"):
            self._wake = threading.Event()
            self._listener: threading.Thread | None = None

    def run_until_stopped(self) -> None:
        self._init_wake()
        self._listener = threading.Thread(target=self._listen, name="hpinn-job-listen", daemon=True)
        self._listener.start()
        while not self._stop.is_set():
            self._wake.clear()
            try:
                self.poll_once()
            except SQLAlchemyError as exc:  # database briefly unreachable: retry next poll
                _log.warning("job runtime: database error, retrying: %s", exc)
            except Exception:
                _log.exception("job runtime: unexpected error, retrying")
            self._maybe_prune()
            self._wake.wait(self.settings.job_poll_interval_s)

    def _maybe_prune(self) -> None:
        """Once an hour: :func:`app.artifacts.prune.prune_job_outputs` (the periodic task)."""
        now = time.monotonic()
        if now < getattr(self, "_next_prune", 0.0):
            return
        self._next_prune = now + PRUNE_INTERVAL_S
        try:
            with session_scope(self.session_factory) as session:
                report = prune_job_outputs(session, self.settings.data_dir)
        except SQLAlchemyError as exc:
            _log.warning("job runtime: pruning job outputs failed, next hour again: %s", exc)
            return
        if report.jobs:
            _log.info(
                "pruned the outputs of %d finished job(s), %d unused blob(s)",
                len(report.jobs),
                report.blobs_deleted,
            )

    def request_stop(self) -> None:
        super().request_stop()
        self._init_wake()
        self._wake.set()

    def stop(self) -> None:
        self._init_wake()
        self._stop.set()
        self._wake.set()
        super().stop()

    def _listen(self) -> None:
        import psycopg

        backoff = 0.5
        while not self._stop.is_set():
            try:
                with psycopg.connect(
                    _libpq_url(self.settings.database_url), autocommit=True, connect_timeout=5
                ) as conn:
                    conn.execute(f"LISTEN {CHANNEL}")
                    _log.info("job runtime: listening on %s", CHANNEL)
                    backoff = 0.5
                    self._wake.set()  # poll once now: a job may have come while not listening
                    while not self._stop.is_set():
                        for _ in conn.notifies(timeout=1.0, stop_after=1):
                            self._wake.set()
            except psycopg.Error as exc:
                _log.warning("job runtime: LISTEN connection lost (%s); polling meanwhile", exc)
                time.sleep(backoff)
                backoff = min(backoff * 2, 10.0)

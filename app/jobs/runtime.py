"""``JobRuntime``: the claim loop that runs training jobs in spawned child processes.

One supervisor thread per runtime (inside the API process for ``job_executor="local"``, or the
main thread of ``hpinn worker``) repeats, every ``settings.job_poll_interval_s``:

1. **reap** children that exited: a job a child left ``running`` is finished here: killed
   from outside the job (SIGKILL of the out-of-memory killer, SIGTERM/SIGINT/SIGHUP) it is
   requeued once to resume from its saved state (restart policy, ``max_attempts``), the reason
   naming the signal and exit code; crashed otherwise (another signal, a non-zero exit code)
   it is ``failed`` with the signal or code named; ``cancelled`` if that was asked;
   a child that stopped for shutdown (exit 3) has its job requeued without using an attempt;
2. **heartbeat** the jobs it owns (every few seconds) and enforce cancellation: a child that
   does not stop within ``cancel_grace_s`` after a cancel request is terminated;
3. **recover** now and then (every ``recover_interval_s``) jobs of dead owners elsewhere, so a
   crashed worker's jobs are requeued or failed by any live process;
4. **claim** queued jobs while fewer than ``settings.job_max_concurrency`` children run, and
   start a "spawn" child for each (:func:`app.jobs.runner.run_job_process`).

The API's event loop never waits on any of this: the thread only talks to the database and to
its children. :meth:`JobRuntime.stop` asks children to stop (SIGTERM: the trainer saves its
state), waits ``shutdown_grace_s``, kills what is left and applies the restart policy.
"""

from __future__ import annotations

import logging
import multiprocessing
import signal
import threading
import time
from dataclasses import dataclass
from multiprocessing.process import BaseProcess

from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from app.core.db import session_scope
from app.core.metrics import Metrics, observe_job_status
from app.core.settings import Settings
from app.jobs import queue
from app.jobs.fenced import finish_job
from app.jobs.models import JobStatus, TrainingJob
from app.jobs.policy import DEFAULT_MAX_ATTEMPTS, RecoveryReport
from app.jobs.runner import EXIT_SHUTDOWN, JobLaunch, run_job_process

__all__ = [
    "ExitOutcome",
    "JobRuntime",
    "RuntimeOptions",
    "describe_exit",
    "is_external_cause",
    "settle_exit",
    "start_child",
]

_log = logging.getLogger("hpinn.service.jobs")


_EXTERNAL_SIGNALS = {signal.SIGKILL, signal.SIGTERM, signal.SIGINT, signal.SIGHUP}
"""Signals that stop a training child from outside the job (the kernel's out-of-memory killer
sends SIGKILL; an operator or an orchestrator SIGTERM/SIGKILL): the job is retried."""


def describe_exit(code: int) -> str:
    """How a child process ended, naming the signal and the exit code (``exitcode`` of
    :mod:`multiprocessing`: negative for a signal)."""
    if code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        hint = " (out of memory, or killed from outside)" if -code == signal.SIGKILL else ""
        return f"was killed by {name} (signal {-code}, exit code {code}){hint}"
    return f"exited with code {code}"


def is_external_cause(code: int) -> bool:
    """True when exit ``code`` means the child was stopped from outside the job (a signal of
    :data:`_EXTERNAL_SIGNALS`), so a retry from the saved state may succeed."""
    return code < 0 and -code in {int(s) for s in _EXTERNAL_SIGNALS}


@dataclass(frozen=True)
class ExitOutcome:
    """What :func:`settle_exit` made of a child's exit.

    Attributes:
        status: the job's status afterwards when it is settled (final, or what the child left),
            None when it must be released.
        release: the restart policy must be applied (``release_jobs``): the child stopped for
            a shutdown (``count_attempt`` False) or was killed from outside (True).
        reason: why, for the job's ``error``.
    """

    status: str | None
    release: bool = False
    count_attempt: bool = True
    reason: str = ""


def start_child(
    factory: sessionmaker[Session],
    job_id: str,
    owner: queue.JobOwner,
    settings: Settings,
    torch_threads: int,
) -> BaseProcess | None:
    """Start the spawned child that runs ``job_id`` (claimed by ``owner``) with the runner;
    ``None`` when the process cannot start — the job is then failed, fenced by the owner's
    token. Shared by the builtin runtime and procrastinate's task."""
    launch = JobLaunch(
        job_id=job_id,
        owner_token=owner.token,
        parent_pid=owner.pid,
        settings=settings,
        torch_threads=torch_threads,
    )
    process = multiprocessing.get_context("spawn").Process(
        target=run_job_process, args=(launch,), name=f"hpinn-job-{job_id[:8]}"
    )
    try:
        process.start()
    except Exception as exc:
        _log.exception("could not start the process of job %s", job_id)
        with session_scope(factory) as session:
            finish_job(
                session=session,
                job_id=job_id,
                token=owner.token,
                status=JobStatus.FAILED,
                error=f"could not start the training process: {exc}",
            )
        return None
    return process


def settle_exit(factory: sessionmaker[Session], job_id: str, token: str, code: int) -> ExitOutcome:
    """Settle the job of a child that exited with ``code`` (see the module docstring, step 1):
    a job the child left ``running`` is finished ``failed`` (crash) or ``cancelled`` (asked),
    or handed back for the restart policy (shutdown exit 3, or killed from outside)."""
    if code == EXIT_SHUTDOWN:
        return ExitOutcome(None, release=True, count_attempt=False, reason="stopped for a shutdown")
    with session_scope(factory) as session:
        job = session.get(TrainingJob, job_id, populate_existing=True)
        if job is None or job.status != JobStatus.RUNNING.value or job.owner_token != token:
            return ExitOutcome(job.status if job is not None else None)
        how = describe_exit(code)
        if not job.cancel_requested and is_external_cause(code):
            # killed from outside (OOM killer, kill): resume from the saved state
            _log.warning("job %s: the training process %s; retrying", job_id, how)
            return ExitOutcome(None, release=True, reason=f"the training process {how}")
        final = JobStatus.CANCELLED if job.cancel_requested else JobStatus.FAILED
        error = (
            f"cancelled: the training process {how} after the cancel request"
            if job.cancel_requested
            else f"the training process {how} without reporting a result"
        )
        finish_job(session=session, job_id=job_id, token=token, status=final, error=error)
        return ExitOutcome(final.value)


@dataclass(frozen=True)
class RuntimeOptions:
    """Tuning of a :class:`JobRuntime` (the defaults suit a small machine).

    Attributes:
        torch_threads: ``torch.set_num_threads`` in each training child (1: a job never takes
            more than one core from the predictions on a 2-core machine).
        heartbeat_interval_s: seconds between heartbeats of owned jobs.
        stale_after_s: a foreign owner without heartbeat for this long is taken for dead.
        max_attempts: starts per job before an interruption fails it (requeue once).
        recover_interval_s: seconds between two sweeps for jobs of dead owners.
        cancel_grace_s: seconds a cancelled child gets to stop on its own before SIGTERM.
        shutdown_grace_s: seconds children get to save their state at :meth:`JobRuntime.stop`.
    """

    torch_threads: int = 1
    heartbeat_interval_s: float = 5.0
    stale_after_s: float = queue.DEFAULT_STALE_AFTER_S
    max_attempts: int = DEFAULT_MAX_ATTEMPTS
    recover_interval_s: float = 30.0
    cancel_grace_s: float = 30.0
    shutdown_grace_s: float = 10.0


@dataclass
class _Child:
    process: BaseProcess
    cancel_seen_at: float | None = None


class JobRuntime:
    """Claims queued jobs and supervises their child processes (see the module docstring).

    Args:
        settings: the service settings (database URL, data_dir, concurrency, poll interval).
        session_factory: sessions on the service database (the runtime's own transactions).
        metrics: counts job status transitions (``hpinn_jobs_total``) when given.
        options: tuning; see :class:`RuntimeOptions`.
    """

    def __init__(
        self,
        settings: Settings,
        session_factory: sessionmaker[Session],
        *,
        metrics: Metrics | None = None,
        options: RuntimeOptions | None = None,
    ) -> None:
        self.settings = settings
        self.session_factory = session_factory
        self.metrics = metrics
        self.options = options or RuntimeOptions()
        self.owner = queue.JobOwner.current()
        self._children: dict[str, _Child] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._next_heartbeat = 0.0
        self._next_recover = 0.0

    # -- life cycle -------------------------------------------------------------------------

    def start(self) -> None:
        """Start the supervisor thread (idempotent)."""
        if self._thread is not None and self._thread.is_alive():
            return
        self._stop.clear()
        self._thread = threading.Thread(
            target=self.run_until_stopped, name="hpinn-job-runtime", daemon=True
        )
        self._thread.start()
        _log.info(
            "job runtime started (owner %s, up to %d job(s), %d torch thread(s) each)",
            self.owner,
            self.settings.job_max_concurrency,
            self.options.torch_threads,
        )

    def stop(self) -> None:
        """Stop claiming, stop the children (saving their state) and requeue their jobs."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=max(30.0, 3 * self.settings.job_poll_interval_s))
        self._thread = None
        self._shutdown_children()

    def run_until_stopped(self) -> None:
        """The supervisor loop; returns when :meth:`stop` (or :meth:`request_stop`) is called."""
        while not self._stop.is_set():
            try:
                self.poll_once()
            except SQLAlchemyError as exc:  # database briefly unreachable: retry next poll
                _log.warning("job runtime: database error, retrying: %s", exc)
            except Exception:
                _log.exception("job runtime: unexpected error, retrying")
            self._stop.wait(self.settings.job_poll_interval_s)

    def request_stop(self) -> None:
        """Make :meth:`run_until_stopped` return after the current poll (signal handlers)."""
        self._stop.set()

    @property
    def running_job_ids(self) -> list[str]:
        """Ids of the jobs whose child processes this runtime supervises."""
        return list(self._children)

    # -- one poll ---------------------------------------------------------------------------

    def poll_once(self) -> None:
        """Reap, heartbeat, recover and claim once (see the module docstring)."""
        self._reap()
        now = time.monotonic()
        if now >= self._next_heartbeat:
            self._next_heartbeat = now + self.options.heartbeat_interval_s
            self._heartbeat(now)
        if now >= self._next_recover:
            self._next_recover = now + self.options.recover_interval_s
            report = queue.recover_interrupted_jobs(
                self.session_factory,
                owner=self.owner,
                stale_after_s=self.options.stale_after_s,
                max_attempts=self.options.max_attempts,
            )
            self._observe_report(report)
        while not self._stop.is_set() and len(self._children) < self.settings.job_max_concurrency:
            if not self._claim_and_spawn():
                break

    def _claim_and_spawn(self) -> bool:
        with session_scope(self.session_factory) as session:
            job = queue.claim_next_job(session=session, owner=self.owner)
            job_id = job.id if job is not None else None
        if job_id is None:
            return False
        self._observe(JobStatus.RUNNING.value)
        process = start_child(
            self.session_factory, job_id, self.owner, self.settings, self.options.torch_threads
        )
        if process is None:
            self._observe(JobStatus.FAILED.value)
            return True
        self._children[job_id] = _Child(process=process)
        if process.pid is not None:
            with session_scope(self.session_factory) as session:
                queue.set_child_pid(
                    session=session, job_id=job_id, owner=self.owner, child_pid=process.pid
                )
        _log.info("job %s started in process %s", job_id, process.pid)
        return True

    def _reap(self) -> None:
        for job_id, child in list(self._children.items()):
            code = child.process.exitcode
            if code is None:
                continue
            child.process.join()
            del self._children[job_id]
            outcome = settle_exit(self.session_factory, job_id, self.owner.token, code)
            if outcome.release:
                self._release([job_id], outcome.reason, count_attempt=outcome.count_attempt)
                continue
            if outcome.status is not None:
                self._observe(outcome.status)
            _log.info("job %s ended: %s (exit code %s)", job_id, outcome.status, code)

    def _heartbeat(self, now: float) -> None:
        if not self._children:
            return
        with session_scope(self.session_factory) as session:
            cancelled = queue.heartbeat(
                session=session, owner=self.owner, job_ids=list(self._children)
            )
        for job_id in cancelled:
            child = self._children.get(job_id)
            if child is None:
                continue
            if child.cancel_seen_at is None:
                child.cancel_seen_at = now
            elif now - child.cancel_seen_at > self.options.cancel_grace_s:
                _log.warning("job %s ignored its cancel request; terminating it", job_id)
                child.process.terminate()

    def _shutdown_children(self) -> None:
        if not self._children:
            return
        for child in self._children.values():
            if child.process.is_alive():
                child.process.terminate()  # SIGTERM: the child saves its state and exits 3
        deadline = time.monotonic() + self.options.shutdown_grace_s
        for child in self._children.values():
            child.process.join(timeout=max(0.0, deadline - time.monotonic()))
        graceful: list[str] = []
        killed: list[str] = []
        for job_id, child in self._children.items():
            if child.process.is_alive():
                child.process.kill()
                child.process.join(timeout=5.0)
            (graceful if child.process.exitcode == EXIT_SHUTDOWN else killed).append(job_id)
        self._children.clear()
        self._release(graceful, "stopped for a service shutdown", count_attempt=False)
        self._release(killed, "interrupted by service shutdown", count_attempt=True)

    def _release(self, job_ids: list[str], reason: str, *, count_attempt: bool) -> None:
        if not job_ids:
            return
        try:
            with session_scope(self.session_factory) as session:
                report = queue.release_jobs(
                    session=session,
                    owner=self.owner,
                    job_ids=job_ids,
                    reason=reason,
                    max_attempts=self.options.max_attempts,
                    count_attempt=count_attempt,
                )
        except SQLAlchemyError:
            _log.exception("could not release jobs %s; recovery will handle them", job_ids)
            return
        self._observe_report(report)

    def _observe(self, status: str) -> None:
        if self.metrics is not None:
            observe_job_status(self.metrics, status)

    def _observe_report(self, report: RecoveryReport) -> None:
        for status, ids in (
            (JobStatus.QUEUED, report.requeued),
            (JobStatus.FAILED, report.failed),
            (JobStatus.CANCELLED, report.cancelled),
        ):
            for _ in ids:
                self._observe(status.value)

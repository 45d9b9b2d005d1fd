"""What a spawned job process runs: one job, from its dataset to a registered version.

A job of kind ``optimize`` (a trajectory optimisation queued by ``POST
/v1/trajectories:optimize``) is handed to :func:`app.trajectories.jobs.run_optimize_job`
instead, with the same stop signal (cancel, shutdown, fencing); the rest of this docstring is
about training jobs.

:func:`run_job_process` is the ``target`` of a ``multiprocessing`` "spawn" process started by
:class:`app.jobs.runtime.JobRuntime` (never forked: the parent has torch loaded and threads
running). The child

1. sets ``torch.set_num_threads`` (1 by default: training must not starve the API's
   predictions on a small machine) and opens its own engine on ``settings.database_url``;
2. loads the dataset file with ``hpinn.data.load_dataset`` and builds the ``TrainConfig``
   (``app.jobs.schemas.build_train_config``);
3. runs ``hpinn.train.fit`` in ``<data_dir>/jobs/<job id>/`` (resuming the saved state when
   an earlier attempt saved one), writing each epoch's progress to the job row;
4. on success registers the checkpoint as version ``job-<job id>`` via
   ``app.registry.service.register_version`` (moving an alias only when the job asked, with
   ``promote_to``) and marks the job ``succeeded`` in the same transaction.

Stopping: ``should_stop`` (polled by fit between batches) turns True when the job's
cancellation was requested (the job ends ``cancelled``), when SIGTERM/SIGINT arrived (service
shutdown: the trainer saves its state and the job is requeued by the parent) or when the
parent is gone or the job is no longer this owner's (fenced: the child writes nothing more).
"""

from __future__ import annotations

import logging
import os
import signal
import threading
import time
import traceback
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from types import FrameType
from typing import Any

from sqlalchemy.orm import Session, sessionmaker

import app.core.orm  # noqa: F401  # every table, so cross-module foreign keys resolve in the child
from app.artifacts import store as artifacts
from app.core.db import make_engine, make_session_factory, session_scope, utcnow
from app.core.settings import Settings
from app.datasets.models import Dataset
from app.jobs import fenced
from app.jobs.models import JobKind, JobStatus, TrainingJob
from app.jobs.records import jsonable

__all__ = ["JobLaunch", "StopReason", "result_version_label", "run_job_process"]

_log = logging.getLogger("hpinn.service.jobs.runner")

_CANCEL_POLL_S = 0.5
"""Seconds between two reads of the job's cancel flag (should_stop is called every batch)."""

EXIT_OK = 0
EXIT_SHUTDOWN = 3
"""Exit status of a child that stopped on SIGTERM/SIGINT after saving its state."""


@dataclass(frozen=True)
class JobLaunch:
    """Everything the child process needs (pickled by the spawn start method)."""

    job_id: str
    owner_token: str
    parent_pid: int
    settings: Settings
    torch_threads: int = 1


class StopReason(Enum):
    CANCELLED = "cancelled"
    SHUTDOWN = "shutdown"
    ORPHANED = "orphaned"


def result_version_label(job_id: str) -> str:
    """The registry version label of the model a job produces: ``job-<job id>``."""
    return f"job-{job_id}"


def run_job_process(launch: JobLaunch) -> None:
    """Entry point of the spawned process; exits 0 (reported), or 3 (stopped for shutdown)."""
    logging.basicConfig(
        level=launch.settings.log_level.upper(),
        format=f"%(asctime)s %(levelname)s [job {launch.job_id[:8]}] %(name)s: %(message)s",
    )
    import torch  # imported here: the parent passes no torch state, the child loads its own

    torch.set_num_threads(launch.torch_threads)
    stop = _StopSignal(launch)
    signal.signal(signal.SIGTERM, stop.on_signal)
    signal.signal(signal.SIGINT, stop.on_signal)
    engine = make_engine(launch.settings.database_url)
    try:
        factory = make_session_factory(engine)
        artifacts.configure(factory, launch.settings.artifacts_url)
        stop.attach(factory)
        _run(launch, factory, stop)
    finally:
        engine.dispose()
    if stop.reason is StopReason.SHUTDOWN:
        os._exit(EXIT_SHUTDOWN)  # skip interpreter teardown: the parent is waiting on us


class _StopSignal:
    """The ``should_stop`` callable of the job's `hpinn.train.Cancellation` callback."""

    def __init__(self, launch: JobLaunch) -> None:
        self.launch = launch
        self.reason: StopReason | None = None
        self._factory: sessionmaker[Session] | None = None
        self._next_poll = 0.0
        self._lock = threading.Lock()

    def attach(self, factory: sessionmaker[Session]) -> None:
        self._factory = factory

    def on_signal(self, signum: int, _frame: FrameType | None) -> None:
        _log.info("signal %d: stopping at the next batch", signum)
        self.reason = self.reason or StopReason.SHUTDOWN

    def fence(self) -> None:
        """The job is no longer ours: stop and write nothing more."""
        self.reason = StopReason.ORPHANED

    def __call__(self) -> bool:
        if self.reason is not None:
            return True
        if os.getppid() != self.launch.parent_pid:
            _log.warning("the supervising process is gone; stopping")
            self.reason = StopReason.ORPHANED
            return True
        now = time.monotonic()
        if now < self._next_poll or self._factory is None:
            return False
        with self._lock:
            self._next_poll = now + _CANCEL_POLL_S
            with session_scope(self._factory) as session:
                stop = fenced.cancel_requested(
                    session=session, job_id=self.launch.job_id, token=self.launch.owner_token
                )
        if stop:
            self.reason = StopReason.CANCELLED
        return stop


@dataclass(frozen=True)
class _JobSpec:
    job_id: str
    attempts: int
    model_kind: str
    hyperparameters: dict[str, Any]
    model_name: str | None
    promote_to: str | None
    dataset_path: Path
    progress: dict[str, Any] | None


def _load_spec(factory: sessionmaker[Session], launch: JobLaunch) -> _JobSpec:
    with session_scope(factory) as session:
        job = session.get(TrainingJob, launch.job_id)
        if job is None:
            raise LookupError(f"training job {launch.job_id!r} vanished from the database")
        dataset = session.get(Dataset, job.dataset_id)
        if dataset is None:
            raise LookupError(f"dataset {job.dataset_id!r} of the job is gone")
        return _JobSpec(
            job_id=job.id,
            attempts=job.attempts,
            model_kind=job.model_kind,
            hyperparameters=dict(job.hyperparameters),
            model_name=job.model_name,
            promote_to=job.promote_to,
            dataset_path=launch.settings.data_dir / dataset.path,
            progress=None if job.progress is None else dict(job.progress),
        )


def _finish(
    factory: sessionmaker[Session],
    launch: JobLaunch,
    status: JobStatus,
    *,
    error: str | None = None,
    progress: dict[str, Any] | None = None,
) -> None:
    with session_scope(factory) as session:
        written = fenced.finish_job(
            session=session,
            job_id=launch.job_id,
            token=launch.owner_token,
            status=status,
            error=error,
            progress=progress,
        )
    if not written:
        _log.warning("job no longer owned by this process; %s not recorded", status.value)


def _job_kind(factory: sessionmaker[Session], job_id: str) -> str:
    with session_scope(factory) as session:
        job = session.get(TrainingJob, job_id)
        return job.kind if job is not None else JobKind.TRAIN.value


def _run(launch: JobLaunch, factory: sessionmaker[Session], stop: _StopSignal) -> None:
    if _job_kind(factory, launch.job_id) == JobKind.OPTIMIZE.value:
        # a long trajectory optimisation queued as a job (app.trajectories.jobs)
        from app.trajectories.jobs import run_optimize_job

        run_optimize_job(
            job_id=launch.job_id,
            token=launch.owner_token,
            settings=launch.settings,
            factory=factory,
            stop=stop,
        )
        return
    # Imported in the child only: hpinn.train pulls in torch and the models.
    from app.jobs.schemas import build_train_config
    from app.registry.service import register_version
    from hpinn.data import load_dataset
    from hpinn.train import Cancellation, Progress, ProgressReporter, fit

    last: dict[str, Any] = {}
    try:
        spec = _load_spec(factory, launch)
        label = result_version_label(spec.job_id)
        config = build_train_config(
            model_kind=spec.model_kind,
            hyperparameters=spec.hyperparameters,
            model_name=spec.model_name,
            version=label,
            threads=launch.torch_threads,
        )
        data_dir = launch.settings.data_dir
        artifacts.ensure_local(factory, data_dir, spec.dataset_path.parent)  # artifacts: db
        dataset = load_dataset(spec.dataset_path)
        out_dir = data_dir / "jobs" / spec.job_id
        artifacts.ensure_local(factory, data_dir, out_dir)  # an earlier attempt's, elsewhere
        # fit resumes from <out_dir>/state when an earlier attempt saved one (a requeued job,
        # or one stopped for a shutdown), and starts afresh otherwise.
        resume = out_dir.exists()
        # Each record carries the per-epoch history, continued from the stored progress (so a
        # resumed or retried job keeps its earlier attempts' epochs).
        last = dict(spec.progress or {})

        def on_progress(record: Progress) -> None:
            nonlocal last
            last = fenced.with_history(jsonable(record), last)
            last["updated_at"] = utcnow().isoformat()
            with session_scope(factory) as session:
                ours = fenced.record_progress(
                    session=session, job_id=launch.job_id, token=launch.owner_token, progress=last
                )
                if ours:  # artifacts: db: this epoch's state, for a resume on another host
                    artifacts.publish(session, data_dir, out_dir)
            if not ours:
                stop.fence()

        _log.info(
            "training %s on %s (attempt %d)", spec.model_kind, spec.dataset_path.name, spec.attempts
        )
        hooks = [ProgressReporter(on_progress), Cancellation(stop)]  # fit's callbacks
        result = fit(config, dataset, out_dir, callbacks=hooks, resume=resume)
    except Exception as exc:
        if stop.reason in (StopReason.ORPHANED, StopReason.SHUTDOWN):
            return
        _log.error("job failed: %s", exc, exc_info=exc)
        _finish(factory, launch, JobStatus.FAILED, error=_describe(exc))
        return

    final = dict(last) | {
        "epochs_run": result.epochs_run,
        "best_epoch": result.best_epoch,
        "stopped_early": result.stopped_early,
        "elapsed_s": result.elapsed_s,
        "metrics": jsonable(result.metrics),
    }
    if result.cancelled or stop.reason is not None:
        if stop.reason is StopReason.CANCELLED:
            _finish(
                factory,
                launch,
                JobStatus.CANCELLED,
                error=f"cancelled while running, after {result.epochs_run} epoch(s)",
                progress=final,
            )
        return  # shutdown: the parent requeues; orphaned: someone else owns the job now

    try:
        with session_scope(factory) as session:
            version = register_version(
                session=session,
                data_dir=launch.settings.data_dir,
                checkpoint_dir=result.checkpoint_path,
                model_name=spec.model_name,
                version=label,
                source=f"training-job:{spec.job_id}",
                aliases=[spec.promote_to] if spec.promote_to else [],
            )
            written = fenced.finish_job(
                session=session,
                job_id=launch.job_id,
                token=launch.owner_token,
                status=JobStatus.SUCCEEDED,
                result=fenced.JobResult(
                    model_name=version.model_name,
                    model_version=version.version,
                    sha256=version.sha256,
                ),
                progress=final,
            )
            if not written:
                raise _FencedError
    except _FencedError:
        _log.warning("job no longer owned by this process; its model was not registered")
    except Exception as exc:
        _log.error("registering the trained model failed: %s", exc, exc_info=exc)
        _finish(
            factory,
            launch,
            JobStatus.FAILED,
            error=f"training finished but registering the model failed: {_describe(exc)}",
            progress=final,
        )


class _FencedError(Exception):
    """Raised inside the registration transaction to roll it back when the job is not ours."""


def _describe(exc: BaseException) -> str:
    """A one-paragraph reason for the job's ``error``: type, message and where it happened."""
    frames = traceback.extract_tb(exc.__traceback__)
    where = f" (at {Path(frames[-1].filename).name}:{frames[-1].lineno})" if frames else ""
    detail = getattr(exc, "detail", None) or str(exc) or repr(exc)
    return f"{type(exc).__name__}: {detail}{where}"

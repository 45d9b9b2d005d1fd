"""Optimize jobs: a long ``POST /v1/trajectories:optimize`` queued and run like a training job.

Submission (API process, :func:`submit`): the request is checked exactly as a synchronous one
(pile, region, constraints against the model's shovel: bad input is still a 4xx), its model
selector is resolved now (an alias is followed at submission, so the job optimises with the
version it was given), and a job of kind ``optimize`` is queued by
:func:`app.jobs.service.submit_job` with the spec ``{"request": <the request>,
"model_version_id": <id>, "api_key_id": <caller's key>}`` in the job's ``hyperparameters``.

Running (the spawned job process, :func:`run_optimize_job`, dispatched on the kind by
``app.jobs.runner``): the version's files are fetched when missing (artifact store), the model
is loaded in the child, and :func:`hpinn.planner.optimize.optimize_trajectory` runs with an
``on_step`` hook that

* writes the progress (iteration, objective, worst constraint, elapsed, the per-iteration
  history) to the job row, fenced by the owner token, at most every
  :data:`PROGRESS_INTERVAL_S` (and after the first iteration);
* returns False when the job's cancellation was requested (or the process is shutting down,
  or the job is no longer ours), so the optimiser stops at the next iteration.

At the end the trajectory call is stored like a synchronous one (``GET /v1/trajectories``
lists it) and the job becomes ``succeeded`` with the synchronous response's body in
``result`` and the model version used in ``result_model_*``, in one transaction. A cancelled
job ends ``cancelled`` with its progress (no call is stored); a job stopped for a shutdown is
requeued by the parent and starts afresh (an optimisation keeps no state to resume).
"""

from __future__ import annotations

import logging
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from sqlalchemy import update
from sqlalchemy.orm import Session, sessionmaker

from app.artifacts import store as artifacts
from app.core.db import session_scope, utcnow
from app.core.settings import Settings
from app.jobs import fenced
from app.jobs import service as jobs
from app.jobs.models import JobKind, JobStatus, TrainingJob
from app.jobs.records import jsonable
from app.jobs.runner import StopReason
from app.registry.models import ModelVersion
from app.registry.runtime import ModelCache
from app.trajectories import optimize
from app.trajectories.schemas import OptimizeRequest
from hpinn.planner.optimize import TraceStep

__all__ = ["PROGRESS_INTERVAL_S", "StopHook", "run_optimize_job", "submit"]

_log = logging.getLogger("hpinn.service.jobs.optimize")

PROGRESS_INTERVAL_S = 0.5
"""Least seconds between two progress writes of an optimize job (one iteration takes about
that long on the shipped model; the final state always carries every iteration)."""


class StopHook(Protocol):
    """The runner's stop signal (``app.jobs.runner``): called between iterations (True:
    stop), ``fence()`` when the job is no longer ours; ``reason`` says why it stopped."""

    reason: StopReason | None

    def __call__(self) -> bool: ...

    def fence(self) -> None: ...


def submit(
    *,
    session: Session,
    settings: Settings,
    default_model_name: str | None,
    request: OptimizeRequest,
    api_key_id: int | None,
    created_by: str | None,
) -> TrainingJob:
    """Check ``request`` and queue it as an optimize job (the caller commits).

    Raises:
        InvalidInput: a bad pile, region or constraint (as the synchronous call).
        NotFound: unknown model, version or alias.
    """
    prepared = optimize.resolve_optimize(
        session=session, settings=settings, default_model_name=default_model_name, request=request
    )
    version = prepared.version
    spec = {
        "request": request.model_dump(mode="json"),
        "model_version_id": version.id,
        "api_key_id": api_key_id,
    }
    return jobs.submit_job(
        session=session,
        dataset_id=None,
        model_kind=version.kind,
        hyperparameters=spec,
        model_name=version.model.name,
        promote_to=None,
        created_by=created_by,
        kind=JobKind.OPTIMIZE,
    )


@dataclass(frozen=True)
class _Spec:
    request: OptimizeRequest
    version: ModelVersion
    api_key_id: int | None


def _load_spec(session: Session, job_id: str) -> _Spec:
    job = session.get(TrainingJob, job_id)
    if job is None:
        raise LookupError(f"job {job_id!r} vanished from the database")
    spec = dict(job.hyperparameters)
    version = session.get(ModelVersion, int(spec["model_version_id"]))
    if version is None:
        raise LookupError(f"model version {spec['model_version_id']} of the job is gone")
    version.model  # noqa: B018  # loaded now: the row is used after the session ends
    return _Spec(
        request=OptimizeRequest.model_validate(spec["request"]),
        version=version,
        api_key_id=spec.get("api_key_id"),
    )


def _entry(step: TraceStep) -> dict[str, Any]:
    return {
        "iteration": step.iteration,
        "objective": step.objective,
        "worst_constraint": step.worst_constraint,
    }


def run_optimize_job(
    *,
    job_id: str,
    token: str,
    settings: Settings,
    factory: sessionmaker[Session],
    stop: StopHook,
) -> None:
    """Run the optimize job ``job_id`` in this (child) process (module docstring)."""
    started = time.perf_counter()
    history: list[dict[str, Any]] = []
    request: OptimizeRequest | None = None

    def progress(last: TraceStep | None) -> dict[str, Any]:
        record: dict[str, Any] = {
            "iterations": request.iterations if request is not None else None,
            "elapsed_s": time.perf_counter() - started,
            "history": list(history),
            "updated_at": utcnow().isoformat(),
        }
        if last is not None:
            record |= _entry(last)
        return record

    try:
        with session_scope(factory) as session:
            spec = _load_spec(session, job_id)
        request = spec.request
        data_dir = settings.data_dir
        artifacts.ensure_local(factory, data_dir, data_dir / spec.version.storage_path)
        prepared = optimize.prepare_optimize(request=request, version=spec.version)
        next_write = 0.0

        def on_step(step: TraceStep) -> bool:
            nonlocal next_write
            history.append(_entry(step))
            now = time.monotonic()
            if now >= next_write:
                next_write = now + PROGRESS_INTERVAL_S
                with session_scope(factory) as session:
                    ours = fenced.record_progress(
                        session=session, job_id=job_id, token=token, progress=progress(step)
                    )
                if not ours:
                    stop.fence()
            return not stop()

        _log.info(
            "optimising on %s:%s (%d iterations at most, %g s budget)",
            spec.version.model.name,
            spec.version.version,
            request.iterations,
            request.time_budget_s,
        )
        model, result = optimize.run_optimize(
            prepared=prepared,
            cache=ModelCache(capacity=1),
            data_dir=data_dir,
            on_step=on_step,
        )
    except Exception as exc:
        if stop.reason in (StopReason.ORPHANED, StopReason.SHUTDOWN):
            return  # shutdown (the parent requeues) or fenced off: write nothing
        _log.error("optimize job failed: %s", exc, exc_info=exc)
        _finish(factory, job_id, token, JobStatus.FAILED, error=_describe(exc))
        return

    final = progress(result.trace[-1] if result.trace else None)
    final["stopped_by"] = result.stopped_by
    if result.stopped_by == "cancelled" or stop.reason is not None:
        if stop.reason is StopReason.CANCELLED:
            _finish(
                factory,
                job_id,
                token,
                JobStatus.CANCELLED,
                error=f"cancelled while running, after {result.iterations} iteration(s)",
                progress=final,
            )
        return  # shutdown: the parent requeues; fenced: someone else owns the job now
    with session_scope(factory) as session:
        outcome = optimize.store_optimize(
            session=session,
            model=model,
            result=result,
            request=request,
            api_key_id=spec.api_key_id,
            started=started,
        )
        body = optimize.optimize_out(outcome).model_dump(mode="json")
        written = fenced.finish_job(
            session=session,
            job_id=job_id,
            token=token,
            status=JobStatus.SUCCEEDED,
            result=fenced.JobResult(
                model_name=model.ref.name,
                model_version=model.ref.version,
                sha256=model.ref.sha256,
            ),
            progress=final,
        )
        if not written:
            session.rollback()  # not ours any more: store nothing
            _log.warning("job no longer owned by this process; its result was not stored")
            return
        session.execute(
            update(TrainingJob)
            .where(TrainingJob.id == job_id)
            .values(result=jsonable(body))
            .execution_options(synchronize_session=False)
        )


def _finish(
    factory: sessionmaker[Session],
    job_id: str,
    token: str,
    status: JobStatus,
    *,
    error: str,
    progress: dict[str, Any] | None = None,
) -> None:
    with session_scope(factory) as session:
        written = fenced.finish_job(
            session=session,
            job_id=job_id,
            token=token,
            status=status,
            error=error,
            progress=progress,
        )
    if not written:
        _log.warning("job no longer owned by this process; %s not recorded", status.value)


def _describe(exc: BaseException) -> str:
    """A one-paragraph reason for the job's ``error``: type, message (a 4xx's detail) and
    where it happened."""
    frames = traceback.extract_tb(exc.__traceback__)
    where = f" (at {Path(frames[-1].filename).name}:{frames[-1].lineno})" if frames else ""
    detail = getattr(exc, "detail", None) or str(exc) or repr(exc)
    return f"{type(exc).__name__}: {detail}{where}"

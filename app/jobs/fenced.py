"""The training child's writes to its job row (:mod:`app.jobs.runner`), fenced by the owner token.

Every write names the token its supervisor claimed the job with and changes nothing unless
the job is still ``running`` under that token: a late child of a dead owner cannot overwrite a
job that was requeued and claimed by someone else.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from sqlalchemy import select, update
from sqlalchemy.orm import Session

from app.core.db import utcnow
from app.jobs.models import JobStatus, TrainingJob
from app.jobs.records import clip, jsonable

__all__ = [
    "HISTORY_LIMIT",
    "JobResult",
    "cancel_requested",
    "finish_job",
    "record_progress",
    "with_history",
]

HISTORY_LIMIT = 2000
"""Most per-epoch entries a job's ``progress["history"]`` keeps (the latest ones)."""

_HISTORY_KEYS = ("epoch", "loss", "validation", "learning_rate", "elapsed_s")


@dataclass(frozen=True)
class JobResult:
    """What a succeeded job produced: the registered model version."""

    model_name: str
    model_version: str
    sha256: str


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
        "error": clip(error),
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

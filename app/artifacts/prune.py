"""Pruning of finished jobs' output directories (``jobs/<id>/``: best checkpoint, resumable
state, history) — locally and, with ``HPINN_ARTIFACTS_URL=db``, in the artifact store.

A succeeded job's model lives on as its registered version (``models/...``, its own
directory), so the job's working output is only needed while the job can still be resumed.
``hpinn worker`` on PostgreSQL runs :func:`prune_job_outputs` once an hour
(the periodic task ``hpinn.prune_outputs`` of ``app.jobs.engine``); any process may,
concurrently: every step is idempotent.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass, field
from datetime import timedelta
from pathlib import Path

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.artifacts import store
from app.core.db import utcnow
from app.jobs.models import JobStatus, TrainingJob

__all__ = ["PruneReport", "prune_job_outputs"]

_FINAL = [JobStatus.SUCCEEDED.value, JobStatus.FAILED.value, JobStatus.CANCELLED.value]


@dataclass
class PruneReport:
    """Job ids whose output was removed, and the blobs the sweep deleted."""

    jobs: list[str] = field(default_factory=list)
    blobs_deleted: int = 0


def prune_job_outputs(
    session: Session, data_dir: Path, *, older_than: timedelta = timedelta(days=7)
) -> PruneReport:
    """Remove the output directories of jobs that ended more than ``older_than`` ago (local
    copy and published tree), then sweep the blobs nothing uses any more; the caller commits."""
    report = PruneReport()
    cutoff = utcnow() - older_than
    ids = session.scalars(
        select(TrainingJob.id).where(
            TrainingJob.status.in_(_FINAL), TrainingJob.finished_at < cutoff
        )
    ).all()
    for job_id in ids:
        out = Path(data_dir) / "jobs" / job_id
        dropped = store.drop(session, data_dir, out)
        if out.exists():
            shutil.rmtree(out, ignore_errors=True)
            dropped = True
        if dropped:
            report.jobs.append(job_id)
    if store.mode_of(session) == "db":
        report.blobs_deleted = store.sweep(session)
    return report

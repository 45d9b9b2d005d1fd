"""The restart policy: what becomes of a running job whose process stopped without reporting.

* cancellation requested -> ``cancelled``;
* ``attempts < max_attempts`` -> back to ``queued`` (resumed from its last saved state), the
  reason kept in ``error``;
* otherwise -> ``failed`` with ``error = "<reason>; gave up after N of M attempts"``.

Used by the in-process queue (:mod:`app.jobs.queue`: dead owners, reaped children) and by the
task engine (:mod:`app.jobs.engine`: a retried task finds its job still ``running``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from app.core.db import utcnow
from app.jobs.models import JobStatus, TrainingJob
from app.jobs.records import clip

__all__ = ["DEFAULT_MAX_ATTEMPTS", "RecoveryReport", "apply_restart_policy"]

DEFAULT_MAX_ATTEMPTS = 2
"""A job is run at most this often: an interrupted first attempt is requeued once, an
interrupted second attempt fails ("requeue once, then fail")."""


@dataclass(frozen=True)
class RecoveryReport:
    """Job ids changed by the restart policy, by the state they were moved to."""

    requeued: list[str] = field(default_factory=list)
    failed: list[str] = field(default_factory=list)
    cancelled: list[str] = field(default_factory=list)

    @property
    def changed(self) -> int:
        return len(self.requeued) + len(self.failed) + len(self.cancelled)


def apply_restart_policy(
    job: TrainingJob, *, reason: str, max_attempts: int, report: RecoveryReport
) -> None:
    """Move the interrupted running ``job`` on (see the module docstring), clearing its owner;
    the caller flushes. ``report`` gets the job's id under its new state."""
    now = utcnow()
    common = {"owner_host": None, "owner_pid": None, "owner_token": None, "child_pid": None}
    for key, value in common.items():
        setattr(job, key, value)
    if job.cancel_requested:
        job.status = JobStatus.CANCELLED.value
        job.finished_at = now
        job.error = clip(f"cancelled; its process ended without reporting ({reason})")
        report.cancelled.append(job.id)
    elif job.attempts < max_attempts:
        job.status = JobStatus.QUEUED.value
        job.error = clip(f"requeued ({job.attempts} of {max_attempts} attempts used): {reason}")
        report.requeued.append(job.id)
    else:
        job.status = JobStatus.FAILED.value
        job.finished_at = now
        job.error = clip(f"{reason}; gave up after {job.attempts} of {max_attempts} attempts")
        report.failed.append(job.id)

"""ORM model of a job (table ``training_jobs``), which is also the job queue.

A job has a ``kind``: ``train`` (fit a model on an uploaded dataset, register a version) or
``optimize`` (a long ``POST /v1/trajectories:optimize`` run as a job, ``app.trajectories.jobs``).
"""

from __future__ import annotations

import enum
from datetime import datetime
from typing import Any

from sqlalchemy import JSON, Boolean, CheckConstraint, ForeignKey, Index, Integer, String, Text
from sqlalchemy.orm import Mapped, mapped_column

from app.core.db import Base, UTCDateTime

__all__ = ["JobKind", "JobStatus", "TrainingJob"]


class JobStatus(enum.StrEnum):
    """Life cycle of a job; see docs/service.md for the transitions.

    queued -> running -> succeeded | failed | cancelled; queued -> cancelled; running -> queued
    when a dead owner's job is requeued (restart policy).
    """

    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"

    @property
    def is_final(self) -> bool:
        return self in (JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.CANCELLED)


class JobKind(enum.StrEnum):
    """What a job runs: ``train`` (``hpinn.train.fit``) or ``optimize`` (the trajectory
    optimiser, ``app.trajectories.jobs``)."""

    TRAIN = "train"
    OPTIMIZE = "optimize"


class TrainingJob(Base):
    """One training request and its state.

    The row is the queue entry: a claimer moves it from ``queued`` to ``running`` in one
    transaction and records itself as owner (``owner_host``, ``owner_pid``); while the job runs,
    the owner refreshes ``heartbeat_at`` so that any other process can tell a live owner from
    a dead one. The child process writes ``progress`` and, at the end, the final state.

    An ``optimize`` job has no dataset; ``hyperparameters`` holds its spec (the optimise
    request, with the model version resolved at submission) and ``result`` its outcome (the
    synchronous response's body); ``result_model_*`` name the model version it used.
    """

    __tablename__ = "training_jobs"
    __table_args__ = (
        Index("ix_training_jobs_status_created_at", "status", "created_at"),
        CheckConstraint(
            "status IN ('queued', 'running', 'succeeded', 'failed', 'cancelled')", name="status"
        ),
        CheckConstraint("kind IN ('train', 'optimize')", name="kind"),
    )

    id: Mapped[str] = mapped_column(String(36), primary_key=True)
    status: Mapped[str] = mapped_column(String(16))
    kind: Mapped[str] = mapped_column(
        String(16), default=JobKind.TRAIN.value, server_default="train"
    )
    dataset_id: Mapped[str | None] = mapped_column(ForeignKey("datasets.id", ondelete="RESTRICT"))
    model_kind: Mapped[str] = mapped_column(String(32))
    hyperparameters: Mapped[dict[str, Any]] = mapped_column(JSON)
    model_name: Mapped[str | None] = mapped_column(String(255))
    promote_to: Mapped[str | None] = mapped_column(String(64))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime())
    created_by: Mapped[str | None] = mapped_column(String(200))
    started_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    heartbeat_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    owner_host: Mapped[str | None] = mapped_column(String(255))
    owner_pid: Mapped[int | None] = mapped_column(Integer)
    # Random per-runtime token: tells a previous incarnation with the same host and pid (a
    # restarted container is PID 1 again) from the live owner, and fences late writes.
    owner_token: Mapped[str | None] = mapped_column(String(32))
    child_pid: Mapped[int | None] = mapped_column(Integer)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    progress: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    error: Mapped[str | None] = mapped_column(Text)
    result_model_name: Mapped[str | None] = mapped_column(String(100))
    result_model_version: Mapped[str | None] = mapped_column(String(100))
    result_sha256: Mapped[str | None] = mapped_column(String(64))
    result: Mapped[dict[str, Any] | None] = mapped_column(JSON)

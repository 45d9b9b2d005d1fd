"""ORM models of stored prediction runs.

A *run* is one request (``endpoint`` single or batch): the model version that served it, the
caller's key, latency, counts. Each window of the run is one ``prediction_windows`` row with its
tags (shovel, cycle), per-channel residual metrics when measured forces came with it, the
drive-limit flags, and every input and output array in one binary column (``arrays``: a
safetensors blob of float64 1-D arrays keyed by field name; safe to read, never pickled). One
binary column per window instead of JSON rows keeps a 1024-window batch fast to store (see
docs/service.md for the measured figures).
"""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import JSON, Boolean, Float, ForeignKey, Index, Integer, LargeBinary, String
from sqlalchemy.orm import Mapped, mapped_column, relationship

from app.core.db import Base, UTCDateTime, utcnow

__all__ = [
    "PredictionHourly",
    "PredictionLatencyDaily",
    "PredictionLatencyHourly",
    "PredictionRun",
    "PredictionWindow",
]


class PredictionRun(Base):
    __tablename__ = "prediction_runs"
    # Covering indexes of the dashboard's aggregations (migration 0004): per-version counts and
    # latency percentiles walk the first in order, time buckets the second, overall percentiles
    # the third, without reading the table.
    __table_args__ = (
        Index(
            "ix_prediction_runs_version_latency",
            "model_name",
            "model_version",
            "latency_ms",
            "created_at",
            "n_windows",
            "id",
        ),
        Index(
            "ix_prediction_runs_created_version",
            "created_at",
            "model_name",
            "model_version",
            "latency_ms",
            "n_windows",
            "id",
        ),
        Index("ix_prediction_runs_latency", "latency_ms", "created_at"),
        # at most one run per idempotency key (migration 0011): a retried request is answered
        # with the run its first try stored
        Index("ux_prediction_runs_idempotency_key", "idempotency_key", unique=True),
    )

    id: Mapped[str] = mapped_column(String(36), primary_key=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow, index=True)
    endpoint: Mapped[str] = mapped_column(String(8))
    model_version_id: Mapped[int] = mapped_column(
        ForeignKey("model_versions.id", ondelete="RESTRICT"), index=True
    )
    model_name: Mapped[str] = mapped_column(String(100))
    model_version: Mapped[str] = mapped_column(String(100))
    model_sha256: Mapped[str] = mapped_column(String(64))
    model_kind: Mapped[str] = mapped_column(String(32))
    api_key_id: Mapped[int | None] = mapped_column(
        ForeignKey("api_keys.id", ondelete="SET NULL"), index=True
    )
    latency_ms: Mapped[float] = mapped_column(Float)
    model_ms: Mapped[float] = mapped_column(Float)
    n_windows: Mapped[int] = mapped_column(Integer)
    n_steps: Mapped[int] = mapped_column(Integer)
    material: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    limit_exceeded: Mapped[bool | None] = mapped_column(Boolean)
    # configuration guards (the request's shovel/material against the model's; migration
    # 0009): they apply to every window of the run; null when there were none
    warnings: Mapped[list[str] | None] = mapped_column(JSON)
    # the request's Idempotency-Key, scoped by API key ("<api_key_id>:<key>"), and the sha256 of
    # its body (a key reused for another body is refused); null without the header
    idempotency_key: Mapped[str | None] = mapped_column(String(220))
    request_sha256: Mapped[str | None] = mapped_column(String(64))

    windows: Mapped[list[PredictionWindow]] = relationship(
        back_populates="run", order_by="PredictionWindow.position", cascade="all, delete-orphan"
    )


class PredictionWindow(Base):
    __tablename__ = "prediction_windows"
    # Covering index of the residual and drive-limit aggregates (migration 0004): the blob
    # column ``arrays`` sits in the row before these columns, so without it SQLite would read
    # every window's arrays (overflow pages) to average a metric.
    __table_args__ = (
        Index(
            "ix_prediction_windows_run_metrics",
            "run_id",
            "hoist_rmse",
            "hoist_mae",
            "hoist_r2",
            "crowd_rmse",
            "crowd_mae",
            "crowd_r2",
            "limit_exceeded",
        ),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    run_id: Mapped[str] = mapped_column(
        ForeignKey("prediction_runs.id", ondelete="CASCADE"), index=True
    )
    position: Mapped[int] = mapped_column(Integer)
    shovel_id: Mapped[str | None] = mapped_column(String(100), index=True)
    cycle_id: Mapped[str | None] = mapped_column(String(100), index=True)
    start_index: Mapped[int | None] = mapped_column(Integer)
    n_steps: Mapped[int] = mapped_column(Integer)
    dt: Mapped[float] = mapped_column(Float)
    arrays: Mapped[bytes] = mapped_column(LargeBinary)
    hoist_rmse: Mapped[float | None] = mapped_column(Float)
    hoist_mae: Mapped[float | None] = mapped_column(Float)
    hoist_r2: Mapped[float | None] = mapped_column(Float)
    crowd_rmse: Mapped[float | None] = mapped_column(Float)
    crowd_mae: Mapped[float | None] = mapped_column(Float)
    crowd_r2: Mapped[float | None] = mapped_column(Float)
    limits: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    limit_exceeded: Mapped[bool | None] = mapped_column(Boolean)
    # the window's own guard messages (physics consistency; migration 0009); null: none
    warnings: Mapped[list[str] | None] = mapped_column(JSON)

    run: Mapped[PredictionRun] = relationship(back_populates="windows")


class PredictionHourly(Base):
    """The hourly rollup of stored runs (migration ``0008``): per UTC hour and
    model version, the sums from which the overview and ``GET /v1/predictions/summary`` read
    full hours without touching the runs (``app.predictions.rollup``). Written in the
    transaction of each stored run; ``*_windows`` count the windows whose metric is not null."""

    __tablename__ = "prediction_hourly"

    hour: Mapped[datetime] = mapped_column(UTCDateTime(), primary_key=True)
    model_name: Mapped[str] = mapped_column(String(100), primary_key=True)
    model_version: Mapped[str] = mapped_column(String(100), primary_key=True)
    runs: Mapped[int] = mapped_column(Integer)
    windows: Mapped[int] = mapped_column(Integer)
    latency_ms_sum: Mapped[float] = mapped_column(Float)
    limit_exceeded_windows: Mapped[int] = mapped_column(Integer)
    hoist_windows: Mapped[int] = mapped_column(Integer)
    hoist_rmse_sum: Mapped[float] = mapped_column(Float)
    hoist_mae_sum: Mapped[float] = mapped_column(Float)
    hoist_r2_windows: Mapped[int] = mapped_column(Integer)
    hoist_r2_sum: Mapped[float] = mapped_column(Float)
    crowd_windows: Mapped[int] = mapped_column(Integer)
    crowd_rmse_sum: Mapped[float] = mapped_column(Float)
    crowd_mae_sum: Mapped[float] = mapped_column(Float)
    crowd_r2_windows: Mapped[int] = mapped_column(Integer)
    crowd_r2_sum: Mapped[float] = mapped_column(Float)


class PredictionLatencyHourly(Base):
    """The latency histogram of the hourly rollup: runs per UTC hour, model version and
    log-spaced latency bucket (``app.predictions.rollup.latency_bucket``); only buckets that
    hold a run have a row."""

    __tablename__ = "prediction_latency_hourly"

    hour: Mapped[datetime] = mapped_column(UTCDateTime(), primary_key=True)
    model_name: Mapped[str] = mapped_column(String(100), primary_key=True)
    model_version: Mapped[str] = mapped_column(String(100), primary_key=True)
    bucket: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=False)
    runs: Mapped[int] = mapped_column(Integer)


class PredictionLatencyDaily(Base):
    """The same latency histogram per UTC day (``day`` is midnight UTC): ranges of days read
    24 times fewer rows than from the hourly histogram."""

    __tablename__ = "prediction_latency_daily"

    day: Mapped[datetime] = mapped_column(UTCDateTime(), primary_key=True)
    model_name: Mapped[str] = mapped_column(String(100), primary_key=True)
    model_version: Mapped[str] = mapped_column(String(100), primary_key=True)
    bucket: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=False)
    runs: Mapped[int] = mapped_column(Integer)

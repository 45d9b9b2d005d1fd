"""ORM model of stored trajectory-planner calls (``:score`` and ``:optimize``).

Compact by design: one row per call with the model version, the objective, the number of
candidates, the ranking (candidate ids, best first), the candidates' ids and violations (JSON)
and their scalars as one safetensors blob of float64 arrays (``scalars``: ``feasible``,
``payload``, ``fill``, ``energy``, ``net_energy``, ``energy_per_tonne`` (NaN where undefined),
``peak_hoist_force``, ``peak_crowd_force``, ``duration``, one value per candidate). The
per-step series are stored only when the request sets ``store_series`` (``series``: one
safetensors blob keyed ``<candidate index>.<series name>``).
"""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import JSON, Float, ForeignKey, Integer, LargeBinary, String
from sqlalchemy.orm import Mapped, mapped_column

from app.core.db import Base, UTCDateTime, utcnow

__all__ = ["TrajectoryCall"]


class TrajectoryCall(Base):
    __tablename__ = "trajectory_calls"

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
    objective: Mapped[str] = mapped_column(String(32))
    n_candidates: Mapped[int] = mapped_column(Integer)
    n_feasible: Mapped[int] = mapped_column(Integer)
    best_id: Mapped[str | None] = mapped_column(String(100))
    latency_ms: Mapped[float] = mapped_column(Float)
    ranking: Mapped[list[str]] = mapped_column(JSON)
    candidate_ids: Mapped[list[str]] = mapped_column(JSON)
    violations: Mapped[list[Any]] = mapped_column(JSON)
    scalars: Mapped[bytes] = mapped_column(LargeBinary)
    trace: Mapped[list[Any] | None] = mapped_column(JSON)
    series: Mapped[bytes | None] = mapped_column(LargeBinary)

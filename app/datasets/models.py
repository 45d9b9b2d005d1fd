"""ORM model of an uploaded dataset (table ``datasets``)."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import JSON, BigInteger, CheckConstraint, Float, Integer, String
from sqlalchemy.orm import Mapped, mapped_column

from app.core.db import Base, UTCDateTime

__all__ = ["Dataset"]


class Dataset(Base):
    """A validated dataset file stored under ``<data_dir>/datasets/<id>/``.

    ``fingerprint`` is hpinn.data's sha256 of the canonical content (not of the file bytes), so
    the same table uploaded as Parquet and as CSV is one dataset; it is unique.
    """

    __tablename__ = "datasets"
    __table_args__ = (CheckConstraint("format IN ('parquet', 'csv')", name="format"),)

    id: Mapped[str] = mapped_column(String(36), primary_key=True)
    name: Mapped[str] = mapped_column(String(255))
    format: Mapped[str] = mapped_column(String(16))  # "parquet" | "csv"
    fingerprint: Mapped[str] = mapped_column(String(64), unique=True)
    # Path of the data file relative to data_dir (CSV: its sidecar is <path>.meta.json).
    path: Mapped[str] = mapped_column(String(1024))
    size_bytes: Mapped[int] = mapped_column(BigInteger)
    n_cycles: Mapped[int] = mapped_column(Integer)
    n_samples: Mapped[int] = mapped_column(Integer)
    # Nominal sampling interval (s); None when the cycles use different intervals.
    dt: Mapped[float | None] = mapped_column(Float)
    # Numeric columns given in the file (derivatives the loader computes are not listed).
    columns: Mapped[list[str]] = mapped_column(JSON)
    shovel_name: Mapped[str] = mapped_column(String(255))
    material_name: Mapped[str] = mapped_column(String(255))
    meta: Mapped[dict[str, Any]] = mapped_column(JSON)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime())
    created_by: Mapped[str | None] = mapped_column(String(200))

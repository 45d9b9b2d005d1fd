"""The hourly rollup of stored runs: what it holds, how a run is added, how ranges split.

Tables (``app.predictions.models``, migration ``0008``):

* ``prediction_hourly``: per UTC hour and model version, the runs, windows, the sum of the
  runs' latencies, the windows over a drive limit, and for hoist and crowd the number of
  windows with a residual and the sums of their RMSE, MAE and R² — every mean of the summary
  is a ratio of two of these sums, so a full hour read from the rollup gives the same figure as
  the raw rows (up to floating-point summation order).
* ``prediction_latency_hourly``: the latency histogram of the same hour and version, runs per
  log-spaced bucket; ``prediction_latency_daily`` the same per UTC day (ranges of days read
  24 times fewer rows). Bucket ``k`` holds the latencies ``ℓ`` (ms) with
  ``floor(16 log2 ℓ) + 160 = k``: 16 buckets per factor 2, each ``2^(1/16)`` (4.4 %) wide, from
  ``2^-10`` ms (1 µs) to ``2^24`` ms (4.7 h); shorter latencies go to bucket 0 and longer to the
  last. A percentile is read at the geometric middle of the buckets of the two ranks around
  ``(n - 1) q`` and interpolated between them as ``numpy.percentile`` does
  (:func:`bucket_value`), so it lies within a factor ``2^(1/32)`` of the exact percentile:
  **relative error at most** :data:`RELATIVE_ERROR` **= 2.19 %** for latencies inside the
  bucketed range.

The tables are written by :func:`record` in the transaction that stores the runs (the
prediction service for every request; bulk loaders such as the dashboard benchmark call it
with the rows they insert), and filled for existing runs by the migration. Nothing in the
service deletes runs; a retention job would have to subtract its runs with :func:`record`'s
sums (``sign=-1``) in the same transaction.

Reads (``app.predictions.aggregates``) take the full hours of a time range from the rollup
and the partial hours at its edges from the raw tables (:func:`split_range`).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, replace
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import ColumnElement, Connection, Integer, cast, func
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.orm import Session

from app.core.dbapi import execute_many
from app.predictions.filters import RunFilter
from app.predictions.models import (
    PredictionHourly,
    PredictionLatencyDaily,
    PredictionLatencyHourly,
)

__all__ = [
    "BUCKETS_PER_OCTAVE",
    "RELATIVE_ERROR",
    "RangeSplit",
    "bucket_value",
    "day_of",
    "days_within",
    "hour_of",
    "latency_bucket",
    "latency_bucket_sql",
    "record",
    "split_range",
]

BUCKETS_PER_OCTAVE = 16
"""Latency buckets per factor 2 (each bucket ``2^(1/16)`` wide)."""
_OFFSET = 160
"""Bucket of 1 ms minus 0: ``k = floor(16 log2 ℓ) + 160``; 0 is ``2^-10`` ms."""
MIN_MS = 2.0**-10
"""Latencies below this (ms) count in bucket 0."""
MAX_BUCKET = BUCKETS_PER_OCTAVE * 34 - 1
"""The last bucket: ``[2^(24 - 1/16), ∞)`` ms."""
RELATIVE_ERROR = 2.0 ** (1 / (2 * BUCKETS_PER_OCTAVE)) - 1
"""Bound of the relative error of a percentile read from the histogram (for latencies in
``[2^-10, 2^24)`` ms): 2.19 %."""


def latency_bucket(latency_ms: float) -> int:
    """The histogram bucket of a latency (ms)."""
    k = math.floor(BUCKETS_PER_OCTAVE * math.log2(max(latency_ms, MIN_MS))) + _OFFSET
    return min(k, MAX_BUCKET)


def bucket_value(bucket: int) -> float:
    """The value a bucket stands for: its geometric middle (ms)."""
    return float(2.0 ** ((bucket - _OFFSET + 0.5) / BUCKETS_PER_OCTAVE))


def latency_bucket_sql(column: Any, dialect: str) -> ColumnElement[int]:
    """:func:`latency_bucket` as a SQL expression over ``column`` (the raw runs at the edges
    of a range). SQLite: its ``log2`` (math functions; ``app.core.db`` supplies one where the
    build lacks them) and a cast, exact for the non-negative argument; PostgreSQL: ``ln``."""
    if dialect == "postgresql":
        k = func.floor(BUCKETS_PER_OCTAVE * func.ln(func.greatest(column, MIN_MS)) / math.log(2))
        return func.least(cast(k, Integer) + _OFFSET, MAX_BUCKET)
    scaled = BUCKETS_PER_OCTAVE * func.log2(func.max(column, MIN_MS)) + _OFFSET
    return func.min(cast(scaled, Integer), MAX_BUCKET)


def hour_of(stamp: datetime) -> datetime:
    """The UTC hour that holds ``stamp`` (aware)."""
    return stamp.replace(minute=0, second=0, microsecond=0)


def day_of(stamp: datetime) -> datetime:
    """The UTC day (midnight) that holds ``stamp`` (aware)."""
    return stamp.replace(hour=0, minute=0, second=0, microsecond=0)


def days_within(
    hours: tuple[datetime | None, datetime | None],
) -> tuple[
    tuple[datetime | None, datetime | None] | None, list[tuple[datetime | None, datetime | None]]
]:
    """Split a span of full hours ``[first, end)`` into the full days inside it (``None``
    when there are none) and the spans of hours before and after them."""
    first, end = hours
    d1 = None
    if first is not None:
        d1 = day_of(first) if first == day_of(first) else day_of(first) + timedelta(days=1)
    d2 = None if end is None else day_of(end)
    if d1 is not None and d2 is not None and d1 >= d2:
        return None, [hours]
    spans: list[tuple[datetime | None, datetime | None]] = []
    if first is not None and d1 is not None and first < d1:
        spans.append((first, d1))
    if end is not None and d2 is not None and d2 < end:
        spans.append((d2, end))
    return (d1, d2), spans


_SUMS = (
    "runs",
    "windows",
    "latency_ms_sum",
    "limit_exceeded_windows",
    "hoist_windows",
    "hoist_rmse_sum",
    "hoist_mae_sum",
    "hoist_r2_windows",
    "hoist_r2_sum",
    "crowd_windows",
    "crowd_rmse_sum",
    "crowd_mae_sum",
    "crowd_r2_windows",
    "crowd_r2_sum",
)


_STATEMENTS: dict[tuple[str, str, tuple[str, ...], tuple[str, ...]], Any] = {}
"""Upsert statements built once per (dialect, table, keys, columns): building one (its
``excluded`` columns and ``SET`` clause) took ~2.5 ms, most of a single-window request's
storage; a reused statement also hits SQLAlchemy's compiled cache."""


def _upsert_statement(dialect: str, table: Any, keys: Sequence[str], columns: Sequence[str]) -> Any:
    cache_key = (dialect, table.__tablename__, tuple(keys), tuple(columns))
    stmt = _STATEMENTS.get(cache_key)
    if stmt is None:
        insert = postgresql.insert if dialect == "postgresql" else sqlite.insert
        core = table.__table__  # a Core statement: no ORM bulk-insert bookkeeping per call
        base: Any = insert(core)
        summed = [c for c in columns if c not in keys]
        stmt = base.on_conflict_do_update(
            index_elements=list(keys),
            set_={c: core.c[c] + base.excluded[c] for c in summed},
        )
        _STATEMENTS[cache_key] = stmt
    return stmt


def _upsert(
    session: Session | Connection, table: Any, keys: Sequence[str], rows: list[dict[str, Any]]
) -> None:
    """Add ``rows`` to ``table``: insert, or on a key conflict add every other column."""
    if not rows:
        return
    connection = session if isinstance(session, Connection) else session.connection()
    statement = _upsert_statement(connection.dialect.name, table, keys, list(rows[0]))
    execute_many(connection, statement, rows)  # SQLite: on the DB-API cursor (app.core.dbapi)


def record(
    session: Session | Connection,
    runs: Iterable[Mapping[str, Any]],
    windows: Iterable[Mapping[str, Any]],
    *,
    sign: int = 1,
) -> None:
    """Add runs being stored in this transaction (and their window rows) to the rollup
    (``session``: the transaction's session, or its Core connection).

    ``runs``: mappings with ``id``, ``created_at`` (aware), ``model_name``, ``model_version``,
    ``latency_ms``, ``n_windows``; ``windows``: the window rows (``run_id``, the residual
    columns, ``limit_exceeded``). ``sign=-1`` subtracts them (for deleted runs). The sums are
    formed over the given rows only (one request's run, or a bulk loader's chunk), then added
    with one upsert per table.
    """
    key_of: dict[str, tuple[datetime, str, str]] = {}
    hourly: dict[tuple[datetime, str, str], dict[str, Any]] = {}
    latency: dict[tuple[datetime, str, str, int], int] = {}
    daily: dict[tuple[datetime, str, str, int], int] = {}
    for run in runs:
        key = (hour_of(run["created_at"]), run["model_name"], run["model_version"])
        key_of[run["id"]] = key
        sums = hourly.setdefault(key, dict.fromkeys(_SUMS, 0))
        sums["runs"] += sign
        sums["windows"] += sign * int(run["n_windows"])
        sums["latency_ms_sum"] += sign * float(run["latency_ms"])
        bucket = (*key, latency_bucket(float(run["latency_ms"])))
        latency[bucket] = latency.get(bucket, 0) + sign
        day = (day_of(key[0]), *bucket[1:])
        daily[day] = daily.get(day, 0) + sign
    for window in windows:
        sums = hourly[key_of[window["run_id"]]]
        if window.get("limit_exceeded"):
            sums["limit_exceeded_windows"] += sign
        for channel in ("hoist", "crowd"):
            rmse = window.get(f"{channel}_rmse")
            if rmse is not None:
                sums[f"{channel}_windows"] += sign
                sums[f"{channel}_rmse_sum"] += sign * float(rmse)
                sums[f"{channel}_mae_sum"] += sign * float(window.get(f"{channel}_mae") or 0.0)
            r2 = window.get(f"{channel}_r2")
            if r2 is not None:
                sums[f"{channel}_r2_windows"] += sign
                sums[f"{channel}_r2_sum"] += sign * float(r2)
    keys = ("hour", "model_name", "model_version")
    _upsert(
        session,
        PredictionHourly,
        keys,
        [dict(zip(keys, key, strict=True), **sums) for key, sums in sorted(hourly.items())],
    )
    _upsert(
        session,
        PredictionLatencyHourly,
        (*keys, "bucket"),
        [
            dict(zip((*keys, "bucket"), key, strict=True), runs=n)
            for key, n in sorted(latency.items())
        ],
    )
    _upsert(
        session,
        PredictionLatencyDaily,
        ("day", "model_name", "model_version", "bucket"),
        [
            dict(zip(("day", "model_name", "model_version", "bucket"), key, strict=True), runs=n)
            for key, n in sorted(daily.items())
        ],
    )


@dataclass(frozen=True)
class RangeSplit:
    """A filtered range split into full hours (read from the rollup) and raw edges.

    ``hours``: ``(first, end)`` of the full hours ``first <= hour < end`` (``None`` for an
    open side), or ``None`` when no full hour is read from the rollup; ``raw``: the filters of
    the partial hours (or of the whole range) read from the raw runs.
    """

    hours: tuple[datetime | None, datetime | None] | None
    raw: tuple[RunFilter, ...]


def split_range(filters: RunFilter) -> RangeSplit:
    """Full hours from the rollup, partial edge hours raw. Filters by shovel or cycle (tags of
    windows, not in the rollup) read the whole range raw."""
    if filters.shovel_id is not None or filters.cycle_id is not None:
        return RangeSplit(hours=None, raw=(filters,))
    lo, hi = filters.created_after, filters.created_before
    first = None
    if lo is not None:  # the first hour that starts at or after lo
        first = hour_of(lo) if lo == hour_of(lo) else hour_of(lo) + timedelta(hours=1)
    end = None if hi is None else hour_of(hi)
    if first is not None and end is not None and first >= end:
        return RangeSplit(hours=None, raw=(filters,))
    raw: list[RunFilter] = []
    if lo is not None and first is not None and lo < first:
        raw.append(replace(filters, created_after=lo, created_before=first))
    if hi is not None and end is not None and end < hi:
        raw.append(replace(filters, created_after=end, created_before=hi))
    return RangeSplit(hours=(first, end), raw=tuple(raw))

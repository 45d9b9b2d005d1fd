"""Aggregates of stored runs over a time range: the one computation behind
``GET /v1/predictions/summary`` and the dashboard's overview (tiles, table and time series).

:func:`aggregate` groups by model version and/or a time bucket (UTC hour or day). Full hours
come from the hourly rollup (``app.predictions.rollup``), the partial hours at the range's
edges (and any range filtered by shovel or cycle) from the raw runs and windows; the sums of
both are added per group. Counts, sums and means are therefore exactly those of the raw rows
(up to floating-point summation order). Latency percentiles are read from the latency
histogram — the rollup's buckets plus the raw edge runs bucketed in SQL — within
``rollup.RELATIVE_ERROR`` (2.19 %) of the exact percentile.

Everything runs in SQL: per source one ``GROUP BY`` query for the sums and one for the
percentiles (running sums over the histogram by a window function, then the bucket of the two
ranks around ``(n - 1) q``). Python handles one row per group.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields
from datetime import UTC, datetime
from typing import Any, Literal

from sqlalchemy import BigInteger, Select, case, cast, func, select, union_all
from sqlalchemy.orm import Session

from app.predictions import rollup
from app.predictions.filters import RunFilter, filtered
from app.predictions.models import (
    PredictionHourly,
    PredictionLatencyDaily,
    PredictionLatencyHourly,
    PredictionRun,
    PredictionWindow,
)

__all__ = [
    "Bucket",
    "Group",
    "Key",
    "Quantiles",
    "Totals",
    "aggregate",
    "latency_quantiles",
    "parse_bucket",
    "time_bucket",
    "totals",
]

Bucket = Literal["hour", "day"]
Key = tuple[datetime | None, str, str]
"""A group: (time bucket or None, model name or "", model version or "")."""
QUANTILES = (50, 90, 99)
"""Percentiles computed (p50, p90, p99)."""


@dataclass(frozen=True)
class Totals:
    """The additive figures of a group; every mean is a ratio of two of them."""

    runs: int = 0
    windows: int = 0
    latency_ms_sum: float = 0.0
    limit_exceeded_windows: int = 0
    hoist_windows: int = 0
    hoist_rmse_sum: float = 0.0
    hoist_mae_sum: float = 0.0
    hoist_r2_windows: int = 0
    hoist_r2_sum: float = 0.0
    crowd_windows: int = 0
    crowd_rmse_sum: float = 0.0
    crowd_mae_sum: float = 0.0
    crowd_r2_windows: int = 0
    crowd_r2_sum: float = 0.0

    def __add__(self, other: Totals) -> Totals:
        return Totals(**{f.name: getattr(self, f.name) + getattr(other, f.name) for f in _FIELDS})

    def mean(self, name: str) -> float | None:
        """``<name>_sum`` over its count (``latency_ms``: over runs; ``hoist_r2``: over the
        windows with an R²; ``hoist_rmse``/``hoist_mae``: over the windows with residuals)."""
        total = getattr(self, f"{name}_sum")
        if name == "latency_ms":
            n = self.runs
        else:
            channel, metric = name.split("_", 1)
            n = getattr(self, f"{channel}_r2_windows" if metric == "r2" else f"{channel}_windows")
        return float(total) / n if n else None


_FIELDS = fields(Totals)


@dataclass(frozen=True)
class Quantiles:
    """Latency percentiles (ms) read from the histogram; None without runs."""

    p50: float | None = None
    p90: float | None = None
    p99: float | None = None


@dataclass(frozen=True)
class Group:
    """One group of an aggregation."""

    totals: Totals
    latency: Quantiles


def time_bucket(column: Any, bucket: Bucket, dialect: str) -> Any:
    """The UTC hour or day of a timestamp column, in SQL."""
    if dialect == "postgresql":
        return func.date_trunc(bucket, func.timezone("UTC", column))
    # SQLite keeps UTC text 'YYYY-MM-DD HH:MM:SS[.ffffff]': the prefix is the bucket
    return func.substr(column, 1, 13 if bucket == "hour" else 10)


def parse_bucket(value: Any) -> datetime | None:
    """A time bucket as SQL returns it (datetime, or SQLite's text prefix) as aware UTC."""
    if value is None:
        return None
    if isinstance(value, datetime):
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)
    text = str(value)
    if len(text) >= 13:
        return datetime.strptime(text[:13], "%Y-%m-%d %H").replace(tzinfo=UTC)
    return datetime.strptime(text[:10], "%Y-%m-%d").replace(tzinfo=UTC)


def _run_key(dialect: str) -> Any:
    """``prediction_runs.id`` for the join to the windows. On SQLite as ``id || ''``: the
    planner then walks the runs in a covering index (time range first) and looks their windows
    up by ``run_id``, instead of scanning every window and looking each run up by id."""
    return PredictionRun.id.concat("") if dialect == "sqlite" else PredictionRun.id


class _Grouping:
    """The group columns of one source table."""

    def __init__(
        self, time: Any, name: Any, version: Any, *, bucket: Bucket | None, by_version: bool
    ) -> None:
        self.columns: list[Any] = []
        self.has_time = bucket is not None
        self.by_version = by_version
        if bucket is not None:
            self.columns.append(time.label("tb"))
        if by_version:
            self.columns += [name.label("model_name"), version.label("model_version")]

    def key(self, row: Sequence[Any]) -> Key:
        i = 0
        tb = None
        if self.has_time:
            tb, i = parse_bucket(row[0]), 1
        if self.by_version:
            return (tb, str(row[i]), str(row[i + 1]))
        return (tb, "", "")

    @property
    def width(self) -> int:
        return len(self.columns)


def _rollup_where(
    stmt: Select[Any], table: Any, span: tuple[Any, Any], f: RunFilter, *, column: Any = None
) -> Any:
    time = table.hour if column is None else column
    first, end = span
    if first is not None:
        stmt = stmt.where(time >= first)
    if end is not None:
        stmt = stmt.where(time < end)
    if f.model_name is not None:
        stmt = stmt.where(table.model_name == f.model_name)
    if f.model_version is not None:
        stmt = stmt.where(table.model_version == f.model_version)
    return stmt


def _grouping(
    table: Any, column: Any, bucket: Bucket | None, by_version: bool, d: str
) -> _Grouping:
    time = time_bucket(column, bucket, d) if bucket is not None else None
    return _Grouping(
        time, table.model_name, table.model_version, bucket=bucket, by_version=by_version
    )


def _totals(
    session: Session,
    f: RunFilter,
    split: rollup.RangeSplit,
    bucket: Bucket | None,
    by_version: bool,
) -> dict[Key, Totals]:
    d = session.get_bind().dialect.name
    out: dict[Key, Totals] = {}

    def add(key: Key, totals: Totals) -> None:
        out[key] = out.get(key, Totals()) + totals

    if split.hours is not None:
        g = _grouping(PredictionHourly, PredictionHourly.hour, bucket, by_version, d)
        sums = [func.sum(getattr(PredictionHourly, fl.name)) for fl in _FIELDS]
        stmt = _rollup_where(select(*g.columns, *sums), PredictionHourly, split.hours, f)
        for row in session.execute(stmt.group_by(*g.columns) if g.columns else stmt).all():
            if row[g.width] is None:  # no rows: the aggregate row of an ungrouped query
                continue
            add(g.key(row), Totals(*(v or 0 for v in row[g.width :])))
    g = _grouping(PredictionRun, PredictionRun.created_at, bucket, by_version, d)
    for raw in split.raw:
        runs = filtered(
            select(
                *g.columns,
                func.count(),
                func.sum(PredictionRun.n_windows),
                func.sum(PredictionRun.latency_ms),
            ),
            raw,
        )
        for row in session.execute(runs.group_by(*g.columns) if g.columns else runs).all():
            if not row[g.width]:
                continue
            n, windows, latency = row[g.width :]
            add(g.key(row), Totals(runs=int(n), windows=int(windows or 0), latency_ms_sum=latency))
        w = PredictionWindow
        per_window = filtered(
            select(
                *g.columns,
                func.count().filter(w.limit_exceeded.is_(True)),
                *(
                    agg
                    for channel in ("hoist", "crowd")
                    for agg in (
                        func.count(getattr(w, f"{channel}_rmse")),
                        func.sum(getattr(w, f"{channel}_rmse")),
                        func.sum(getattr(w, f"{channel}_mae")),
                        func.count(getattr(w, f"{channel}_r2")),
                        func.sum(getattr(w, f"{channel}_r2")),
                    )
                ),
            ).join(w, w.run_id == _run_key(d)),
            raw,
        )
        stmt = per_window.group_by(*g.columns) if g.columns else per_window
        for row in session.execute(stmt).all():
            v = [x or 0 for x in row[g.width :]]
            add(
                g.key(row),
                Totals(
                    limit_exceeded_windows=int(v[0]),
                    hoist_windows=int(v[1]),
                    hoist_rmse_sum=float(v[2]),
                    hoist_mae_sum=float(v[3]),
                    hoist_r2_windows=int(v[4]),
                    hoist_r2_sum=float(v[5]),
                    crowd_windows=int(v[6]),
                    crowd_rmse_sum=float(v[7]),
                    crowd_mae_sum=float(v[8]),
                    crowd_r2_windows=int(v[9]),
                    crowd_r2_sum=float(v[10]),
                ),
            )
    return out


def _histogram(
    session: Session,
    f: RunFilter,
    split: rollup.RangeSplit,
    bucket: Bucket | None,
    by_version: bool,
) -> tuple[Any, _Grouping] | None:
    """The latency histogram rows (group columns, ``bucket``, ``n``) of the range: the
    rollup's for the full hours (the daily histogram's for the full days among them unless
    the buckets are hours), the raw runs bucketed in SQL for the edges (UNION ALL)."""
    d = session.get_bind().dialect.name
    parts: list[Select[Any]] = []
    t = PredictionLatencyHourly
    g = _grouping(t, t.hour, bucket, by_version, d)
    if split.hours is not None:
        hourly = [split.hours]
        if bucket != "hour":  # full days from the daily histogram
            days, hourly = rollup.days_within(split.hours)
            if days is not None:
                daily = PredictionLatencyDaily
                gd = _grouping(daily, daily.day, bucket, by_version, d)
                cols = (*gd.columns, daily.bucket.label("bucket"), daily.runs.label("n"))
                parts.append(_rollup_where(select(*cols), daily, days, f, column=daily.day))
        for span in hourly:
            cols = (*g.columns, t.bucket.label("bucket"), t.runs.label("n"))
            parts.append(_rollup_where(select(*cols), t, span, f))
    raw_g = _grouping(PredictionRun, PredictionRun.created_at, bucket, by_version, d)
    b = rollup.latency_bucket_sql(PredictionRun.latency_ms, d)
    for raw in split.raw:
        parts.append(
            filtered(
                select(*raw_g.columns, b.label("bucket"), func.count().label("n")), raw
            ).group_by(*raw_g.columns, b)
        )
    if not parts:
        return None
    return (parts[0] if len(parts) == 1 else union_all(*parts)).subquery("hist"), g


def _quantiles(
    session: Session,
    f: RunFilter,
    split: rollup.RangeSplit,
    bucket: Bucket | None,
    by_version: bool,
) -> dict[Key, Quantiles]:
    """Percentiles per group, in SQL: sum the histogram per (group, bucket), running sums by a
    window function, then per percentile the buckets holding the ranks ``lo = floor((n - 1) q)``
    and ``lo + 1``; their middles are interpolated here (one row per group)."""
    found = _histogram(session, f, split, bucket, by_version)
    if found is None:
        return {}
    hist, g = found
    names = [c.name for c in g.columns]
    hg = [hist.c[n] for n in names]
    h = (
        select(*hg, hist.c.bucket, cast(func.sum(hist.c.n), BigInteger).label("c"))
        .group_by(*hg, hist.c.bucket)
        .subquery("h")
    )
    pg = [h.c[n] for n in names]
    part = pg or None
    running = func.sum(h.c.c).over(partition_by=part, order_by=h.c.bucket)
    cum = select(
        *pg,
        h.c.bucket,
        h.c.c,
        cast(running, BigInteger).label("upto"),
        cast(func.sum(h.c.c).over(partition_by=part), BigInteger).label("total"),
    ).subquery("cum")
    cg = [cum.c[n] for n in names]
    cols = []
    for q in QUANTILES:
        lo = (cum.c.total - 1) * q // 100
        hi = case((lo + 1 < cum.c.total, lo + 1), else_=lo)
        for rank in (lo, hi):
            inside = (cum.c.upto - cum.c.c <= rank) & (rank < cum.c.upto)
            cols.append(func.max(case((inside, cum.c.bucket))))
    stmt = select(*cg, func.max(cum.c.total), *cols)
    if cg:
        stmt = stmt.group_by(*cg)
    out: dict[Key, Quantiles] = {}
    for row in session.execute(stmt).all():
        total = row[g.width]
        if not total:
            continue
        n = int(total)
        values: list[float] = []
        for i, q in enumerate(QUANTILES):
            b_lo, b_hi = row[g.width + 1 + 2 * i], row[g.width + 2 + 2 * i]
            frac = ((n - 1) * q % 100) / 100
            low, high = rollup.bucket_value(int(b_lo)), rollup.bucket_value(int(b_hi))
            values.append(low + frac * (high - low))
        out[g.key(row)] = Quantiles(*values)
    return out


def latency_quantiles(
    *, session: Session, filters: RunFilter, by_version: bool, bucket: Bucket | None = None
) -> dict[Key, Quantiles]:
    """The latency percentiles alone of :func:`aggregate`'s groups."""
    return _quantiles(session, filters, rollup.split_range(filters), bucket, by_version)


def totals(
    *, session: Session, filters: RunFilter, bucket: Bucket | None = None
) -> dict[Key, Totals]:
    """The totals alone of :func:`aggregate`'s per-version groups (no latency histogram):
    full hours from the rollup, the partial hours at the edges from the raw rows."""
    return _totals(session, filters, rollup.split_range(filters), bucket, True)


def aggregate(
    *, session: Session, filters: RunFilter, by_version: bool, bucket: Bucket | None = None
) -> dict[Key, Group]:
    """Totals and latency percentiles of the filtered runs, per model version (``by_version``)
    and/or time bucket, or overall (key ``(None, "", "")``)."""
    split = rollup.split_range(filters)
    totals = _totals(session, filters, split, bucket, by_version)
    quantiles = _quantiles(session, filters, split, bucket, by_version)
    return {
        key: Group(totals=t, latency=quantiles.get(key, Quantiles()))
        for key, t in totals.items()
        if t.runs
    }

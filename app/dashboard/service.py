"""Data of the dashboard pages (keyword-only functions taking the session; they only read).

Every aggregate is computed in the database (``GROUP BY`` a time bucket or a model version);
Python handles one row per bucket, per version or per listed run, never every stored run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from datetime import datetime, timedelta
from typing import Any, Literal

from sqlalchemy import Select, func, select
from sqlalchemy.orm import Session, aliased

from app.keys.models import ApiKey
from app.predictions.aggregates import Bucket, Totals, aggregate, totals
from app.predictions.filters import RunFilter, filtered
from app.predictions.models import PredictionRun, PredictionWindow
from app.registry.models import AliasEvent, ModelVersion, RegisteredModel

__all__ = [
    "HEALTH_MULTIPLE",
    "RANGES",
    "AuditEntry",
    "Bucket",
    "HealthRow",
    "RunPage",
    "RunRow",
    "SeriesPoint",
    "audit_log",
    "model_health",
    "previous_version",
    "runs_page",
    "time_range",
    "time_series",
]

HEALTH_MULTIPLE = 2.0
"""A version is flagged when its recent daily residual RMSE exceeds this multiple of the RMSE
of its own validation split (``manifest.metrics.validation.<channel>_rmse``)."""

RANGES: dict[str, timedelta] = {
    "hour": timedelta(hours=1),
    "day": timedelta(days=1),
    "week": timedelta(days=7),
}
SortKey = Literal["created_at", "latency_ms", "n_windows", "n_steps"]
SORT_KEYS: tuple[SortKey, ...] = ("created_at", "latency_ms", "n_windows", "n_steps")


def time_range(
    name: str, *, now: datetime, start: datetime | None = None, end: datetime | None = None
) -> tuple[datetime | None, datetime | None, Bucket]:
    """Bounds and plot bucket of a named range (hour, day, week, custom, all)."""
    if name in RANGES:
        span = RANGES[name]
        return now - span, None, "hour" if span <= timedelta(days=2) else "day"
    if name == "custom":
        lo, hi = start, end
        if lo is not None and hi is not None and hi - lo <= timedelta(days=2):
            return lo, hi, "hour"
        return lo, hi, "day"
    return None, None, "day"


@dataclass(frozen=True)
class SeriesPoint:
    """One time bucket of one model version."""

    bucket: datetime
    model: str
    runs: int
    windows: int
    latency_mean_ms: float | None
    latency_p50_ms: float | None
    latency_p99_ms: float | None
    exceeded_windows: int
    hoist_rmse: float | None
    crowd_rmse: float | None
    hoist_r2: float | None
    crowd_r2: float | None


def time_series(*, session: Session, filters: RunFilter, bucket: Bucket) -> list[SeriesPoint]:
    """Per bucket and model version: runs, windows, latency mean, p50 and p99, windows over a
    drive limit and mean residual RMSE/R² — :func:`app.predictions.aggregates.aggregate`, the
    computation of the summary (rollup for full hours, raw rows at the edges, percentiles from
    the latency histogram)."""
    groups = aggregate(session=session, filters=filters, by_version=True, bucket=bucket)
    out = [
        SeriesPoint(
            bucket=key[0],
            model=f"{key[1]}:{key[2]}",
            runs=g.totals.runs,
            windows=g.totals.windows,
            latency_mean_ms=g.totals.mean("latency_ms"),
            latency_p50_ms=g.latency.p50,
            latency_p99_ms=g.latency.p99,
            exceeded_windows=g.totals.limit_exceeded_windows,
            hoist_rmse=g.totals.mean("hoist_rmse"),
            crowd_rmse=g.totals.mean("crowd_rmse"),
            hoist_r2=g.totals.mean("hoist_r2"),
            crowd_r2=g.totals.mean("crowd_r2"),
        )
        for key, g in groups.items()
        if key[0] is not None
    ]
    out.sort(key=lambda p: (p.bucket, p.model))
    return out


@dataclass(frozen=True)
class RunRow:
    """One row of the runs list."""

    id: str
    created_at: datetime
    endpoint: str
    model: str
    latency_ms: float
    n_windows: int
    n_steps: int
    limit_exceeded: bool | None
    shovels: str


@dataclass(frozen=True)
class RunPage:
    """A page of the runs list."""

    rows: list[RunRow]
    total: int
    page: int
    pages: int


def _runs_query(stmt: Select[Any], filters: RunFilter, over_limit: bool) -> Select[Any]:
    """``stmt`` with the listing's filters. The tag filters are ``id IN (SELECT run_id FROM
    prediction_windows WHERE shovel_id = ?)``: the tag's index finds the few matching windows,
    where a correlated ``EXISTS`` would test every run."""
    stmt = filtered(stmt, replace(filters, shovel_id=None, cycle_id=None))
    tagged = aliased(PredictionWindow)
    for column, value in (
        (tagged.shovel_id, filters.shovel_id),
        (tagged.cycle_id, filters.cycle_id),
    ):
        if value is not None:
            stmt = stmt.where(PredictionRun.id.in_(select(tagged.run_id).where(column == value)))
    if over_limit:
        stmt = stmt.where(PredictionRun.limit_exceeded.is_(True))
    return stmt


def runs_page(
    *,
    session: Session,
    filters: RunFilter,
    over_limit: bool = False,
    sort: SortKey = "created_at",
    descending: bool = True,
    page: int = 1,
    per_page: int = 50,
) -> RunPage:
    """A page of runs (the filters of ``GET /v1/predictions`` plus "over a drive limit"),
    sorted by ``sort``; the shovels of the listed runs come from one grouped query."""
    total = int(
        session.scalar(
            _runs_query(select(func.count()).select_from(PredictionRun), filters, over_limit)
        )
        or 0
    )
    pages = max(1, math.ceil(total / per_page))
    page = min(max(page, 1), pages)
    column = getattr(PredictionRun, sort)
    order = [column.desc() if descending else column.asc(), PredictionRun.id.desc()]
    runs = session.scalars(
        _runs_query(select(PredictionRun), filters, over_limit)
        .order_by(*order)
        .offset((page - 1) * per_page)
        .limit(per_page)
    ).all()
    ids = [r.id for r in runs]
    shovels: dict[str, list[str]] = {}
    if ids:
        tagged = aliased(PredictionWindow)
        for run_id, shovel in session.execute(
            select(tagged.run_id, tagged.shovel_id)
            .where(tagged.run_id.in_(ids), tagged.shovel_id.is_not(None))
            .group_by(tagged.run_id, tagged.shovel_id)
        ).all():
            shovels.setdefault(run_id, []).append(str(shovel))
    rows = [
        RunRow(
            id=r.id,
            created_at=r.created_at,
            endpoint=r.endpoint,
            model=f"{r.model_name}:{r.model_version}",
            latency_ms=r.latency_ms,
            n_windows=r.n_windows,
            n_steps=r.n_steps,
            limit_exceeded=r.limit_exceeded,
            shovels=", ".join(sorted(shovels.get(r.id, []))),
        )
        for r in runs
    ]
    return RunPage(rows=rows, total=total, page=page, pages=pages)


@dataclass(frozen=True)
class AuditEntry:
    """One alias move: who, when, which alias, from which version to which."""

    when: datetime
    who: str
    model: str
    alias: str
    from_version: str | None
    to_version: str


def audit_log(*, session: Session, limit: int = 100) -> list[AuditEntry]:
    """The latest alias moves, newest first (table ``model_alias_events``)."""
    source = aliased(ModelVersion)
    target = aliased(ModelVersion)
    rows = session.execute(
        select(
            AliasEvent.created_at,
            ApiKey.name,
            AliasEvent.key_id,
            RegisteredModel.name,
            AliasEvent.alias,
            source.version,
            target.version,
        )
        .join(RegisteredModel, RegisteredModel.id == AliasEvent.model_id)
        .join(target, target.id == AliasEvent.to_version_id)
        .outerjoin(source, source.id == AliasEvent.from_version_id)
        .outerjoin(ApiKey, ApiKey.id == AliasEvent.key_id)
        .order_by(AliasEvent.id.desc())
        .limit(limit)
    ).all()
    return [
        AuditEntry(
            when=r[0],
            who=(f"{r[1]} (key {r[2]})" if r[2] is not None else "service (start-up or auth off)"),
            model=r[3],
            alias=r[4],
            from_version=r[5],
            to_version=r[6],
        )
        for r in rows
    ]


def previous_version(*, session: Session, model_id: int, alias: str) -> str | None:
    """The version a rollback of ``alias`` would move it to (its last move's origin)."""
    last = session.scalars(
        select(AliasEvent)
        .where(AliasEvent.model_id == model_id, AliasEvent.alias == alias)
        .order_by(AliasEvent.id.desc())
    ).first()
    if last is None or last.from_version_id is None:
        return None
    earlier = session.get(ModelVersion, last.from_version_id)
    return None if earlier is None else earlier.version


@dataclass(frozen=True)
class HealthRow:
    """One model version's daily residuals beside its validation residuals."""

    model: str
    days: list[str]
    hoist_rmse: list[float | None]
    crowd_rmse: list[float | None]
    hoist_windows: list[int]
    crowd_windows: list[int]
    hoist_reference: float | None
    crowd_reference: float | None
    hoist_recent: float | None
    crowd_recent: float | None
    flags: list[str]


def _reference(manifest: dict[str, Any], channel: str) -> float | None:
    validation = (manifest.get("metrics") or {}).get("validation") or {}
    value = validation.get(f"{channel}_rmse")
    return float(value) if isinstance(value, int | float) else None


def model_health(
    *, session: Session, since: datetime | None, multiple: float = HEALTH_MULTIPLE
) -> list[HealthRow]:
    """Per model version and UTC day: the mean hoist and crowd residual RMSE of the windows
    sent with measured forces; flagged when the most recent day's mean exceeds ``multiple`` x
    the version's validation RMSE from its manifest.

    Read by :func:`app.predictions.aggregates.totals`, the summary's computation: the full
    hours from the hourly rollup (its per-channel window counts and RMSE sums), a partial
    hour at ``since`` from the raw windows; the page's 30 days are whole days, so it reads no
    window row.
    """
    groups = totals(session=session, filters=RunFilter(created_after=since), bucket="day")
    by_model: dict[tuple[str, str], list[tuple[datetime, Totals]]] = {}
    for (day, name, version), t in sorted(groups.items(), key=lambda kv: (kv[0][1:], kv[0][0])):
        if day is None or not (t.hoist_windows or t.crowd_windows):
            continue
        by_model.setdefault((name, version), []).append((day, t))
    if not by_model:
        return []
    manifests = {
        (name, version): manifest
        for name, version, manifest in session.execute(
            select(RegisteredModel.name, ModelVersion.version, ModelVersion.manifest)
            .join(RegisteredModel, RegisteredModel.id == ModelVersion.model_id)
            .where(RegisteredModel.name.in_({name for name, _ in by_model}))
        ).all()
    }
    out: list[HealthRow] = []
    for (name, version), rows in by_model.items():
        manifest = manifests.get((name, version))
        if manifest is None:  # runs of a version no longer registered
            continue
        hoist_ref = _reference(manifest, "hoist")
        crowd_ref = _reference(manifest, "crowd")
        hoist = [t.mean("hoist_rmse") for _, t in rows]
        crowd = [t.mean("crowd_rmse") for _, t in rows]
        hoist_recent = next((v for v in reversed(hoist) if v is not None), None)
        crowd_recent = next((v for v in reversed(crowd) if v is not None), None)
        flags = []
        for label, recent, ref in (
            ("hoist", hoist_recent, hoist_ref),
            ("crowd", crowd_recent, crowd_ref),
        ):
            if recent is not None and ref is not None and recent > multiple * ref:
                flags.append(
                    f"{label} residual {recent:.4g} N > {multiple:g} x validation {ref:.4g} N"
                )
        out.append(
            HealthRow(
                model=f"{name}:{version}",
                days=[day.date().isoformat() for day, _ in rows],
                hoist_rmse=hoist,
                crowd_rmse=crowd,
                hoist_windows=[t.hoist_windows for _, t in rows],
                crowd_windows=[t.crowd_windows for _, t in rows],
                hoist_reference=hoist_ref,
                crowd_reference=crowd_ref,
                hoist_recent=hoist_recent,
                crowd_recent=crowd_recent,
                flags=flags,
            )
        )
    out.sort(key=lambda h: h.model)
    return out

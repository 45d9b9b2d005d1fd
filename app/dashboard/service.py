"""Data of the dashboard pages (keyword-only functions taking the session; they only read).

Every aggregate is computed in the database (``GROUP BY`` a time bucket or a model version);
Python handles one row per bucket, per version or per listed run, never every stored run.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime, timedelta
from typing import Any, Literal

import numpy as np
import torch
from sqlalchemy import Select, func, select
from sqlalchemy.orm import Session, aliased

from app.core.errors import NotFound
from app.keys.models import ApiKey
from app.predictions.models import PredictionRun, PredictionWindow
from app.predictions.service import (
    RunFilter,
    _filtered,
    decode_arrays,
    optional_float,
    run_totals,
    run_windows,
)
from app.registry.models import AliasEvent, ModelVersion, RegisteredModel
from hpinn.physics.kinematics import tip_position

__all__ = [
    "HEALTH_MULTIPLE",
    "RANGES",
    "AuditEntry",
    "HealthRow",
    "RunPage",
    "RunRow",
    "SeriesPoint",
    "audit_log",
    "model_health",
    "run_csv",
    "run_detail",
    "run_json",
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
Bucket = Literal["hour", "day"]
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


def _bucket_expr(bucket: Bucket, dialect: str) -> Any:
    column = PredictionRun.created_at
    if dialect == "postgresql":
        return func.date_trunc(bucket, func.timezone("UTC", column))
    # SQLite keeps UTC text 'YYYY-MM-DD HH:MM:SS[.ffffff]': the prefix is the bucket
    return func.substr(column, 1, 13 if bucket == "hour" else 10)


def _run_key(dialect: str) -> Any:
    """``prediction_runs.id`` for the join to the windows. On SQLite as ``id || ''``: the
    planner then walks the runs in a covering index (time range first) and looks their windows
    up by ``run_id``, instead of scanning every window and looking each run up by id."""
    return PredictionRun.id.concat("") if dialect == "sqlite" else PredictionRun.id


def _parse_bucket(value: Any) -> datetime:
    if isinstance(value, datetime):
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)
    text = str(value)
    stamp = datetime.strptime(text, "%Y-%m-%d %H") if len(text) == 13 else None
    if stamp is None:
        stamp = datetime.strptime(text[:10], "%Y-%m-%d")
    return stamp.replace(tzinfo=UTC)


@dataclass(frozen=True)
class SeriesPoint:
    """One time bucket of one model version."""

    bucket: datetime
    model: str
    runs: int
    windows: int
    latency_mean_ms: float | None
    exceeded_windows: int
    hoist_rmse: float | None
    crowd_rmse: float | None
    hoist_r2: float | None
    crowd_r2: float | None


def time_series(*, session: Session, filters: RunFilter, bucket: Bucket) -> list[SeriesPoint]:
    """Per bucket and model version: runs, windows, mean latency (from ``prediction_runs``) and
    windows over a drive limit and mean residual RMSE/R² (from ``prediction_windows``), each
    one ``GROUP BY`` query."""
    dialect = session.get_bind().dialect.name
    b = _bucket_expr(bucket, dialect).label("bucket")
    runs_stmt = _filtered(
        select(b, PredictionRun.model_name, PredictionRun.model_version, *run_totals()),
        filters,
    ).group_by(b, PredictionRun.model_name, PredictionRun.model_version)
    win_stmt = _filtered(
        select(
            b,
            PredictionRun.model_name,
            PredictionRun.model_version,
            func.count().filter(PredictionWindow.limit_exceeded.is_(True)),
            func.avg(PredictionWindow.hoist_rmse),
            func.avg(PredictionWindow.crowd_rmse),
            func.avg(PredictionWindow.hoist_r2),
            func.avg(PredictionWindow.crowd_r2),
        ).join(PredictionWindow, PredictionWindow.run_id == _run_key(dialect)),
        filters,
    ).group_by(b, PredictionRun.model_name, PredictionRun.model_version)
    windows = {(str(r[0]), r[1], r[2]): r[3:] for r in session.execute(win_stmt).all()}
    out: list[SeriesPoint] = []
    for row in session.execute(runs_stmt).all():
        w = windows.get((str(row[0]), row[1], row[2]), (0, None, None, None, None))
        out.append(
            SeriesPoint(
                bucket=_parse_bucket(row[0]),
                model=f"{row[1]}:{row[2]}",
                runs=int(row[3]),
                windows=int(row[4] or 0),
                latency_mean_ms=optional_float(row[5]),
                exceeded_windows=int(w[0] or 0),
                hoist_rmse=optional_float(w[1]),
                crowd_rmse=optional_float(w[2]),
                hoist_r2=optional_float(w[3]),
                crowd_r2=optional_float(w[4]),
            )
        )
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
    stmt = _filtered(stmt, replace(filters, shovel_id=None, cycle_id=None))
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


_PLOTTED = (
    "hoist_force",
    "crowd_force",
    "tangential_resistance",
    "normal_resistance",
    "loaded_mass",
    "kinetic_energy",
    "potential_energy",
)
_LIMIT_CHANNELS = {"hoist_force": "hoist_force", "crowd_force": "crowd_force"}


def _round(values: np.ndarray[Any, Any]) -> list[float | None]:
    return [None if not math.isfinite(v) else float(f"{v:.6g}") for v in values.tolist()]


def _window_plot(row: PredictionWindow, dipper_length: float | None) -> dict[str, Any]:
    """The arrays one window's plots need (rounded to 6 significant digits)."""
    arrays = decode_arrays(row.arrays)
    n = row.n_steps
    t = np.arange(n, dtype=np.float64) * row.dt
    out: dict[str, Any] = {
        "position": row.position,
        "shovel_id": row.shovel_id,
        "cycle_id": row.cycle_id,
        "steps": n,
        "dt": row.dt,
        "t": _round(t),
        "series": {},
        "measured": {},
        "residual": {},
        "limits": {},
        "exceeded": {},
        "tip": None,
        "pile": None,
        "metrics": {
            "hoist_rmse": row.hoist_rmse,
            "hoist_r2": row.hoist_r2,
            "crowd_rmse": row.crowd_rmse,
            "crowd_r2": row.crowd_r2,
        },
    }
    for name in _PLOTTED:
        value = arrays.get(f"out_{name}")
        if value is not None:
            out["series"][name] = _round(value)
    for name in ("hoist_force", "crowd_force"):
        measured = arrays.get(f"measured_{name}")
        predicted = arrays.get(f"out_{name}")
        if measured is not None and predicted is not None:
            out["measured"][name] = _round(measured)
            out["residual"][name] = _round(predicted - measured)
    checks = (row.limits or {}).get("checks", {})
    for name, channel in _LIMIT_CHANNELS.items():
        check = checks.get(name)
        predicted = arrays.get(f"out_{channel}")
        if check is None or predicted is None:
            continue
        limit = float(check["limit"])
        out["limits"][name] = limit
        out["exceeded"][name] = np.flatnonzero(np.abs(predicted) > limit).tolist()
    if dipper_length is not None and "psi" in arrays and "r" in arrays:
        tip = tip_position(
            torch.from_numpy(arrays["psi"]), torch.from_numpy(arrays["r"]), dipper_length
        ).numpy()
        out["tip"] = {"x": _round(tip[:, 0]), "y": _round(tip[:, 1])}
        depth = arrays.get("depth")
        if depth is not None:
            inside = np.flatnonzero(depth > 0)
            if inside.size:
                # depth is measured vertically below the pile surface at the tip's x
                order = inside[np.argsort(tip[inside, 0], kind="stable")]
                out["pile"] = {
                    "x": _round(tip[order, 0]),
                    "y": _round(tip[order, 1] + depth[order]),
                }
    return out


@dataclass(frozen=True)
class RunDetail:
    """A run, its serving version and a page of its windows' plot data."""

    run: PredictionRun
    version: ModelVersion | None
    windows: list[dict[str, Any]]
    window_offset: int
    window_limit: int
    drive_limits: dict[str, Any] = field(default_factory=dict)


def run_detail(
    *, session: Session, run_id: str, window_offset: int = 0, window_limit: int = 8
) -> RunDetail:
    """A run with the plot data of windows ``window_offset`` .. ``+window_limit``; the tip
    path uses the dipper length of the shovel in the serving version's manifest."""
    run, rows = run_windows(
        session=session, run_id=run_id, window_offset=window_offset, window_limit=window_limit
    )
    version = session.get(ModelVersion, run.model_version_id)
    shovel = (version.manifest.get("shovel") or {}) if version is not None else {}
    dipper = shovel.get("dipper_length")
    windows = [_window_plot(r, float(dipper) if dipper is not None else None) for r in rows]
    return RunDetail(
        run=run,
        version=version,
        windows=windows,
        window_offset=window_offset,
        window_limit=window_limit,
    )


def _all_windows(session: Session, run_id: str) -> tuple[PredictionRun, Sequence[PredictionWindow]]:
    run = session.get(PredictionRun, run_id)
    if run is None:
        raise NotFound(f"no prediction with id {run_id!r}")
    rows = session.scalars(
        select(PredictionWindow)
        .where(PredictionWindow.run_id == run_id)
        .order_by(PredictionWindow.position)
    ).all()
    return run, rows


def run_json(*, session: Session, run_id: str) -> str:
    """The whole run (every window, inputs, outputs and measurements) as JSON text."""
    run, rows = _all_windows(session, run_id)
    body = {
        "id": run.id,
        "created_at": run.created_at.isoformat(),
        "endpoint": run.endpoint,
        "model": {
            "name": run.model_name,
            "version": run.model_version,
            "sha256": run.model_sha256,
            "kind": run.model_kind,
        },
        "latency_ms": run.latency_ms,
        "n_windows": run.n_windows,
        "n_steps": run.n_steps,
        "limit_exceeded": run.limit_exceeded,
        "windows": [
            {
                "index": w.position,
                "shovel_id": w.shovel_id,
                "cycle_id": w.cycle_id,
                "start_index": w.start_index,
                "dt": w.dt,
                "drive_limits": w.limits,
                "arrays": {k: v.tolist() for k, v in decode_arrays(w.arrays).items()},
            }
            for w in rows
        ],
    }
    return json.dumps(body)


def run_csv(*, session: Session, run_id: str) -> str:
    """The run as CSV: one line per sample (window, step, t and every stored array)."""
    _run, rows = _all_windows(session, run_id)
    decoded = [(w, decode_arrays(w.arrays)) for w in rows]
    names = sorted({k for _, arrays in decoded for k in arrays})
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(["window", "shovel_id", "cycle_id", "step", "t", *names])
    for w, arrays in decoded:
        for i in range(w.n_steps):
            values = [repr(float(arrays[k][i])) if k in arrays else "" for k in names]
            writer.writerow([w.position, w.shovel_id or "", w.cycle_id or "", i, i * w.dt, *values])
    return buffer.getvalue()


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
    windows: list[int]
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
    """Per model version and UTC day: the mean hoist and crowd residual RMSE of windows sent
    with measured forces (one ``GROUP BY`` query); flagged when the most recent day's mean
    exceeds ``multiple`` x the version's validation RMSE from its manifest."""
    dialect = session.get_bind().dialect.name
    day = _bucket_expr("day", dialect).label("day")
    stmt = (
        select(
            PredictionRun.model_version_id,
            day,
            func.avg(PredictionWindow.hoist_rmse),
            func.avg(PredictionWindow.crowd_rmse),
            func.count(),
        )
        .join(PredictionWindow, PredictionWindow.run_id == PredictionRun.id)
        .where(
            (PredictionWindow.hoist_rmse.is_not(None)) | (PredictionWindow.crowd_rmse.is_not(None))
        )
        .group_by(PredictionRun.model_version_id, day)
        .order_by(PredictionRun.model_version_id, day)
    )
    if since is not None:
        stmt = stmt.where(PredictionRun.created_at >= since)
    by_version: dict[int, list[Any]] = {}
    for row in session.execute(stmt).all():
        by_version.setdefault(int(row[0]), []).append(row)
    out: list[HealthRow] = []
    for version_id, rows in by_version.items():
        version = session.get(ModelVersion, version_id)
        if version is None:
            continue
        hoist_ref = _reference(version.manifest, "hoist")
        crowd_ref = _reference(version.manifest, "crowd")
        hoist = [optional_float(r[2]) for r in rows]
        crowd = [optional_float(r[3]) for r in rows]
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
                model=f"{version.model.name}:{version.version}",
                days=[_parse_bucket(r[1]).date().isoformat() for r in rows],
                hoist_rmse=hoist,
                crowd_rmse=crowd,
                windows=[int(r[4]) for r in rows],
                hoist_reference=hoist_ref,
                crowd_reference=crowd_ref,
                hoist_recent=hoist_recent,
                crowd_recent=crowd_recent,
                flags=flags,
            )
        )
    out.sort(key=lambda h: h.model)
    return out

"""Reading stored runs: one run and its windows, the keyset-paginated listing, the summary.

``GET /v1/predictions/{id}`` (:func:`get_run`), ``GET /v1/predictions`` (:func:`list_runs`,
cursors on ``(created_at, id)``) and ``GET /v1/predictions/summary`` (:func:`summarize`, the
figures of ``app.predictions.aggregates``, the same computation as the dashboard's overview).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.core.errors import NotFound
from app.core.pagination import keyset_page
from app.predictions import aggregates
from app.predictions.aggregates import Quantiles
from app.predictions.filters import RunFilter, filtered
from app.predictions.models import PredictionRun, PredictionWindow
from app.predictions.schemas import (
    ChannelResidual,
    DriveLimits,
    LatencyStats,
    PredictionSummary,
    Residuals,
    ResidualStats,
    VersionSummary,
)
from app.predictions.service import window_result
from app.predictions.storage import decode_arrays

__all__ = [
    "RunFilter",
    "get_run",
    "latency_stats",
    "list_runs",
    "optional_float",
    "run_windows",
    "summarize",
]


def optional_float(value: Any) -> float | None:
    """A SQL aggregate as a float, ``None`` kept (e.g. ``AVG`` over no rows)."""
    return None if value is None else float(value)


def _stored_result(
    row: PredictionWindow, *, include_arrays: bool, run_warnings: Sequence[str] = ()
) -> dict[str, Any]:
    arrays = decode_arrays(row.arrays)
    hoist = crowd = None
    if row.hoist_rmse is not None and row.hoist_mae is not None:
        hoist = ChannelResidual(rmse=row.hoist_rmse, mae=row.hoist_mae, r2=row.hoist_r2)
    if row.crowd_rmse is not None and row.crowd_mae is not None:
        crowd = ChannelResidual(rmse=row.crowd_rmse, mae=row.crowd_mae, r2=row.crowd_r2)
    residuals = Residuals(hoist_force=hoist, crowd_force=crowd) if hoist or crowd else None
    result = window_result(
        index=row.position,
        window=None,
        dt=row.dt,
        outputs=arrays,
        residuals=residuals,
        limits=DriveLimits.model_validate(row.limits) if row.limits else None,
        warnings=[*run_warnings, *(row.warnings or ())],  # as the response gave them
        shovel_id=row.shovel_id,
        cycle_id=row.cycle_id,
        start_index=row.start_index,
    )
    inputs = None
    if include_arrays:
        inputs = {k: v.tolist() for k, v in arrays.items() if not k.startswith("out_")}
    return {**result.model_dump(), "inputs": inputs}


def run_windows(
    *, session: Session, run_id: str, window_offset: int, window_limit: int
) -> tuple[PredictionRun, Sequence[PredictionWindow]]:
    """A stored run and its window rows ``window_offset`` .. ``+window_limit`` (by position).

    Raises:
        NotFound: no run ``run_id``.
    """
    run = session.get(PredictionRun, run_id)
    if run is None:
        raise NotFound(f"no prediction with id {run_id!r}")
    rows = session.scalars(
        select(PredictionWindow)
        .where(PredictionWindow.run_id == run_id)
        .order_by(PredictionWindow.position)
        .offset(window_offset)
        .limit(window_limit)
    ).all()
    return run, rows


def get_run(
    *,
    session: Session,
    run_id: str,
    window_offset: int = 0,
    window_limit: int = 100,
    include_arrays: bool = True,
) -> tuple[PredictionRun, list[dict[str, Any]]]:
    """A stored run and a page of its windows (``window_offset``, ``window_limit``).

    Raises:
        NotFound: no run ``run_id``.
    """
    run, rows = run_windows(
        session=session, run_id=run_id, window_offset=window_offset, window_limit=window_limit
    )
    return run, stored_window_results(run, rows, inputs=include_arrays)


def stored_window_results(
    run: PredictionRun, rows: Sequence[PredictionWindow], *, inputs: bool
) -> list[dict[str, Any]]:
    """The stored windows ``rows`` of ``run`` as the response gave them (``WindowResult``
    fields, the run's configuration warnings first), plus ``inputs`` (the arrays used) when
    ``inputs``, else ``None``."""
    run_warnings = run.warnings or ()
    return [_stored_result(r, include_arrays=inputs, run_warnings=run_warnings) for r in rows]


def list_runs(
    *, session: Session, filters: RunFilter, limit: int = 50, cursor: str | None = None
) -> tuple[list[PredictionRun], str | None]:
    """A page of runs, newest first (keyset pagination on ``(created_at, id)``)."""
    stmt = filtered(select(PredictionRun), filters)
    return keyset_page(
        session=session,
        stmt=stmt,
        created_at=PredictionRun.created_at,
        id_=PredictionRun.id,
        limit=limit,
        cursor=cursor,
    )


def latency_stats(group: aggregates.Group | None) -> LatencyStats:
    """The latency figures of a group: histogram percentiles, exact mean."""
    if group is None or not group.totals.runs:
        return LatencyStats(p50=None, p90=None, p99=None, mean=None)
    q = group.latency
    return LatencyStats(p50=q.p50, p90=q.p90, p99=q.p99, mean=group.totals.mean("latency_ms"))


def _residuals(t: aggregates.Totals) -> dict[str, ResidualStats]:
    return {
        f"{channel}_force": ResidualStats(
            windows=getattr(t, f"{channel}_windows"),
            rmse_mean=t.mean(f"{channel}_rmse"),
            mae_mean=t.mean(f"{channel}_mae"),
            r2_mean=t.mean(f"{channel}_r2"),
        )
        for channel in ("hoist", "crowd")
    }


def summarize(*, session: Session, filters: RunFilter) -> PredictionSummary:
    """Counts, latency percentiles and residual statistics, overall and by model version
    (:func:`app.predictions.aggregates.aggregate`: the hourly rollup for full hours, the raw
    rows for the edges; percentiles from the latency histogram, within 2.19 %)."""
    by_version = aggregates.aggregate(session=session, filters=filters, by_version=True)
    totals = sum((g.totals for g in by_version.values()), aggregates.Totals())
    overall = aggregates.latency_quantiles(session=session, filters=filters, by_version=False)
    versions = [
        VersionSummary(
            model_name=key[1],
            model_version=key[2],
            runs=g.totals.runs,
            windows=g.totals.windows,
            limit_exceeded_windows=g.totals.limit_exceeded_windows,
            latency_ms=latency_stats(g),
            residuals=_residuals(g.totals),
        )
        for key, g in sorted(by_version.items(), key=lambda kv: (kv[0][1], kv[0][2]))
    ]
    total = aggregates.Group(totals=totals, latency=overall.get((None, "", ""), Quantiles()))
    return PredictionSummary(
        runs=totals.runs,
        windows=totals.windows,
        latency_ms=latency_stats(total),
        by_model_version=versions,
    )

"""The hourly rollup (app.predictions.rollup): it equals the raw aggregation after runs spread
across hour boundaries, the summary and the time series read from it agree with the exact
figures (counts and means exactly, percentiles within the documented error), the write path
maintains it, and the migration backfills it. On SQLite and on PostgreSQL."""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from alembic.script import ScriptDirectory
from sqlalchemy import Engine, delete, insert, select
from sqlalchemy.orm import Session

from app.core.db import make_engine, make_session_factory, session_scope
from app.core.migrate import alembic_config, upgrade
from app.core.settings import Settings
from app.dashboard.service import time_series
from app.predictions import rollup
from app.predictions.models import (
    PredictionHourly,
    PredictionLatencyDaily,
    PredictionLatencyHourly,
    PredictionRun,
    PredictionWindow,
)
from app.predictions.queries import RunFilter, summarize
from app.registry.models import ModelVersion, RegisteredModel
from tests.app.conftest import _postgres_database
from tests.app.test_predictions import window

# a fixed past day, far from the runs other tests store now
T0 = datetime(2001, 3, 4, 5, 0, tzinfo=UTC)
ERR = rollup.RELATIVE_ERROR


def _synthetic(
    rng: np.random.Generator, n: int, version: Any, name: str, labels: tuple[str, ...]
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """``n`` runs over 54 hours from T0 (05:00 of day 1 to 11:00 of day 3; 1-3 windows each,
    residuals on about half of the windows, a drive-limit flag on some) of ``len(labels)``
    versions."""
    runs, windows = [], []
    for i in range(n):
        run_id = str(uuid.uuid4())
        k = int(rng.integers(1, 4))
        runs.append(
            dict(
                id=run_id,
                created_at=T0 + timedelta(seconds=float(rng.uniform(0, 54 * 3600))),
                endpoint="batch",
                model_version_id=version.id,
                model_name=name,
                model_version=labels[i % len(labels)],
                model_sha256=version.sha256,
                model_kind=version.kind,
                latency_ms=float(rng.lognormal(2.5, 0.8)),
                model_ms=1.0,
                n_windows=k,
                n_steps=10 * k,
            )
        )
        for j in range(k):
            measured = rng.random() < 0.5
            windows.append(
                dict(
                    run_id=run_id,
                    position=j,
                    n_steps=10,
                    dt=0.1,
                    arrays=b"",
                    hoist_rmse=float(rng.gamma(2, 1e4)) if measured else None,
                    hoist_mae=float(rng.gamma(2, 8e3)) if measured else None,
                    hoist_r2=float(rng.uniform(0.5, 1)) if measured and j != 1 else None,
                    crowd_rmse=float(rng.gamma(2, 4e3)) if measured else None,
                    crowd_mae=float(rng.gamma(2, 3e3)) if measured else None,
                    crowd_r2=float(rng.uniform(0.5, 1)) if measured else None,
                    limit_exceeded=bool(rng.random() < 0.1),
                )
            )
    return runs, windows


def _exact(runs: list[dict[str, Any]], windows: list[dict[str, Any]]) -> dict[str, Any]:
    """The figures computed in numpy from the rows themselves."""
    ids = {r["id"] for r in runs}
    ws = [w for w in windows if w["run_id"] in ids]
    lat = np.array([r["latency_ms"] for r in runs])

    def mean(name: str) -> float | None:
        values = [w[name] for w in ws if w[name] is not None]
        return float(np.mean(values)) if values else None

    return {
        "runs": len(runs),
        "windows": sum(r["n_windows"] for r in runs),
        "exceeded": sum(1 for w in ws if w["limit_exceeded"]),
        "latency": np.percentile(lat, [50, 90, 99]) if len(lat) else None,
        "mean": float(lat.mean()) if len(lat) else None,
        "hoist_windows": sum(1 for w in ws if w["hoist_rmse"] is not None),
        **{f"{c}_{m}": mean(f"{c}_{m}") for c in ("hoist", "crowd") for m in ("rmse", "mae", "r2")},
    }


def _store(session: Session, runs: list[dict[str, Any]], windows: list[dict[str, Any]]) -> None:
    """A bulk loader's write: the rows and their share of the rollup, in one transaction."""
    session.execute(insert(PredictionRun), runs)
    session.execute(insert(PredictionWindow), windows)
    rollup.record(session, runs, windows)


def _remove(session: Session, name: str) -> None:
    for table in (PredictionHourly, PredictionLatencyHourly, PredictionLatencyDaily):
        session.execute(delete(table).where(table.model_name == name))
    ids = select(PredictionRun.id).where(PredictionRun.model_name == name)
    session.execute(delete(PredictionWindow).where(PredictionWindow.run_id.in_(ids)))
    session.execute(delete(PredictionRun).where(PredictionRun.model_name == name))


@pytest.fixture
def engine(settings: Settings) -> Iterator[Engine]:
    engine = make_engine(settings.database_url)
    yield engine
    engine.dispose()


def _close(value: float | None, exact: float | None, rel: float = 1e-9) -> bool:
    """Both None, or equal within ``rel``."""
    if exact is None:
        return value is None
    return value is not None and value == pytest.approx(exact, rel=rel)


def _check_summary(got: Any, want: dict[str, Any]) -> None:
    assert got.runs == want["runs"] and got.windows == want["windows"]
    p = [got.latency_ms.p50, got.latency_ms.p90, got.latency_ms.p99]
    for value, exact in zip(p, want["latency"], strict=True):
        assert abs(value - exact) <= ERR * exact + 1e-12
    assert got.latency_ms.mean == pytest.approx(want["mean"], rel=1e-12)


def test_rollup_equals_the_raw_aggregation_across_hour_boundaries(
    engine: Engine, client: Any
) -> None:
    rng = np.random.default_rng(11)
    factory = make_session_factory(engine)
    name = f"rollup-{uuid.uuid4().hex[:8]}"
    with session_scope(factory) as session:
        version = session.scalars(select(ModelVersion)).first()
        assert version is not None
        runs, windows = _synthetic(rng, 1200, version, name, ("a", "b", "c"))
        first = {r["id"] for r in runs[:500]}  # two batches: the second adds to existing rows
        _store(session, runs[:500], [w for w in windows if w["run_id"] in first])
        _store(session, runs[500:], [w for w in windows if w["run_id"] not in first])
    try:
        with factory() as session:
            # 1. the rollup table, row by row, equals the rows grouped by hour and version
            stored = session.scalars(
                select(PredictionHourly).where(PredictionHourly.model_name == name)
            ).all()
            keys = {(rollup.hour_of(r["created_at"]), r["model_version"]) for r in runs}
            assert {(row.hour, row.model_version) for row in stored} == keys
            assert len(keys) > 150  # 54 hours x 3 versions, nearly all with runs
            for row in stored:
                hour = row.hour
                mine = [
                    r
                    for r in runs
                    if rollup.hour_of(r["created_at"]) == hour
                    and r["model_version"] == row.model_version
                ]
                want = _exact(mine, windows)
                assert row.runs == want["runs"] and row.windows == want["windows"]
                assert row.limit_exceeded_windows == want["exceeded"]
                assert row.hoist_windows == want["hoist_windows"]
                assert row.latency_ms_sum == pytest.approx(want["mean"] * want["runs"], rel=1e-12)
                for c in ("hoist", "crowd"):
                    n, n_r2 = getattr(row, f"{c}_windows"), getattr(row, f"{c}_r2_windows")
                    mean_rmse = getattr(row, f"{c}_rmse_sum") / n if n else None
                    mean_r2 = getattr(row, f"{c}_r2_sum") / n_r2 if n_r2 else None
                    assert _close(mean_rmse, want[f"{c}_rmse"], 1e-12)
                    assert _close(mean_r2, want[f"{c}_r2"], 1e-12)
                hist = session.execute(
                    select(PredictionLatencyHourly.bucket, PredictionLatencyHourly.runs).where(
                        PredictionLatencyHourly.model_name == name,
                        PredictionLatencyHourly.model_version == row.model_version,
                        PredictionLatencyHourly.hour == hour,
                    )
                ).all()
                buckets = [rollup.latency_bucket(r["latency_ms"]) for r in mine]
                assert dict(hist) == {b: buckets.count(b) for b in set(buckets)}

            daily = session.execute(
                select(
                    PredictionLatencyDaily.day,
                    PredictionLatencyDaily.model_version,
                    PredictionLatencyDaily.bucket,
                    PredictionLatencyDaily.runs,
                ).where(PredictionLatencyDaily.model_name == name)
            ).all()
            want_daily: dict[tuple[Any, ...], int] = {}
            for r in runs:
                key = (
                    rollup.day_of(r["created_at"]),
                    r["model_version"],
                    rollup.latency_bucket(r["latency_ms"]),
                )
                want_daily[key] = want_daily.get(key, 0) + 1
            assert {tuple(row[:3]): row[3] for row in daily} == want_daily

            # 2. the summary over ranges with partial edge hours and days, inside one hour,
            # whole hours, whole days, open ends; overall and by version
            day2 = T0.replace(hour=0) + timedelta(days=1)
            ranges = [
                (None, None),
                (T0 + timedelta(minutes=17), T0 + timedelta(hours=3, minutes=42)),
                (T0 + timedelta(hours=2, minutes=5), T0 + timedelta(hours=2, minutes=50)),
                (T0 + timedelta(hours=1), T0 + timedelta(hours=4)),  # whole hours only
                (T0 + timedelta(minutes=30), None),
                (T0 + timedelta(minutes=30), T0 + timedelta(hours=50, minutes=10)),  # a full day
                (day2, day2 + timedelta(days=1)),  # exactly one day
                (None, day2 + timedelta(hours=7, minutes=1)),
            ]
            for lo, hi in ranges:
                f = RunFilter(created_after=lo, created_before=hi, model_name=name)
                inside = [
                    r
                    for r in runs
                    if (lo is None or r["created_at"] >= lo)
                    and (hi is None or r["created_at"] < hi)
                ]
                got = summarize(session=session, filters=f)
                want = _exact(inside, windows)
                _check_summary(got, want)
                for v in got.by_model_version:
                    mine = [r for r in inside if r["model_version"] == v.model_version]
                    w = _exact(mine, windows)
                    assert (v.runs, v.windows, v.limit_exceeded_windows) == (
                        w["runs"],
                        w["windows"],
                        w["exceeded"],
                    )
                    for c in ("hoist", "crowd"):
                        res = v.residuals[f"{c}_force"]
                        assert _close(res.rmse_mean, w[f"{c}_rmse"], 1e-9)
                        assert _close(res.mae_mean, w[f"{c}_mae"], 1e-9)
                        assert _close(res.r2_mean, w[f"{c}_r2"], 1e-9)
                    _check_summary(v, w)

            # 3. the hourly series: p50/p99 per hour and version within the error bound
            lo, hi = T0 + timedelta(minutes=20), T0 + timedelta(hours=5, minutes=10)
            f = RunFilter(created_after=lo, created_before=hi, model_name=name)
            series = time_series(session=session, filters=f, bucket="hour")
            assert len(series) == len(
                {(rollup.hour_of(r["created_at"]), r["model_version"]) for r in runs
                 if lo <= r["created_at"] < hi}
            )  # fmt: skip
            for point in series:
                mine = [
                    r
                    for r in runs
                    if lo <= r["created_at"] < hi
                    and rollup.hour_of(r["created_at"]) == point.bucket
                    and point.model == f"{name}:{r['model_version']}"
                ]
                lat = np.array([r["latency_ms"] for r in mine])
                p50, p99 = np.percentile(lat, [50, 99])
                assert point.runs == len(mine)
                assert abs(point.latency_p50_ms - p50) <= ERR * p50
                assert abs(point.latency_p99_ms - p99) <= ERR * p99
                assert point.latency_mean_ms == pytest.approx(lat.mean(), rel=1e-12)
            # 4. the daily series (full days from the daily histogram, edges hourly and raw)
            lo, hi = T0 + timedelta(minutes=50), T0 + timedelta(hours=52, minutes=5)
            f = RunFilter(created_after=lo, created_before=hi, model_name=name)
            days = time_series(session=session, filters=f, bucket="day")
            assert sum(p.runs for p in days) == sum(1 for r in runs if lo <= r["created_at"] < hi)
            assert {p.bucket for p in days} == {
                T0.replace(hour=0) + timedelta(days=i) for i in range(3)
            }
            for point in days:
                lat = np.array([
                    r["latency_ms"] for r in runs
                    if lo <= r["created_at"] < hi and rollup.day_of(r["created_at"]) == point.bucket
                    and point.model == f"{name}:{r['model_version']}"
                ])  # fmt: skip
                p50, p99 = np.percentile(lat, [50, 99])
                assert point.runs == len(lat)
                assert abs(point.latency_p50_ms - p50) <= ERR * p50
                assert abs(point.latency_p99_ms - p99) <= ERR * p99

            # 5. a shovel filter reads the raw rows only, with the same histogram percentiles
            tagged = summarize(session=session, filters=RunFilter(model_name=name, shovel_id="x"))
            assert tagged.runs == 0 and tagged.latency_ms.p50 is None

        # 6. deleting runs with their share subtracted (sign=-1) keeps the rollup in step
        gone, kept = runs[::3], [r for i, r in enumerate(runs) if i % 3]
        ids = {r["id"] for r in gone}
        with session_scope(factory) as session:
            rollup.record(session, gone, [w for w in windows if w["run_id"] in ids], sign=-1)
            session.execute(delete(PredictionWindow).where(PredictionWindow.run_id.in_(ids)))
            session.execute(delete(PredictionRun).where(PredictionRun.id.in_(ids)))
        with factory() as session:
            lo, hi = T0 + timedelta(minutes=40), T0 + timedelta(hours=30, minutes=15)
            f = RunFilter(created_after=lo, created_before=hi, model_name=name)
            inside = [r for r in kept if lo <= r["created_at"] < hi]
            _check_summary(summarize(session=session, filters=f), _exact(inside, windows))
            everything = summarize(session=session, filters=RunFilter(model_name=name))
            _check_summary(everything, _exact(kept, windows))
    finally:
        with session_scope(factory) as session:
            _remove(session, name)


def test_the_prediction_write_path_maintains_the_rollup(
    client: Any, engine: Engine, predict_headers: dict[str, str]
) -> None:
    body = window(30, shovel_id="rollup-write")
    for _ in range(3):
        assert client.post("/v1/predictions", json=body, headers=predict_headers).status_code == 200
    batch = {"windows": [window(20, seed=2), window(25, seed=3)]}
    assert (
        client.post("/v1/predictions:batch", json=batch, headers=predict_headers).status_code == 200
    )
    with make_session_factory(engine)() as session:
        runs = session.scalars(select(PredictionRun)).all()
        rolled = session.scalars(select(PredictionHourly)).all()
        by_key: dict[tuple[Any, str, str], list[PredictionRun]] = {}
        for r in runs:
            key = (rollup.hour_of(r.created_at), r.model_name, r.model_version)
            by_key.setdefault(key, []).append(r)
        stored = {(h.hour, h.model_name, h.model_version): h for h in rolled if h.runs}
        assert set(stored) == set(by_key)
        for key, mine in by_key.items():
            assert stored[key].runs == len(mine)
            assert stored[key].windows == sum(r.n_windows for r in mine)
            assert stored[key].latency_ms_sum == pytest.approx(
                sum(r.latency_ms for r in mine), rel=1e-12
            )


def _down_revision() -> str:
    script = ScriptDirectory.from_config(alembic_config()).get_revision("0008")
    assert script is not None and isinstance(script.down_revision, str)
    return script.down_revision


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def empty_engine(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Engine]:
    if request.param == "sqlite":
        engine = make_engine(f"sqlite:///{tmp_path / 'm.db'}")
        yield engine
        engine.dispose()
        return
    for url in _postgres_database():
        engine = make_engine(url)
        yield engine
        engine.dispose()


def _histograms(session: Session) -> tuple[list[Any], list[Any]]:
    """Every row of the hourly and of the daily latency histogram, sorted."""
    out = []
    for t, time in (
        (PredictionLatencyHourly, PredictionLatencyHourly.hour),
        (PredictionLatencyDaily, PredictionLatencyDaily.day),
    ):
        rows = session.execute(select(time, t.model_version, t.bucket, t.runs)).all()
        out.append(sorted(tuple(r) for r in rows))
    return out[0], out[1]


def test_the_migration_backfills_the_rollup_from_stored_runs(empty_engine: Engine) -> None:
    upgrade(empty_engine, _down_revision())
    factory = make_session_factory(empty_engine)
    rng = np.random.default_rng(5)
    with session_scope(factory) as session:
        model = RegisteredModel(name="m", created_at=T0)
        session.add(model)
        session.flush()
        version = ModelVersion(
            model_id=model.id,
            version="1",
            kind="hpinn",
            sha256="0" * 64,
            manifest={},
            storage_path="x",
            size_bytes=1,
            source="upload",
            created_at=T0,
        )
        session.add(version)
        session.flush()
        runs, windows = _synthetic(rng, 300, version, "m", ("1", "2"))
        session.execute(insert(PredictionRun), runs)
        session.execute(insert(PredictionWindow), windows)
    upgrade(empty_engine)
    with factory() as session:
        backfilled = {
            (h.hour, h.model_version): h for h in session.scalars(select(PredictionHourly)).all()
        }
        hist = _histograms(session)
    # the rows the write path would have produced for the same runs
    expected_engine = make_engine("sqlite://")
    try:
        upgrade(expected_engine, _down_revision())
        upgrade(expected_engine)
        with session_scope(make_session_factory(expected_engine)) as session:
            rollup.record(session, runs, windows)
        with make_session_factory(expected_engine)() as session:
            expected = {
                (h.hour, h.model_version): h
                for h in session.scalars(select(PredictionHourly)).all()
            }
            expected_hist = _histograms(session)
    finally:
        expected_engine.dispose()
    assert set(backfilled) == set(expected) and len(expected) > 80
    for key, want in expected.items():
        got = backfilled[key]
        for column in PredictionHourly.__table__.columns.keys():  # noqa: SIM118
            value, target = getattr(got, column), getattr(want, column)
            if isinstance(target, float):
                assert value == pytest.approx(target, rel=1e-12, abs=1e-9), column
            else:
                assert value == target, column
    assert hist == expected_hist and len(hist[1]) > 0

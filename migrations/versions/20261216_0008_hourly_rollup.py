"""hourly_rollup: the hourly rollup of prediction runs, its latency histograms, backfilled

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-16 20:10:00

The tables ``app.predictions.rollup`` maintains with every stored run (the hourly sums, the
hourly and the daily latency histogram); the backfill fills
them from the runs already stored, with the same bucket rule (16 log-spaced latency buckets
per factor 2: ``k = min(floor(16 log2 max(ms, 2^-10)) + 160, 543)``) and the same sums, in
SQL (one ``INSERT ... SELECT ... GROUP BY`` per table).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = '0008'
down_revision: str | None = '0007'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_KEY = ('hour', 'model_name', 'model_version')


def _key_columns() -> list[sa.Column[object]]:
    return [
        sa.Column('hour', sa.DateTime(timezone=True), nullable=False),
        sa.Column('model_name', sa.String(length=100), nullable=False),
        sa.Column('model_version', sa.String(length=100), nullable=False),
    ]


def _sqlite_log2(bind: sa.engine.Connection) -> None:
    """SQLite builds without the math functions lack ``log2``: supply Python's."""
    try:
        bind.exec_driver_sql('SELECT log2(2.0)')
    except sa.exc.OperationalError:
        bind.connection.driver_connection.create_function(  # type: ignore[union-attr]
            'log2', 1, lambda x: None if x is None or x <= 0 else math.log2(x), deterministic=True
        )


def upgrade() -> None:
    op.create_table(
        'prediction_hourly',
        *_key_columns(),
        *(sa.Column(c, sa.Integer(), nullable=False) for c in ('runs', 'windows')),
        sa.Column('latency_ms_sum', sa.Float(), nullable=False),
        sa.Column('limit_exceeded_windows', sa.Integer(), nullable=False),
        *(
            column
            for channel in ('hoist', 'crowd')
            for column in (
                sa.Column(f'{channel}_windows', sa.Integer(), nullable=False),
                sa.Column(f'{channel}_rmse_sum', sa.Float(), nullable=False),
                sa.Column(f'{channel}_mae_sum', sa.Float(), nullable=False),
                sa.Column(f'{channel}_r2_windows', sa.Integer(), nullable=False),
                sa.Column(f'{channel}_r2_sum', sa.Float(), nullable=False),
            )
        ),
        sa.PrimaryKeyConstraint(*_KEY, name=op.f('pk_prediction_hourly')),
    )
    op.create_table(
        'prediction_latency_hourly',
        *_key_columns(),
        sa.Column('bucket', sa.Integer(), autoincrement=False, nullable=False),
        sa.Column('runs', sa.Integer(), nullable=False),
        sa.PrimaryKeyConstraint(*_KEY, 'bucket', name=op.f('pk_prediction_latency_hourly')),
    )
    op.create_table(
        'prediction_latency_daily',
        sa.Column('day', sa.DateTime(timezone=True), nullable=False),
        *_key_columns()[1:],
        sa.Column('bucket', sa.Integer(), autoincrement=False, nullable=False),
        sa.Column('runs', sa.Integer(), nullable=False),
        sa.PrimaryKeyConstraint(
            'day', 'model_name', 'model_version', 'bucket', name=op.f('pk_prediction_latency_daily')
        ),
    )
    _backfill()


def _backfill() -> None:
    bind = op.get_bind()
    if bind.dialect.name == 'postgresql':
        hour = "date_trunc('hour', {t}.created_at AT TIME ZONE 'UTC') AT TIME ZONE 'UTC'"
        day = "date_trunc('day', {t}.created_at AT TIME ZONE 'UTC') AT TIME ZONE 'UTC'"
        bucket = (
            'least(CAST(floor(16 * ln(greatest(latency_ms, 0.0009765625)) / '
            '0.6931471805599453) AS INTEGER) + 160, 543)'
        )
    else:  # SQLite keeps UTC text 'YYYY-MM-DD HH:MM:SS.ffffff'
        _sqlite_log2(bind)
        hour = "substr({t}.created_at, 1, 13) || ':00:00.000000'"
        day = "substr({t}.created_at, 1, 10) || ' 00:00:00.000000'"
        bucket = 'min(CAST(16 * log2(max(latency_ms, 0.0009765625)) + 160 AS INTEGER), 543)'
    channel_sums = ', '.join(
        f'count(w.{c}_rmse) AS {c}_windows, coalesce(sum(w.{c}_rmse), 0) AS {c}_rmse_sum, '
        f'coalesce(sum(w.{c}_mae), 0) AS {c}_mae_sum, count(w.{c}_r2) AS {c}_r2_windows, '
        f'coalesce(sum(w.{c}_r2), 0) AS {c}_r2_sum'
        for c in ('hoist', 'crowd')
    )
    sums = ('windows', 'rmse_sum', 'mae_sum', 'r2_windows', 'r2_sum')
    channels = [f'{c}_{s}' for c in ('hoist', 'crowd') for s in sums]
    keys = 'hour, model_name, model_version'
    op.execute(
        f"""
        INSERT INTO prediction_hourly ({keys}, runs, windows, latency_ms_sum,
            limit_exceeded_windows, {', '.join(channels)})
        SELECT r.hour, r.model_name, r.model_version, r.runs, r.windows, r.latency_ms_sum,
            coalesce(w.limit_exceeded_windows, 0),
            {', '.join(f'coalesce(w.{c}, 0)' for c in channels)}
        FROM (
            SELECT {hour.format(t='p')} AS hour, p.model_name, p.model_version, count(*) AS runs,
                coalesce(sum(p.n_windows), 0) AS windows, sum(p.latency_ms) AS latency_ms_sum
            FROM prediction_runs p GROUP BY 1, 2, 3
        ) r LEFT JOIN (
            SELECT {hour.format(t='p')} AS hour, p.model_name, p.model_version,
                sum(CASE WHEN w.limit_exceeded THEN 1 ELSE 0 END) AS limit_exceeded_windows,
                {channel_sums}
            FROM prediction_windows w JOIN prediction_runs p ON p.id = w.run_id
            GROUP BY 1, 2, 3
        ) w ON w.hour = r.hour AND w.model_name = r.model_name
            AND w.model_version = r.model_version
        """
    )
    op.execute(
        f"""
        INSERT INTO prediction_latency_hourly ({keys}, bucket, runs)
        SELECT hour, model_name, model_version, bucket, count(*)
        FROM (
            SELECT {hour.format(t='p')} AS hour, p.model_name, p.model_version,
                {bucket} AS bucket
            FROM prediction_runs p
        ) b GROUP BY 1, 2, 3, 4
        """
    )


    op.execute(
        f"""
        INSERT INTO prediction_latency_daily (day, model_name, model_version, bucket, runs)
        SELECT day, model_name, model_version, bucket, count(*)
        FROM (
            SELECT {day.format(t='p')} AS day, p.model_name, p.model_version,
                {bucket} AS bucket
            FROM prediction_runs p
        ) b GROUP BY 1, 2, 3, 4
        """
    )


def downgrade() -> None:
    op.drop_table('prediction_latency_daily')
    op.drop_table('prediction_latency_hourly')
    op.drop_table('prediction_hourly')

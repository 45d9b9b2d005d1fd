"""dashboard_indexes: covering indexes of the dashboard's SQL aggregations

Revision ID: 0004
Revises: 0002
Create Date: 2026-12-16 16:15:00
"""

from __future__ import annotations

from collections.abc import Sequence

from alembic import op

revision: str = '0004'
down_revision: str | None = '0002'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_index(
        'ix_prediction_runs_version_latency',
        'prediction_runs',
        ['model_name', 'model_version', 'latency_ms', 'created_at', 'n_windows', 'id'],
    )
    op.create_index(
        'ix_prediction_runs_created_version',
        'prediction_runs',
        ['created_at', 'model_name', 'model_version', 'latency_ms', 'n_windows', 'id'],
    )
    op.create_index('ix_prediction_runs_latency', 'prediction_runs', ['latency_ms', 'created_at'])
    op.create_index(
        'ix_prediction_windows_run_metrics',
        'prediction_windows',
        [
            'run_id',
            'hoist_rmse',
            'hoist_mae',
            'hoist_r2',
            'crowd_rmse',
            'crowd_mae',
            'crowd_r2',
            'limit_exceeded',
        ],
    )


def downgrade() -> None:
    op.drop_index('ix_prediction_windows_run_metrics', table_name='prediction_windows')
    op.drop_index('ix_prediction_runs_latency', table_name='prediction_runs')
    op.drop_index('ix_prediction_runs_created_version', table_name='prediction_runs')
    op.drop_index('ix_prediction_runs_version_latency', table_name='prediction_runs')

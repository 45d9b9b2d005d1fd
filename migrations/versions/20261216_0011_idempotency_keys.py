"""idempotency keys: a retried prediction request is answered with the run its first try stored

Revision ID: 0011
Revises: 0010
Create Date: 2026-12-16 21:00:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = '0011'
down_revision: str | None = '0010'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table('prediction_runs', schema=None) as batch_op:
        batch_op.add_column(sa.Column('idempotency_key', sa.String(length=220), nullable=True))
        batch_op.add_column(sa.Column('request_sha256', sa.String(length=64), nullable=True))
        batch_op.create_index(
            'ux_prediction_runs_idempotency_key', ['idempotency_key'], unique=True
        )


def downgrade() -> None:
    with op.batch_alter_table('prediction_runs', schema=None) as batch_op:
        batch_op.drop_index('ux_prediction_runs_idempotency_key')
        batch_op.drop_column('request_sha256')
        batch_op.drop_column('idempotency_key')

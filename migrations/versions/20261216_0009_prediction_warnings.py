"""prediction warnings: the guards' messages stored with each run and window

Revision ID: 0009
Revises: 0008
Create Date: 2026-12-16 20:45:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = '0009'
down_revision: str | None = '0008'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table('prediction_runs', schema=None) as batch_op:
        batch_op.add_column(sa.Column('warnings', sa.JSON(), nullable=True))
    with op.batch_alter_table('prediction_windows', schema=None) as batch_op:
        batch_op.add_column(sa.Column('warnings', sa.JSON(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table('prediction_windows', schema=None) as batch_op:
        batch_op.drop_column('warnings')
    with op.batch_alter_table('prediction_runs', schema=None) as batch_op:
        batch_op.drop_column('warnings')

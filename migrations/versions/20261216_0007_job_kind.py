"""job kind: optimize jobs next to training jobs (kind, nullable dataset_id, result)

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-16 20:00:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = '0007'
down_revision: str | None = '0006'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table('training_jobs', schema=None) as batch_op:
        batch_op.add_column(
            sa.Column('kind', sa.String(length=16), server_default='train', nullable=False)
        )
        batch_op.add_column(sa.Column('result', sa.JSON(), nullable=True))
        batch_op.alter_column('dataset_id', existing_type=sa.String(length=36), nullable=True)
        batch_op.create_check_constraint('kind', "kind IN ('train', 'optimize')")


def downgrade() -> None:
    op.execute("DELETE FROM training_jobs WHERE kind <> 'train'")
    with op.batch_alter_table('training_jobs', schema=None) as batch_op:
        batch_op.drop_constraint('kind', type_='check')
        batch_op.alter_column('dataset_id', existing_type=sa.String(length=36), nullable=False)
        batch_op.drop_column('result')
        batch_op.drop_column('kind')

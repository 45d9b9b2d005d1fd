"""trajectories

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-16 16:00:00.000000
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = '0005'
down_revision: str | None = '0004'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table('trajectory_calls',
    sa.Column('id', sa.String(length=36), nullable=False),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.Column('endpoint', sa.String(length=8), nullable=False),
    sa.Column('model_version_id', sa.Integer(), nullable=False),
    sa.Column('model_name', sa.String(length=100), nullable=False),
    sa.Column('model_version', sa.String(length=100), nullable=False),
    sa.Column('model_sha256', sa.String(length=64), nullable=False),
    sa.Column('model_kind', sa.String(length=32), nullable=False),
    sa.Column('api_key_id', sa.Integer(), nullable=True),
    sa.Column('objective', sa.String(length=32), nullable=False),
    sa.Column('n_candidates', sa.Integer(), nullable=False),
    sa.Column('n_feasible', sa.Integer(), nullable=False),
    sa.Column('best_id', sa.String(length=100), nullable=True),
    sa.Column('latency_ms', sa.Float(), nullable=False),
    sa.Column('ranking', sa.JSON(), nullable=False),
    sa.Column('candidate_ids', sa.JSON(), nullable=False),
    sa.Column('violations', sa.JSON(), nullable=False),
    sa.Column('scalars', sa.LargeBinary(), nullable=False),
    sa.Column('trace', sa.JSON(), nullable=True),
    sa.Column('series', sa.LargeBinary(), nullable=True),
    sa.ForeignKeyConstraint(['api_key_id'], ['api_keys.id'], name=op.f('fk_trajectory_calls_api_key_id_api_keys'), ondelete='SET NULL'),
    sa.ForeignKeyConstraint(['model_version_id'], ['model_versions.id'], name=op.f('fk_trajectory_calls_model_version_id_model_versions'), ondelete='RESTRICT'),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_trajectory_calls'))
    )
    with op.batch_alter_table('trajectory_calls', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_trajectory_calls_api_key_id'), ['api_key_id'], unique=False)
        batch_op.create_index(batch_op.f('ix_trajectory_calls_created_at'), ['created_at'], unique=False)
        batch_op.create_index(batch_op.f('ix_trajectory_calls_model_version_id'), ['model_version_id'], unique=False)


def downgrade() -> None:
    with op.batch_alter_table('trajectory_calls', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_trajectory_calls_model_version_id'))
        batch_op.drop_index(batch_op.f('ix_trajectory_calls_created_at'))
        batch_op.drop_index(batch_op.f('ix_trajectory_calls_api_key_id'))

    op.drop_table('trajectory_calls')

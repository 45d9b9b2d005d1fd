"""artifacts: the database artifact store (HPINN_ARTIFACTS_URL=db)

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-16 16:40:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = '0006'
down_revision: str | None = '0005'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table('artifact_blobs',
    sa.Column('sha256', sa.String(length=64), nullable=False),
    sa.Column('size', sa.BigInteger(), nullable=False),
    sa.Column('n_chunks', sa.Integer(), nullable=False),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.PrimaryKeyConstraint('sha256', name=op.f('pk_artifact_blobs'))
    )
    op.create_table('artifact_chunks',
    sa.Column('sha256', sa.String(length=64), nullable=False),
    sa.Column('seq', sa.Integer(), nullable=False),
    sa.Column('data', sa.LargeBinary(), nullable=False),
    sa.ForeignKeyConstraint(['sha256'], ['artifact_blobs.sha256'], name=op.f('fk_artifact_chunks_sha256_artifact_blobs'), ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('sha256', 'seq', name=op.f('pk_artifact_chunks'))
    )
    op.create_table('artifact_refs',
    sa.Column('path', sa.String(length=1024), nullable=False),
    sa.Column('tree_sha256', sa.String(length=64), nullable=False),
    sa.Column('updated_at', sa.DateTime(timezone=True), nullable=False),
    sa.ForeignKeyConstraint(['tree_sha256'], ['artifact_blobs.sha256'], name=op.f('fk_artifact_refs_tree_sha256_artifact_blobs'), ondelete='RESTRICT'),
    sa.PrimaryKeyConstraint('path', name=op.f('pk_artifact_refs'))
    )


def downgrade() -> None:
    op.drop_table('artifact_refs')
    op.drop_table('artifact_chunks')
    op.drop_table('artifact_blobs')

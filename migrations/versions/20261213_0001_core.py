"""Core schema: API keys, model registry (models, versions, aliases, alias events), prediction runs.

Revision ID: 0001
Revises:
Create Date: 2026-12-13
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = '0001'
down_revision: str | None = None
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table('api_keys',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('name', sa.String(length=200), nullable=False),
    sa.Column('scope', sa.String(length=16), nullable=False),
    sa.Column('prefix', sa.String(length=16), nullable=False),
    sa.Column('key_hash', sa.String(length=64), nullable=False),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.Column('revoked_at', sa.DateTime(timezone=True), nullable=True),
    sa.CheckConstraint("scope IN ('predict', 'admin')", name=op.f('ck_api_keys_scope')),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_api_keys')),
    sa.UniqueConstraint('prefix', name=op.f('uq_api_keys_prefix'))
    )
    op.create_table('models',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('name', sa.String(length=100), nullable=False),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_models')),
    sa.UniqueConstraint('name', name=op.f('uq_models_name'))
    )
    op.create_table('model_versions',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('model_id', sa.Integer(), nullable=False),
    sa.Column('version', sa.String(length=100), nullable=False),
    sa.Column('kind', sa.String(length=32), nullable=False),
    sa.Column('sha256', sa.String(length=64), nullable=False),
    sa.Column('manifest', sa.JSON(), nullable=False),
    sa.Column('storage_path', sa.String(length=500), nullable=False),
    sa.Column('size_bytes', sa.BigInteger(), nullable=False),
    sa.Column('source', sa.String(length=200), nullable=False),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.ForeignKeyConstraint(['model_id'], ['models.id'], name=op.f('fk_model_versions_model_id_models'), ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_model_versions')),
    sa.UniqueConstraint('model_id', 'version', name=op.f('uq_model_versions_model_id_version'))
    )
    with op.batch_alter_table('model_versions', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_model_versions_model_id'), ['model_id'], unique=False)
        batch_op.create_index(batch_op.f('ix_model_versions_sha256'), ['sha256'], unique=False)

    op.create_table('model_alias_events',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('model_id', sa.Integer(), nullable=False),
    sa.Column('alias', sa.String(length=64), nullable=False),
    sa.Column('from_version_id', sa.Integer(), nullable=True),
    sa.Column('to_version_id', sa.Integer(), nullable=False),
    sa.Column('key_id', sa.Integer(), nullable=True),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.ForeignKeyConstraint(['from_version_id'], ['model_versions.id'], name=op.f('fk_model_alias_events_from_version_id_model_versions')),
    sa.ForeignKeyConstraint(['key_id'], ['api_keys.id'], name=op.f('fk_model_alias_events_key_id_api_keys'), ondelete='SET NULL'),
    sa.ForeignKeyConstraint(['model_id'], ['models.id'], name=op.f('fk_model_alias_events_model_id_models'), ondelete='CASCADE'),
    sa.ForeignKeyConstraint(['to_version_id'], ['model_versions.id'], name=op.f('fk_model_alias_events_to_version_id_model_versions')),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_model_alias_events'))
    )
    with op.batch_alter_table('model_alias_events', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_model_alias_events_model_id'), ['model_id'], unique=False)

    op.create_table('model_aliases',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('model_id', sa.Integer(), nullable=False),
    sa.Column('alias', sa.String(length=64), nullable=False),
    sa.Column('version_id', sa.Integer(), nullable=False),
    sa.Column('updated_at', sa.DateTime(timezone=True), nullable=False),
    sa.ForeignKeyConstraint(['model_id'], ['models.id'], name=op.f('fk_model_aliases_model_id_models'), ondelete='CASCADE'),
    sa.ForeignKeyConstraint(['version_id'], ['model_versions.id'], name=op.f('fk_model_aliases_version_id_model_versions')),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_model_aliases')),
    sa.UniqueConstraint('model_id', 'alias', name=op.f('uq_model_aliases_model_id_alias'))
    )
    with op.batch_alter_table('model_aliases', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_model_aliases_model_id'), ['model_id'], unique=False)
        batch_op.create_index(batch_op.f('ix_model_aliases_version_id'), ['version_id'], unique=False)

    op.create_table('prediction_runs',
    sa.Column('id', sa.String(length=36), nullable=False),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.Column('endpoint', sa.String(length=8), nullable=False),
    sa.Column('model_version_id', sa.Integer(), nullable=False),
    sa.Column('model_name', sa.String(length=100), nullable=False),
    sa.Column('model_version', sa.String(length=100), nullable=False),
    sa.Column('model_sha256', sa.String(length=64), nullable=False),
    sa.Column('model_kind', sa.String(length=32), nullable=False),
    sa.Column('api_key_id', sa.Integer(), nullable=True),
    sa.Column('latency_ms', sa.Float(), nullable=False),
    sa.Column('model_ms', sa.Float(), nullable=False),
    sa.Column('n_windows', sa.Integer(), nullable=False),
    sa.Column('n_steps', sa.Integer(), nullable=False),
    sa.Column('material', sa.JSON(), nullable=True),
    sa.Column('limit_exceeded', sa.Boolean(), nullable=True),
    sa.ForeignKeyConstraint(['api_key_id'], ['api_keys.id'], name=op.f('fk_prediction_runs_api_key_id_api_keys'), ondelete='SET NULL'),
    sa.ForeignKeyConstraint(['model_version_id'], ['model_versions.id'], name=op.f('fk_prediction_runs_model_version_id_model_versions'), ondelete='RESTRICT'),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_prediction_runs'))
    )
    with op.batch_alter_table('prediction_runs', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_prediction_runs_api_key_id'), ['api_key_id'], unique=False)
        batch_op.create_index(batch_op.f('ix_prediction_runs_created_at'), ['created_at'], unique=False)
        batch_op.create_index(batch_op.f('ix_prediction_runs_model_version_id'), ['model_version_id'], unique=False)

    op.create_table('prediction_windows',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('run_id', sa.String(length=36), nullable=False),
    sa.Column('position', sa.Integer(), nullable=False),
    sa.Column('shovel_id', sa.String(length=100), nullable=True),
    sa.Column('cycle_id', sa.String(length=100), nullable=True),
    sa.Column('start_index', sa.Integer(), nullable=True),
    sa.Column('n_steps', sa.Integer(), nullable=False),
    sa.Column('dt', sa.Float(), nullable=False),
    sa.Column('arrays', sa.LargeBinary(), nullable=False),
    sa.Column('hoist_rmse', sa.Float(), nullable=True),
    sa.Column('hoist_mae', sa.Float(), nullable=True),
    sa.Column('hoist_r2', sa.Float(), nullable=True),
    sa.Column('crowd_rmse', sa.Float(), nullable=True),
    sa.Column('crowd_mae', sa.Float(), nullable=True),
    sa.Column('crowd_r2', sa.Float(), nullable=True),
    sa.Column('limits', sa.JSON(), nullable=True),
    sa.Column('limit_exceeded', sa.Boolean(), nullable=True),
    sa.ForeignKeyConstraint(['run_id'], ['prediction_runs.id'], name=op.f('fk_prediction_windows_run_id_prediction_runs'), ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_prediction_windows'))
    )
    with op.batch_alter_table('prediction_windows', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_prediction_windows_cycle_id'), ['cycle_id'], unique=False)
        batch_op.create_index(batch_op.f('ix_prediction_windows_run_id'), ['run_id'], unique=False)
        batch_op.create_index(batch_op.f('ix_prediction_windows_shovel_id'), ['shovel_id'], unique=False)



def downgrade() -> None:
    with op.batch_alter_table('prediction_windows', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_prediction_windows_shovel_id'))
        batch_op.drop_index(batch_op.f('ix_prediction_windows_run_id'))
        batch_op.drop_index(batch_op.f('ix_prediction_windows_cycle_id'))

    op.drop_table('prediction_windows')
    with op.batch_alter_table('prediction_runs', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_prediction_runs_model_version_id'))
        batch_op.drop_index(batch_op.f('ix_prediction_runs_created_at'))
        batch_op.drop_index(batch_op.f('ix_prediction_runs_api_key_id'))

    op.drop_table('prediction_runs')
    with op.batch_alter_table('model_aliases', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_model_aliases_version_id'))
        batch_op.drop_index(batch_op.f('ix_model_aliases_model_id'))

    op.drop_table('model_aliases')
    with op.batch_alter_table('model_alias_events', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_model_alias_events_model_id'))

    op.drop_table('model_alias_events')
    with op.batch_alter_table('model_versions', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_model_versions_sha256'))
        batch_op.drop_index(batch_op.f('ix_model_versions_model_id'))

    op.drop_table('model_versions')
    op.drop_table('models')
    op.drop_table('api_keys')

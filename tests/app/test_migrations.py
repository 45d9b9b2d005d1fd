"""Alembic: the schema comes only from migrations. Upgrade head on an empty database, then
autogenerate's compare_metadata finds no difference to the ORM models; downgrade to base
empties it again. On SQLite and on PostgreSQL (a fresh database per run)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import Engine, inspect, text

import app.core.orm as orm
from app.core.db import make_engine
from app.core.migrate import (
    ENGINE_TABLE_PREFIX,
    current_revision,
    downgrade,
    head_revision,
    include_name,
    upgrade,
)
from tests.app.conftest import _postgres_database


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


def test_upgrade_head_matches_the_models_then_downgrade_empties(empty_engine: Engine) -> None:
    assert current_revision(empty_engine) is None
    upgrade(empty_engine)
    assert current_revision(empty_engine) == head_revision()
    with empty_engine.connect() as conn:
        opts = {"compare_type": True, "include_name": include_name}
        context = MigrationContext.configure(conn, opts=opts)
        diff = compare_metadata(context, orm.metadata)
    assert diff == []
    tables = set(inspect(empty_engine).get_table_names())
    assert set(orm.metadata.tables) <= tables
    engine_tables = {t for t in tables if t.startswith(ENGINE_TABLE_PREFIX)}
    if empty_engine.dialect.name == "postgresql":  # procrastinate's schema, from its package
        assert {"procrastinate_jobs", "procrastinate_workers"} <= engine_tables
    else:
        assert engine_tables == set()
    downgrade(empty_engine, "base")
    assert current_revision(empty_engine) is None
    assert set(inspect(empty_engine).get_table_names()) <= {"alembic_version"}
    if empty_engine.dialect.name == "postgresql":  # its types and functions went too
        with empty_engine.connect() as conn:
            left = conn.execute(
                text(
                    "SELECT count(*) FROM pg_type WHERE typname LIKE 'procrastinate%' "
                    "UNION ALL SELECT count(*) FROM pg_proc WHERE proname LIKE 'procrastinate%'"
                )
            ).scalars()
            assert list(left) == [0, 0]


def test_revision_0001_is_the_root(empty_engine: Engine) -> None:
    upgrade(empty_engine, "0001")
    assert current_revision(empty_engine) == "0001"
    names = set(inspect(empty_engine).get_table_names())
    assert {
        "api_keys",
        "models",
        "model_versions",
        "model_aliases",
        "prediction_runs",
        "prediction_windows",
    } <= names

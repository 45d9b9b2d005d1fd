"""Apply Alembic migrations programmatically (start-up, ``hpinn db``, tests).

The schema comes only from the revisions in ``migrations/versions`` (never ``create_all``).
The scripts live beside the ``app`` package in the source tree / image (``migrations/``);
``HPINN_MIGRATIONS_DIR`` may point elsewhere.
"""

from __future__ import annotations

import os
from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Engine

__all__ = ["alembic_config", "current_revision", "downgrade", "head_revision", "upgrade"]


def _script_location() -> Path:
    override = os.environ.get("HPINN_MIGRATIONS_DIR")
    location = Path(override) if override else Path(__file__).resolve().parents[2] / "migrations"
    if not (location / "env.py").is_file():
        raise FileNotFoundError(
            f"Alembic scripts not found at {location} (no env.py); set HPINN_MIGRATIONS_DIR to "
            "the project's migrations/ directory"
        )
    return location


def alembic_config() -> Config:
    """An Alembic config for the project's scripts (the caller hands over a connection)."""
    location = _script_location()
    cfg = Config()
    cfg.set_main_option("script_location", str(location))
    return cfg


def upgrade(engine: Engine, revision: str = "head") -> None:
    """Migrate the database of ``engine`` up to ``revision`` (default: the newest)."""
    cfg = alembic_config()
    with engine.begin() as connection:
        cfg.attributes["connection"] = connection
        command.upgrade(cfg, revision)


def downgrade(engine: Engine, revision: str) -> None:
    """Migrate the database of ``engine`` down to ``revision`` (``base`` removes everything)."""
    cfg = alembic_config()
    with engine.begin() as connection:
        cfg.attributes["connection"] = connection
        command.downgrade(cfg, revision)


def current_revision(engine: Engine) -> str | None:
    """The revision the database is at, or None for an empty (unmigrated) database."""
    with engine.connect() as connection:
        return MigrationContext.configure(connection).get_current_revision()


def head_revision() -> str | None:
    """The newest revision of the scripts."""
    return ScriptDirectory.from_config(alembic_config()).get_current_head()


ENGINE_TABLE_PREFIX = "procrastinate_"
"""Tables of the task engine (migration 0010 applies procrastinate's own schema):
not described by the ORM, so autogenerate and the model comparison leave them out."""


def include_name(name: str | None, type_: str, parent_names: object) -> bool:
    """Alembic's ``include_name`` hook: everything but the task engine's tables."""
    return not (type_ == "table" and name is not None and name.startswith(ENGINE_TABLE_PREFIX))

"""Alembic environment of the hpinn service.

The URL comes from, in order: a connection handed over by the caller
(``config.attributes["connection"]``, used by ``app.core.migrate``), ``-x url=...`` on the alembic
command line, then the service settings (``HPINN_DATABASE_URL``, default SQLite under
``HPINN_DATA_DIR``). On PostgreSQL the migration holds an advisory lock, so an API and a worker
starting together never migrate concurrently. SQLite uses batch mode for ALTERs.
"""

from __future__ import annotations

from typing import Any

from alembic import context
from sqlalchemy import Connection, text

from app.core.db import UTCDateTime, make_engine
from app.core.migrate import include_name
from app.core.orm import metadata

config = context.config
target_metadata = metadata
_LOCK_ID = 0x6870696E6E  # "hpinn"


def _url() -> str:
    x_args = context.get_x_argument(as_dictionary=True)
    if x_args.get("url"):
        return x_args["url"]
    from app.core.settings import get_settings

    return get_settings().database_url


def _render_item(type_: str, obj: Any, autogen_context: Any) -> str | bool:
    """Render the service's UTCDateTime as the plain column type it stores."""
    if type_ == "type" and isinstance(obj, UTCDateTime):
        return "sa.DateTime(timezone=True)"
    return False


def _run(connection: Connection) -> None:
    context.configure(
        connection=connection,
        target_metadata=target_metadata,
        render_as_batch=connection.dialect.name == "sqlite",
        compare_type=True,
        render_item=_render_item,
        include_name=include_name,  # procrastinate's tables are its own
    )
    if connection.dialect.name == "postgresql":
        connection.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": _LOCK_ID})
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_offline() -> None:
    context.configure(
        url=_url(), target_metadata=target_metadata, literal_binds=True, compare_type=True
    )
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    connection = config.attributes.get("connection")
    if connection is not None:
        _run(connection)
        return
    engine = make_engine(_url())
    try:
        with engine.connect() as conn:
            _run(conn)
            conn.commit()
    finally:
        engine.dispose()


if context.is_offline_mode():
    run_migrations_offline()
else:
    run_migrations_online()

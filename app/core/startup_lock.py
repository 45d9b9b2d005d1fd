"""One start-up at a time per database: replicas and ``hpinn serve --workers N`` processes
that start together migrate, create the first admin key and register the default model one
after the other, never racing (PostgreSQL: a session-level advisory lock; SQLite: one node,
no lock needed beyond SQLite's own)."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from sqlalchemy import Engine, text

__all__ = ["STARTUP_LOCK_KEY", "startup_lock"]

STARTUP_LOCK_KEY = 0x6870696E6E01  # "hpinn" 1; the migration holds "hpinn" (migrations/env.py)
"""The advisory-lock key (a bigint) held during a start-up."""


@contextmanager
def startup_lock(engine: Engine) -> Iterator[None]:
    """Hold the start-up lock of ``engine``'s database for the block (PostgreSQL only)."""
    if engine.dialect.name != "postgresql":
        yield
        return
    with engine.connect() as connection:
        connection.execute(text("SELECT pg_advisory_lock(:key)"), {"key": STARTUP_LOCK_KEY})
        connection.commit()
        try:
            yield
        finally:
            connection.execute(text("SELECT pg_advisory_unlock(:key)"), {"key": STARTUP_LOCK_KEY})
            connection.commit()

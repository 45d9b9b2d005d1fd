"""One start-up at a time per database: replicas and ``hpinn serve --workers N`` processes
that start together migrate, create the first admin key and register the default model one
after the other, never racing.

- PostgreSQL: a session-level advisory lock, held on one connection for the block.
- SQLite on a file: an exclusive ``flock`` on ``<database>.startup-lock`` beside the file.
  SQLite's own locking is not enough: two processes migrating a fresh file both see "no
  tables yet" and the second fails in ``CREATE TABLE`` (seen with ``--workers 2``).
- SQLite in memory: one process by construction, no lock.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from sqlalchemy import Engine, text

__all__ = ["STARTUP_LOCK_KEY", "sqlite_lock_path", "startup_lock"]

STARTUP_LOCK_KEY = 0x6870696E6E01  # "hpinn" 1; the migration holds "hpinn" (migrations/env.py)
"""The advisory-lock key (a bigint) held during a start-up."""


def sqlite_lock_path(engine: Engine) -> Path | None:
    """The lock file of a file-backed SQLite ``engine``; ``None`` in memory or on other engines."""
    if engine.dialect.name != "sqlite":
        return None
    database = engine.url.database
    if not database or database == ":memory:" or database.startswith("file::memory:"):
        return None
    if engine.url.query.get("mode") == "memory":
        return None
    return Path(database).with_name(Path(database).name + ".startup-lock")


@contextmanager
def _file_lock(path: Path) -> Iterator[None]:
    import fcntl  # POSIX; the service runs on Linux (Dockerfile) and macOS

    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)  # blocks until the other start-up is done
        try:
            yield
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


@contextmanager
def startup_lock(engine: Engine) -> Iterator[None]:
    """Hold the start-up lock of ``engine``'s database for the block."""
    if engine.dialect.name == "sqlite":
        path = sqlite_lock_path(engine)
        if path is None:
            yield
        else:
            with _file_lock(path):
                yield
        return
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

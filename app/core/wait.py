"""Wait until the service's database accepts connections (`hpinn db wait`, the container's
entry point runs it before ``hpinn db upgrade``).

It tries ``SELECT 1`` through SQLAlchemy until it succeeds or the time limit passes. SQLite
URLs return at once: the file is created by the migration that follows.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

from sqlalchemy import create_engine, text
from sqlalchemy.engine import URL, make_url
from sqlalchemy.exc import ArgumentError, SQLAlchemyError

__all__ = ["WaitResult", "wait_for_database"]


@dataclass(frozen=True)
class WaitResult:
    """Outcome of :func:`wait_for_database`.

    Attributes:
        ok: True when ``SELECT 1`` succeeded.
        attempts: connection attempts made.
        elapsed_s: seconds spent waiting.
        last_error: the last connection error (empty when ``ok``).
    """

    ok: bool
    attempts: int
    elapsed_s: float
    last_error: str


def wait_for_database(
    url: str,
    *,
    timeout_s: float = 60.0,
    interval_s: float = 1.0,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> WaitResult:
    """Try ``SELECT 1`` on ``url`` every ``interval_s`` seconds until it works or ``timeout_s``.

    Raises:
        ValueError: ``url`` is not a SQLAlchemy URL (the message names HPINN_DATABASE_URL).
    """
    try:
        parsed = make_url(url)
    except ArgumentError as exc:
        raise ValueError(
            f"HPINN_DATABASE_URL={url!r} is not a database URL "
            "(expected e.g. postgresql+psycopg://user:password@host:5432/name)"
        ) from exc
    start = clock()
    if parsed.get_backend_name() == "sqlite":
        return WaitResult(ok=True, attempts=0, elapsed_s=0.0, last_error="")
    engine = create_engine(parsed, pool_pre_ping=False, connect_args=_connect_args(parsed))
    attempts = 0
    last_error = ""
    try:
        while True:
            attempts += 1
            try:
                with engine.connect() as connection:
                    connection.execute(text("SELECT 1"))
                return WaitResult(True, attempts, clock() - start, "")
            except SQLAlchemyError as exc:
                last_error = str(exc.__cause__ or exc).strip().splitlines()[0]
            if clock() - start + interval_s > timeout_s:
                return WaitResult(False, attempts, clock() - start, last_error)
            sleep(interval_s)
    finally:
        engine.dispose()


def _connect_args(url: URL) -> dict[str, object]:
    """A short connect timeout for PostgreSQL so that one attempt never hangs the loop."""
    return {"connect_timeout": 3} if url.get_backend_name() == "postgresql" else {}

"""Wait until the service's database accepts connections (container start-up helper).

Run by ``docker/entrypoint.sh`` before ``hpinn db upgrade``. It reads the database URL the same
way the service does (``HPINN_DATABASE_URL``; a URL on the command line wins) and tries
``SELECT 1`` through SQLAlchemy until it succeeds or the time limit passes.

    python docker/wait_for_db.py [--timeout 60] [--interval 1] [URL]

Exit status: 0 once the database answers, 2 when the URL is missing or malformed, 1 when the
time limit passed (the last connection error is printed). SQLite URLs return at once: the file
is created by the migration that follows.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

from sqlalchemy import create_engine, text
from sqlalchemy.engine import URL, make_url
from sqlalchemy.exc import ArgumentError, SQLAlchemyError

__all__ = ["WaitResult", "main", "wait_for_database"]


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


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point; returns the process exit status."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("url", nargs="?", default=os.environ.get("HPINN_DATABASE_URL", ""))
    parser.add_argument("--timeout", type=float, default=60.0, help="seconds to wait (60)")
    parser.add_argument("--interval", type=float, default=1.0, help="seconds between tries (1)")
    args = parser.parse_args(argv)
    if not args.url:
        print(
            "wait_for_db: no database URL; set HPINN_DATABASE_URL or pass it as an argument",
            file=sys.stderr,
        )
        return 2
    try:
        result = wait_for_database(args.url, timeout_s=args.timeout, interval_s=args.interval)
    except ValueError as exc:
        print(f"wait_for_db: {exc}", file=sys.stderr)
        return 2
    if result.ok:
        print(f"wait_for_db: database ready after {result.attempts} attempt(s)", file=sys.stderr)
        return 0
    print(
        f"wait_for_db: database not reachable after {result.elapsed_s:.0f} s "
        f"({result.attempts} attempts): {result.last_error}",
        file=sys.stderr,
    )
    return 1


if __name__ == "__main__":
    sys.exit(main())

"""Database engine, sessions and the declarative base shared by every ORM module.

* :class:`Base` is the one ``DeclarativeBase`` of the service; its metadata carries a naming
  convention so that constraint names are identical on SQLite and PostgreSQL (and in Alembic).
* :func:`make_engine` and :func:`make_session_factory` are factories: nothing connects at import.
  SQLite gets foreign keys on, WAL journaling and a busy timeout, and a pool that hands out the
  connection returned last (LIFO): consecutive transactions of one thread run on one
  connection, whose page cache stays valid (SQLite discards a connection's whole page cache
  when another connection wrote since its last transaction: with the pool's default FIFO
  order, two pooled connections alternated and every lone prediction run's write re-read the
  ~35 pages it touches); ``postgresql://`` URLs use psycopg 3.
* :func:`session_scope` commits on success and rolls back on error; callbacks registered with
  :func:`on_rollback` (e.g. "delete the files I just wrote") run when the transaction rolls back,
  so that files and rows are stored together or not at all.
"""

from __future__ import annotations

import logging
import math
import os
import sqlite3
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from sqlalchemy import DateTime, Engine, MetaData, create_engine, event
from sqlalchemy.engine import Dialect, make_url
from sqlalchemy.orm import DeclarativeBase, Session, sessionmaker
from sqlalchemy.pool import QueuePool
from sqlalchemy.types import TypeDecorator

from app.core.json_text import dumps as json_text
from app.core.lifespans import LifespanCount

__all__ = [
    "Base",
    "DatabaseUnreachable",
    "UTCDateTime",
    "WalCheckpointer",
    "check_connection",
    "commit",
    "make_engine",
    "make_session_factory",
    "new_uuid",
    "on_rollback",
    "private_dir",
    "rollback",
    "session_scope",
    "utcnow",
]

_log = logging.getLogger("hpinn.service.db")

NAMING_CONVENTION = {
    "ix": "ix_%(table_name)s_%(column_0_N_name)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}

_ROLLBACK_KEY = "hpinn_on_rollback"


class Base(DeclarativeBase):
    """Declarative base of every ORM model of the service (keys, registry, predictions, ...)."""

    metadata = MetaData(naming_convention=NAMING_CONVENTION)


def utcnow() -> datetime:
    """The current time as a timezone-aware UTC datetime."""
    return datetime.now(UTC)


_V4_CLEAR = ~((0xF000 << 64) | (0xC000 << 48))
_V4_SET = (0x4000 << 64) | (0x8000 << 48)


_RANDOM_IDS = 256
"""UUIDs' worth of ``os.urandom`` bytes read at once by :func:`new_uuid`."""
_random: deque[bytes] = deque()
os.register_at_fork(after_in_child=_random.clear)  # a forked child reads its own bytes


def new_uuid() -> str:
    """A random (version 4, RFC 4122 variant) UUID in its canonical text form: what
    ``str(uuid.uuid4())`` returns — 16 bytes of ``os.urandom``, the version and variant bits
    set — without building a ``uuid.UUID`` object and with the random bytes read for
    :data:`_RANDOM_IDS` ids at once (one ``getrandom`` system call per 256 prediction runs, not
    per run; ~3 µs instead of ~12 µs). Thread-safe without a lock (a deque's ``popleft`` and
    ``extend`` are atomic; two threads that find it empty each read their own bytes) and
    fork-safe (a child forgets the bytes read before the fork): no byte is handed out
    twice."""
    try:
        raw = _random.popleft()
    except IndexError:
        block = os.urandom(16 * _RANDOM_IDS)
        _random.extend(block[i : i + 16] for i in range(16, len(block), 16))
        raw = block[:16]
    n = (int.from_bytes(raw, "big") & _V4_CLEAR) | _V4_SET
    h = f"{n:032x}"
    return f"{h[:8]}-{h[8:12]}-{h[12:16]}-{h[16:20]}-{h[20:]}"


class UTCDateTime(TypeDecorator[datetime]):
    """A timezone-aware UTC timestamp on every engine.

    PostgreSQL stores ``timestamptz``; SQLite stores text without an offset, so values are
    converted to UTC on the way in and tagged UTC on the way out. Naive datetimes are refused.
    """

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("UTCDateTime needs a timezone-aware datetime (use app.core.db.utcnow)")
        value = value.astimezone(UTC)
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            return value.replace(tzinfo=UTC)
        return value.astimezone(UTC)


SQLITE_BUSY_TIMEOUT_MS = 30_000
"""How long a SQLite statement waits for another connection's lock before it fails."""


def _sqlite_pragmas(dbapi_connection: Any, _record: Any) -> None:
    cursor = dbapi_connection.cursor()
    try:
        cursor.execute("PRAGMA foreign_keys=ON")
        cursor.execute(f"PRAGMA busy_timeout={SQLITE_BUSY_TIMEOUT_MS}")
        cursor.execute("PRAGMA journal_mode=WAL")
        cursor.execute("PRAGMA synchronous=NORMAL")
        try:  # the latency histogram's bucket (app.predictions.rollup) needs log2
            cursor.execute("SELECT log2(2.0)")
        except sqlite3.OperationalError:  # a build without the math functions
            dbapi_connection.create_function("log2", 1, _log2, deterministic=True)
    finally:
        cursor.close()


def _no_autocheckpoint(dbapi_connection: Any, _record: Any) -> None:
    cursor = dbapi_connection.cursor()
    try:
        cursor.execute("PRAGMA wal_autocheckpoint=0")
    finally:
        cursor.close()


class WalCheckpointer:
    """WAL checkpoints of a SQLite database in a thread of their own.

    SQLite's automatic checkpoint runs inside the commit that lets the WAL pass 1000 pages
    (~4 MB): that commit then copies the WAL into the database file and waits for two
    fsyncs — measured 80-90 ms added to the commit of one 256-window run (3.7 MB), ~0.5 s for
    a 50 MB WAL. With ``make_engine(..., background_checkpoints=True)`` the service's
    connections do not checkpoint; this thread runs ``PRAGMA wal_checkpoint(PASSIVE)`` —
    the same checkpoint, which neither blocks nor waits for readers and writers — when
    :meth:`poke` says a commit wrote (at most every ``min_interval_s``) and every
    ``interval_s`` regardless, and once more at :meth:`close`. The database's durability is
    unchanged (WAL, ``synchronous=NORMAL``: a commit is in the WAL file; checkpointing moves
    it into the database file)."""

    def __init__(
        self, engine: Engine, *, min_interval_s: float = 0.25, interval_s: float = 10.0
    ) -> None:
        self._engine = engine
        self._min_interval = min_interval_s
        self._interval = interval_s
        self._cond = threading.Condition()
        self._poked = False
        self._life = LifespanCount()
        self._thread: threading.Thread | None = None
        self.checkpoints = 0
        self.pokes = 0  # commits reported (tests)

    def start(self) -> None:
        """Enter one run of the application's lifespan (the same app may be started again
        while it runs: the thread stops when the last run closes)."""
        with self._cond:
            self._life.enter()
            if self._thread is None or not self._thread.is_alive():
                self._thread = threading.Thread(
                    target=self._loop, name="hpinn-wal-checkpoints", daemon=True
                )
                self._thread.start()

    def poke(self) -> None:
        """A commit wrote to the WAL."""
        with self._cond:
            self._poked = True
            self.pokes += 1
            self._cond.notify()

    def close(self) -> None:
        """Leave one run of the lifespan; the last one stops the thread after a last
        checkpoint."""
        with self._cond:
            if not self._life.leave():
                return
            thread = self._thread
            self._cond.notify()
        if thread is not None:
            thread.join(timeout=30)

    def _loop(self) -> None:
        while True:
            with self._cond:
                if not self._poked and not self._life.closed:
                    self._cond.wait(timeout=self._interval)
                closed, self._poked = self._life.closed, False
            self.checkpoint()
            if closed:
                return
            time.sleep(self._min_interval)  # rate limit: the pages of many commits at once

    def checkpoint(self) -> None:
        """One passive checkpoint now (a failure is logged, never raised)."""
        try:
            with self._engine.connect() as connection:
                connection.exec_driver_sql("PRAGMA wal_checkpoint(PASSIVE)").fetchall()
            self.checkpoints += 1
        except Exception as exc:  # the next one will try again
            _log.warning("WAL checkpoint failed: %s", exc)


def _log2(x: float | None) -> float | None:
    return None if x is None or x <= 0 else math.log2(x)


def private_dir(path: Path) -> None:
    """Create ``path`` (and parents) readable by the service's user only (0700) when absent."""
    if not path.exists():
        path.mkdir(parents=True, exist_ok=True, mode=0o700)
        os.chmod(path, 0o700)


def _private_file(path: Path) -> None:
    """Create the SQLite file 0600 (its -wal/-shm files inherit the mode) in a 0700 directory
    when absent."""
    private_dir(path.parent)
    if not path.exists():
        fd = os.open(path, os.O_CREAT | os.O_WRONLY, 0o600)
        os.close(fd)
        os.chmod(path, 0o600)


def check_connection(engine: Engine, *, setting: str = "HPINN_DATABASE_URL") -> None:
    """Connect once (within the engine's connect timeout).

    Raises:
        DatabaseUnreachable: one line naming ``setting``, the host and what to check.
    """
    from sqlalchemy.exc import SQLAlchemyError

    try:
        with engine.connect() as conn:
            conn.exec_driver_sql("SELECT 1")
    except SQLAlchemyError as exc:
        url = engine.url
        where = (
            f"{url.host}:{url.port or 5432}/{url.database}"
            if url.get_backend_name() == "postgresql"
            else str(url.database)
        )
        cause = str(getattr(exc, "orig", exc) or exc).strip().splitlines()
        reason = cause[0] if cause else type(exc).__name__
        raise DatabaseUnreachable(
            f"cannot reach the database at {where} ({setting}): {reason}; check the host, "
            "port, database name and credentials in the URL, and that the server is running"
        ) from exc


class DatabaseUnreachable(RuntimeError):  # noqa: N818 (reads as a sentence)
    """The database cannot be reached at start-up; the message is one line."""


def make_engine(
    url: str,
    *,
    echo: bool = False,
    connect_timeout: float = 10.0,
    background_checkpoints: bool = False,
) -> Engine:
    """Create (but do not connect) the engine for ``url``.

    Args:
        url: a SQLAlchemy URL. ``sqlite:///path.db`` (the parent directory is created),
            ``postgresql+psycopg://user@host:port/db``; ``postgresql://`` and ``postgres://``
            are read as psycopg 3.
        echo: log every SQL statement (debugging).
        connect_timeout: seconds a PostgreSQL connection attempt may take
            (``HPINN_DATABASE_CONNECT_TIMEOUT_S``).
        background_checkpoints: (SQLite) no automatic WAL checkpoint in the committing
            connection (``PRAGMA wal_autocheckpoint=0``): the caller runs a
            :class:`WalCheckpointer`, so that no request waits for a checkpoint's fsyncs.

    Raises:
        ValueError: the URL names an unsupported backend (the message names the URL's scheme).
    """
    for prefix in ("postgresql://", "postgres://"):
        if url.startswith(prefix):
            url = "postgresql+psycopg://" + url[len(prefix) :]
    parsed = make_url(url)
    backend = parsed.get_backend_name()
    if backend == "sqlite":
        database = parsed.database
        if database and database != ":memory:" and not database.startswith("file:"):
            _private_file(Path(database).expanduser())
        # a file's pool (QueuePool) hands out the connection returned last (module docstring);
        # an in-memory database has one connection per thread (SingletonThreadPool)
        dialect: Any = parsed.get_dialect()  # pysqlite's: QueuePool for a file
        pooled = issubclass(dialect.get_pool_class(parsed), QueuePool)
        engine = create_engine(
            url,
            echo=echo,
            json_serializer=json_text,
            connect_args={"check_same_thread": False, "timeout": SQLITE_BUSY_TIMEOUT_MS / 1e3},
            **({"pool_use_lifo": True} if pooled else {}),
        )
        event.listen(engine, "connect", _sqlite_pragmas)
        if background_checkpoints:
            event.listen(engine, "connect", _no_autocheckpoint)
        return engine
    if backend == "postgresql":
        # libpq's connect_timeout is whole seconds (at least 2 s is honoured)
        timeout = max(2, math.ceil(connect_timeout))
        return create_engine(
            url,
            echo=echo,
            json_serializer=json_text,
            pool_pre_ping=True,
            pool_size=5,
            max_overflow=10,
            connect_args={"connect_timeout": timeout},
        )
    raise ValueError(
        f"HPINN_DATABASE_URL: unsupported database {backend!r} in {parsed!r}; "
        "use sqlite:///<file> or postgresql+psycopg://user@host/db"
    )


def make_session_factory(engine: Engine) -> sessionmaker[Session]:
    """A session factory bound to ``engine``; objects stay readable after commit."""
    return sessionmaker(bind=engine, expire_on_commit=False, autoflush=True)


def on_rollback(session: Session, callback: Callable[[], None]) -> None:
    """Run ``callback`` if the session's current transaction is rolled back by
    :func:`session_scope` or :func:`finish` (typically: remove files written for rows that
    were never committed). The callbacks are dropped when the transaction commits."""
    session.info.setdefault(_ROLLBACK_KEY, []).append(callback)


def _run_rollback_callbacks(session: Session) -> None:
    callbacks: list[Callable[[], None]] = session.info.pop(_ROLLBACK_KEY, [])
    for callback in reversed(callbacks):
        try:
            callback()
        except Exception:  # a failed clean-up must not hide the original error
            _log.exception("rollback clean-up callback failed")


def commit(session: Session) -> None:
    """Commit ``session``; on failure roll back (running :func:`on_rollback` callbacks) and
    re-raise. On success the pending callbacks are dropped."""
    try:
        session.commit()
    except BaseException:
        rollback(session)
        raise
    session.info.pop(_ROLLBACK_KEY, None)


def rollback(session: Session) -> None:
    """Roll back ``session`` and run its :func:`on_rollback` callbacks."""
    try:
        session.rollback()
    finally:
        _run_rollback_callbacks(session)


@contextmanager
def session_scope(factory: sessionmaker[Session]) -> Iterator[Session]:
    """A session whose transaction commits when the block ends normally and rolls back (running
    the :func:`on_rollback` callbacks) when it raises."""
    session = factory()
    try:
        yield session
        commit(session)
    except BaseException:
        rollback(session)
        raise
    finally:
        session.close()

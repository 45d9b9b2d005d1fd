"""Group commits of prediction runs: one writer thread stores the runs of many requests in one
transaction (a write-behind that still answers each request only once its run is durable).

A prediction request without an ``Idempotency-Key`` renders its response, then hands its run
(the :class:`~app.predictions.models.PredictionRun` values and its window rows) to
:meth:`RunWriter.store`, which blocks the request's thread until the run is committed. The
writer thread takes every run handed over meanwhile (at most ``max_runs``) and stores them
together: one ``INSERT`` executemany for the runs, one for all their windows, and one upsert
per rollup table for their summed share (``app.predictions.rollup``), then ONE commit. On
SQLite these statements run on the transaction's DB-API cursor, compiled once by SQLAlchemy
(``app.core.dbapi``: the same SQL and bound values, ~0.05 ms a statement less). While a
transaction is being written the next runs queue up, so a loaded server groups without waiting
and a lone request is written at once.

Every request keeps its own run id and its own outcome. When a group's transaction fails, it
is rolled back and its halves are written apart, recursively, so only a run that fails alone
gets the error (its request answers with it, and nothing of it is stored); the others are
committed. A request's response is returned only after its own run's commit succeeded: a run
is stored exactly when its response is sent, as before.

A run handed over with a presumption (``app.core.serving.Presumed``: its request was served
without checking its key and alias stamp first) is verified in the group's transaction before
the inserts, by one statement for the whole group (``ServingCache.verify``): a run whose key
was revoked or whose alias moved is left out of the group and its future holds the verdict
(``KeyRevoked``, ``AliasMoved``), the others are stored.

A lone request writes its own run (:meth:`RunWriter.store_now`): when it is the only request
on its way to a commit (:meth:`RunWriter.expecting` counts them), nothing is queued and no
transaction is being written, and the database is SQLite (a local file: the commit takes a
fraction of a millisecond), the run is written by the calling thread — the same transaction,
verification and failure handling — without the two hand-overs to the writer thread and
back (and without waking the thread, unless runs were queued meanwhile). Whenever another
request is on its way, the runs go to the writer thread and are grouped as before. The
caller's write never waits for a lock of another connection (another process of ``hpinn
serve --workers N``, a job): its transaction runs with a busy timeout of 0, and when the
database is locked it is rolled back and the run handed to the writer thread, which waits
for the lock as every group does — a fast-path request's caller is the event loop, which
must not block for up to the busy timeout.

On SQLite every group, the thread's or a lone caller's, is written on one connection the
writer holds (checked out once, kept until :meth:`RunWriter.close` or a failed transaction):
SQLite discards a connection's whole page cache when another connection wrote since its
last transaction, so a connection of the pool per group (shared with the WAL checkpointer
and the request path's reads) re-read the pages a run touches; no pool check-out and return
per group either. PostgreSQL takes a connection of the pool per group, as before.

A coroutine (``app.predictions.fast``) hands its run over with a loop future (``waiter``):
the writer thread resolves the futures of a group commit's runs with one
``loop.call_soon_threadsafe`` per event loop, not one per run as ``asyncio.wrap_future``
would.

Requests with an ``Idempotency-Key`` keep their own transaction (the unique key's race is
decided by their flush, :mod:`app.predictions.idempotency`). Metrics: ``hpinn_commit_runs``
(runs per group commit).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import sqlite3
import threading
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

from sqlalchemy import Connection, Engine, insert, inspect
from sqlalchemy.exc import OperationalError

from app.core.db import SQLITE_BUSY_TIMEOUT_MS
from app.core.dbapi import execute_many
from app.core.errors import ServiceUnavailable
from app.core.lifespans import LifespanCount
from app.core.metrics import Metrics
from app.core.serving import Presumed
from app.predictions import rollup
from app.predictions.models import PredictionRun, PredictionWindow
from app.predictions.storage import RunRecord

__all__ = ["RunWriter"]

_log = logging.getLogger("hpinn.service.writer")

_RUN_COLUMNS = tuple(attr.key for attr in inspect(PredictionRun).column_attrs)


def _core_insert(entity: type[Any]) -> Any:
    """The table's Core ``INSERT`` when its attribute names are its column names (rows are
    dicts by attribute name): an executemany without the ORM's bulk-insert layer (~0.3 ms a
    statement); else the ORM's ``insert(entity)``."""
    attrs = inspect(entity).column_attrs
    if all(a.key == a.columns[0].name for a in attrs):
        return entity.__table__.insert()
    return insert(entity)


_INSERT_RUNS = _core_insert(PredictionRun)
_INSERT_WINDOWS = _core_insert(PredictionWindow)


Waiter = tuple[asyncio.AbstractEventLoop, "asyncio.Future[None]"]
"""A coroutine's event loop and the loop future it awaits for a run handed to the writer
(:meth:`RunWriter.submit`'s ``waiter``): resolved once the run's future is done, for every
run of a group commit at once."""


@dataclass(eq=False)
class _Pending:
    run: dict[str, Any]
    rows: Sequence[dict[str, Any]]
    presumed: Presumed | None = None
    future: Future[None] = field(default_factory=Future)
    waiter: Waiter | None = None


class _Locked(Exception):  # noqa: N818
    """A lone run's transaction found another connection's write lock (nothing written)."""


def _is_busy(exc: BaseException) -> bool:
    """``exc`` is SQLite's "database is locked" (``SQLITE_BUSY`` or one of its extended
    codes), as raised through SQLAlchemy or by the driver."""
    orig = exc.orig if isinstance(exc, OperationalError) else exc
    code = getattr(orig, "sqlite_errorcode", None)
    return isinstance(orig, sqlite3.OperationalError) and code is not None and code & 0xFF == 5


def _pending(
    run: PredictionRun | RunRecord,
    rows: Sequence[dict[str, Any]],
    presumed: Presumed | None,
    waiter: Waiter | None = None,
) -> _Pending:
    """A run handed to the writer: its column values, window rows and presumption."""
    values = (
        run.columns() if isinstance(run, RunRecord) else {k: getattr(run, k) for k in _RUN_COLUMNS}
    )
    return _Pending(run=values, rows=rows, presumed=presumed, waiter=waiter)


def _wake(waiters: list[asyncio.Future[None]]) -> None:
    """On the waiters' loop: wake the coroutines of a group's runs (their futures are done)."""
    for waiter in waiters:
        if not waiter.done():
            waiter.set_result(None)


def _wake_group(group: Sequence[_Pending]) -> None:
    """Wake the coroutines waiting for the runs of ``group`` (done): one
    ``call_soon_threadsafe`` per event loop for all of them, not one per run (as
    ``asyncio.wrap_future`` would: a self-pipe write and a loop wake-up each)."""
    by_loop: dict[int, tuple[asyncio.AbstractEventLoop, list[asyncio.Future[None]]]] = {}
    for item in group:
        if item.waiter is not None:
            loop, waiter = item.waiter
            by_loop.setdefault(id(loop), (loop, []))[1].append(waiter)
    for loop, waiters in by_loop.values():
        with contextlib.suppress(RuntimeError):  # a closed loop: nobody waits any more
            loop.call_soon_threadsafe(_wake, waiters)


class RunWriter:
    """The writer thread of one application (module docstring).

    Args:
        engine: the service database (each group is one Core transaction on it).
        metrics: where ``hpinn_commit_runs`` is observed (None: nowhere).
        max_runs: most runs in one transaction.
        max_windows: most window rows in one transaction (a group closes before a run whose
            windows would pass it, but a single run is never split).
        after_commit: called after each commit (the WAL checkpointer's ``poke``).
    """

    def __init__(
        self,
        engine: Engine,
        metrics: Metrics | None = None,
        *,
        max_runs: int = 256,
        max_windows: int = 4096,
        after_commit: Callable[[], None] | None = None,
    ) -> None:
        self._engine = engine
        self._metrics = metrics
        self.max_runs = max_runs
        self.max_windows = max_windows
        self._after_commit = after_commit
        self._cond = threading.Condition()
        self._pending: list[_Pending] = []
        self._life = LifespanCount()
        self._thread: threading.Thread | None = None
        self._busy = False  # a transaction is being written (by the thread or a caller)
        self._expected = 0  # requests on their way to a run (expecting)
        self._inline = engine.dialect.name == "sqlite"
        self._held: Connection | None = None  # SQLite: the connection every group is written on
        self.commits = 0  # transactions committed (tests, benchmarks)
        self.inline_commits = 0  # of which written by the calling thread (store_now)
        self.locked_handovers = 0  # lone runs handed to the thread: another connection wrote

    def open(self) -> None:
        """Enter one run of the application's lifespan (the thread starts on first use)."""
        with self._cond:
            self._life.enter()

    def close(self) -> None:
        """Leave one run of the lifespan; the last one writes what is queued and stops."""
        with self._cond:
            if not self._life.leave():
                return
            thread = self._thread
            self._cond.notify_all()
        if thread is not None:
            thread.join(timeout=30)
        with self._cond:
            while self._busy:  # a lone write still running in its caller's thread
                self._cond.wait(timeout=1.0)
            held, self._held = self._held, None
        if held is not None:
            held.close()

    def store(self, run: PredictionRun | RunRecord, rows: Sequence[dict[str, Any]]) -> None:
        """Store ``run`` (its values, or a transient ORM object; ``created_at`` set) and its
        window rows,
        committed with whatever other runs are queued; returns once it is committed.

        Raises:
            whatever storing it alone raised (the database error; nothing of it is stored),
            or ServiceUnavailable when the service is shutting down.
        """
        self.submit(run, rows).result()

    def submit(
        self,
        run: PredictionRun | RunRecord,
        rows: Sequence[dict[str, Any]],
        *,
        presumed: Presumed | None = None,
        waiter: Waiter | None = None,
    ) -> Future[None]:
        """:meth:`store` without the wait: the future is done once the run is committed (or
        holds the error of storing it alone). ``presumed``: what the run's request presumed,
        verified before the inserts (module docstring); a presumption that no longer holds
        leaves the run out, its future holding ``KeyRevoked`` or ``AliasMoved``. ``waiter``:
        a coroutine's loop future, resolved (on its loop) once the future is done, with
        those of the other runs of the group commit (:data:`Waiter`).

        Raises:
            ServiceUnavailable: the service is shutting down.
        """
        item = _pending(run, rows, presumed, waiter)
        with self._cond:
            if self._life.closed:
                raise ServiceUnavailable("the service is shutting down; retry on another replica")
            self._pending.append(item)
            if self._thread is None or not self._thread.is_alive():
                self._thread = threading.Thread(
                    target=self._loop, name="hpinn-run-writer", daemon=True
                )
                self._thread.start()
            self._cond.notify()
        return item.future

    @contextmanager
    def expecting(self) -> Iterator[None]:
        """Count a request on its way to a run of this writer while in the block (only a
        lone one may write its own, :meth:`store_now`)."""
        with self._cond:
            self._expected += 1
        try:
            yield
        finally:
            with self._cond:
                self._expected -= 1

    def store_now(
        self,
        run: PredictionRun | RunRecord,
        rows: Sequence[dict[str, Any]],
        *,
        presumed: Presumed | None = None,
        waiter: Waiter | None = None,
    ) -> Future[None]:
        """:meth:`submit`, written by the calling thread when its request is alone (module
        docstring): the future is then done on return (``waiter`` is not used); else the run
        is handed to the writer thread as by :meth:`submit`.

        Raises:
            ServiceUnavailable: the service is shutting down.
        """
        with self._cond:
            alone = (
                self._inline
                and self._expected <= 1
                and not self._pending
                and not self._busy
                and not self._life.closed
            )
            if alone:
                self._busy = True
        if not alone:
            return self.submit(run, rows, presumed=presumed, waiter=waiter)
        item = _pending(run, rows, presumed)
        locked = False
        try:
            self._write([item], wait=False)
            if item.future.done() and item.future.exception() is None:
                self.inline_commits += 1
        except _Locked:  # another connection writes: the thread waits for it, not the caller
            locked = True
        finally:
            with self._cond:
                self._busy = False
                if self._pending or self._life.closed:  # runs queued meanwhile: the thread
                    self._cond.notify_all()  # takes them (closing: close() waits for this)
                # else the thread is not woken: it would find nothing to take (a lone write
                # that woke it each time paid a context switch and a GIL hand-over)
        if locked:
            self.locked_handovers += 1
            return self.submit(run, rows, presumed=presumed, waiter=waiter)
        return item.future

    def _take_locked(self) -> list[_Pending]:
        group: list[_Pending] = []
        windows = 0
        while self._pending and len(group) < self.max_runs:
            n = len(self._pending[0].rows)
            if group and windows + n > self.max_windows:
                break
            group.append(self._pending.pop(0))
            windows += n
        return group

    def _loop(self) -> None:
        while True:
            with self._cond:
                while not self._pending or self._busy:
                    if not self._pending and self._life.closed:
                        self._thread = None
                        return
                    self._cond.wait(timeout=1.0)
                group = self._take_locked()
                self._busy = True
            try:
                self._write(group)
            finally:
                with self._cond:
                    self._busy = False
                    self._cond.notify_all()  # a close() waiting for the write (no one else)
                _wake_group(group)

    def _write(self, group: list[_Pending], *, wait: bool = True) -> None:
        """Store ``group`` in one transaction (its runs' futures done). ``wait=False`` (a lone
        run written by its caller, SQLite): the transaction does not wait for another
        connection's write lock; raises :class:`_Locked` (nothing written, the futures
        untouched) when one holds it."""
        refused: list[tuple[_Pending, Exception]] = []
        try:
            # a Core transaction (no ORM session per group: ~0.1-0.2 ms of a lone run), committed
            # on exit and rolled back on an error
            with self._begin(wait=wait) as connection:
                stored, refused = self._verified(connection, group)
                if stored:
                    self._insert(connection, stored)
        except Exception as exc:
            if not wait and _is_busy(exc):
                raise _Locked from exc
            if len(group) > 1:  # isolate the failing run: the halves apart, recursively
                half = len(group) // 2
                self._write(group[:half])
                self._write(group[half:])
                return
            _log.warning("storing prediction run %s failed: %s", group[0].run.get("id"), exc)
            group[0].future.set_exception(exc)
            return
        for item, verdict in refused:
            item.future.set_exception(verdict)
        if not stored:
            return
        self.commits += 1
        if self._after_commit is not None:
            self._after_commit()
        if self._metrics is not None:
            self._metrics.commit_runs.observe(len(stored))
        for item in stored:
            item.future.set_result(None)

    @contextmanager
    def _begin(self, *, wait: bool = True) -> Iterator[Connection]:
        """A group's transaction (committed at the end of the block, rolled back on an
        error). SQLite: on the connection this writer holds (checked out of the pool once and
        kept until :meth:`close`, or until a transaction on it fails): its page cache stays
        valid from one group to the next, and no pool check-out and return per group; only
        one group is written at a time (``_busy``), by the thread or a lone caller;
        ``wait=False``: with a busy timeout of 0 (a lock held by another connection fails at
        once: :meth:`_write`). Otherwise a connection of the pool per group
        (``engine.begin()``)."""
        if not self._inline:
            with self._engine.begin() as pooled:
                yield pooled
            return
        held = self._held
        if held is None:
            held = self._held = self._engine.connect()
        raw: Any = held.connection.driver_connection
        try:
            if not wait:  # a PRAGMA outside a transaction: it begins none
                raw.execute("PRAGMA busy_timeout=0")
            try:
                with held.begin():
                    yield held
            finally:
                if not wait:
                    raw.execute(f"PRAGMA busy_timeout={SQLITE_BUSY_TIMEOUT_MS}")
        except BaseException as exc:
            if wait or not _is_busy(exc):  # (a lock of another connection: the connection kept)
                self._held = None  # a fresh connection for the next group
                with contextlib.suppress(Exception):
                    held.close()
            raise

    @staticmethod
    def _verified(
        connection: Connection, group: list[_Pending]
    ) -> tuple[list[_Pending], list[tuple[_Pending, Exception]]]:
        """The runs of ``group`` to store and those refused with their verdicts: the
        presumptions of the group's runs verified in ``connection``, one statement per
        serving cache (module docstring)."""
        by_cache: dict[int, list[tuple[_Pending, Presumed]]] = {}
        for item in group:
            if item.presumed is not None:
                by_cache.setdefault(id(item.presumed.cache), []).append((item, item.presumed))
        if not by_cache:
            return group, []
        verdicts: dict[int, Exception | None] = {}
        for pairs in by_cache.values():
            found = pairs[0][1].cache.verify(connection, [p for _, p in pairs])
            verdicts.update((id(item), v) for (item, _), v in zip(pairs, found, strict=True))
        stored = [item for item in group if verdicts.get(id(item)) is None]
        refused = [(item, v) for item in group if (v := verdicts.get(id(item))) is not None]
        return stored, refused

    @staticmethod
    def _insert(connection: Connection, group: Sequence[_Pending]) -> None:
        runs = [item.run for item in group]
        rows = [row for item in group for row in item.rows]
        # on SQLite on the DB-API cursor: the same statements and values (app.core.dbapi)
        execute_many(connection, _INSERT_RUNS, runs)
        execute_many(connection, _INSERT_WINDOWS, rows)
        rollup.record(
            connection,
            [
                {
                    "id": r["id"],
                    "created_at": r["created_at"],
                    "model_name": r["model_name"],
                    "model_version": r["model_version"],
                    "latency_ms": r["latency_ms"],
                    "n_windows": r["n_windows"],
                }
                for r in runs
            ],
            rows,
        )

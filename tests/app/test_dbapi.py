"""The run writer's statements on SQLite's DB-API cursor (``app.core.dbapi``): the same rows,
byte for byte, as SQLAlchemy's own ``Connection.execute`` of the same statements, in the same
transaction (a failed group stores nothing); the verification reads the same answer."""

from __future__ import annotations

import contextlib
import sqlite3
import threading
import time
import uuid
from datetime import UTC, datetime
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import Connection, event, text

from app.core import dbapi
from app.core.db import make_engine
from app.core.settings import Settings
from app.predictions import rollup
from app.predictions import writer as writer_module
from app.predictions.models import PredictionRun
from tests.app.conftest import RunStore

_TABLES = ("prediction_hourly", "prediction_latency_hourly", "prediction_latency_daily")


def _run(version_id: int, run_id: str, created_at: datetime, name: str) -> dict[str, Any]:
    return dict(
        id=run_id,
        endpoint="batch",
        model_version_id=version_id,
        model_name=name,
        model_version="7",
        model_sha256="0" * 64,
        model_kind="hpinn",
        api_key_id=None,
        latency_ms=3.25,
        model_ms=2.125,
        n_windows=2,
        n_steps=240,
        material={"cohesion": 1500.0, "name": "é"},
        limit_exceeded=True,
        warnings=["a warning"],
        idempotency_key=None,
        request_sha256=None,
        created_at=created_at,
    )


def _row(run_id: str, position: int) -> dict[str, Any]:
    return dict(
        run_id=run_id,
        position=position,
        shovel_id="s1" if position else None,
        cycle_id=None,
        start_index=position * 120,
        n_steps=120,
        dt=0.1,
        arrays=bytes(range(256)) * 3,
        hoist_rmse=0.1 + position,
        hoist_mae=None if position else 0.05,
        hoist_r2=0.9,
        crowd_rmse=None,
        crowd_mae=None,
        crowd_r2=None,
        limits={"checks": {"hoist_force": {"peak": 1.0e6, "exceeded": bool(position)}}},
        limit_exceeded=bool(position),
        warnings=None if position else ["w"],
    )


def _stored(connection: Connection, run_id: str) -> tuple[Any, list[Any]]:
    """The raw stored values (no result processing) of a run and its windows, ids left out."""
    run = connection.execute(
        text("SELECT * FROM prediction_runs WHERE id = :id"), {"id": run_id}
    ).one()
    windows = connection.execute(
        text("SELECT * FROM prediction_windows WHERE run_id = :id ORDER BY position"),
        {"id": run_id},
    ).all()
    keys = list(connection.execute(text("SELECT * FROM prediction_runs LIMIT 0")).keys())
    run_values = tuple(v for k, v in zip(keys, run, strict=True) if k != "id")
    wkeys = list(connection.execute(text("SELECT * FROM prediction_windows LIMIT 0")).keys())
    rows = [
        tuple(v for k, v in zip(wkeys, w, strict=True) if k not in ("id", "run_id"))
        for w in windows
    ]
    return run_values, rows


def _rollups(connection: Connection, name: str) -> dict[str, list[dict[str, Any]]]:
    """The rollup rows of model ``name`` (raw stored values)."""
    return {
        t: [
            dict(r._mapping)
            for r in connection.execute(
                text(f"SELECT * FROM {t} WHERE model_name = :name"), {"name": name}
            ).all()
        ]
        for t in _TABLES
    }


def _remove(engine: Any, run_ids: list[str], name: str) -> None:
    """Delete what a test stored (other tests read every run and rollup row)."""
    with engine.begin() as c:
        for run_id in run_ids:
            c.execute(text("DELETE FROM prediction_windows WHERE run_id = :id"), {"id": run_id})
            c.execute(text("DELETE FROM prediction_runs WHERE id = :id"), {"id": run_id})
        for table in _TABLES:
            c.execute(text(f"DELETE FROM {table} WHERE model_name = :name"), {"name": name})


def _through_sqlalchemy(
    connection: Connection, statement: Any, rows: Any
) -> None:  # the former path
    if rows:
        connection.execute(statement, list(rows))


def test_runs_written_on_the_cursor_equal_those_written_by_sqlalchemy(
    run_store: RunStore, monkeypatch: pytest.MonkeyPatch
) -> None:
    engine, _, version_id, writer = run_store
    created = datetime(2026, 12, 17, 6, 30, 15, 123456, tzinfo=UTC)
    name = f"dbapi-{uuid.uuid4().hex[:8]}"
    fast_id, slow_id = str(uuid.uuid4()), str(uuid.uuid4())
    writer.store_now(
        PredictionRun(**_run(version_id, fast_id, created, name)),
        [_row(fast_id, 0), _row(fast_id, 1)],
    ).result()
    with engine.connect() as c:
        after_fast = _rollups(c, name)
    with monkeypatch.context() as patched:  # the same run again, through Connection.execute
        patched.setattr(writer_module, "execute_many", _through_sqlalchemy)
        patched.setattr(rollup, "execute_many", _through_sqlalchemy)
        writer.store_now(
            PredictionRun(**_run(version_id, slow_id, created, name)),
            [_row(slow_id, 0), _row(slow_id, 1)],
        ).result()
    with engine.connect() as c:
        after_slow = _rollups(c, name)
        stored = _stored(c, fast_id), _stored(c, slow_id)
    writer.close()
    _remove(engine, [fast_id, slow_id], name)  # the session's database is shared
    assert stored[0] == stored[1]
    if engine.dialect.name == "sqlite":  # the cursor path was taken
        assert any(key[0] == id(writer_module._INSERT_RUNS) for key in dbapi._COMPILED)
    # each write added the same to every rollup table: the first one created its rows, the
    # second doubled every sum of them
    for table in _TABLES:
        assert len(after_fast[table]) == len(after_slow[table]) == 1
        first, second = after_fast[table][0], after_slow[table][0]
        assert first.keys() == second.keys()
        for column, value in first.items():
            if column in ("id", "hour", "day", "model_name", "model_version", "bucket"):
                assert second[column] == value
            else:
                assert second[column] == 2 * value, (table, column)


def test_a_failing_cursor_write_rolls_back_the_whole_run(run_store: RunStore) -> None:
    engine, _, version_id, writer = run_store
    run_id = str(uuid.uuid4())
    created = datetime(2026, 12, 17, 7, 0, 0, tzinfo=UTC)
    bad = _row(run_id, 0)
    bad["position"] = None  # NOT NULL: the window insert fails after the run's insert
    future = writer.store_now(
        PredictionRun(**_run(version_id, run_id, created, "dbapi-failing")), [bad]
    )
    assert future.exception() is not None
    writer.close()
    with engine.connect() as c:
        assert (
            c.execute(
                text("SELECT count(*) FROM prediction_runs WHERE id = :id"), {"id": run_id}
            ).scalar()
            == 0
        )


def test_fetch_one_reads_what_sqlalchemy_reads(client: TestClient, settings: Settings) -> None:
    from app.core.serving import _CHECK

    engine = make_engine(settings.database_url)
    with engine.connect() as c:
        for key_id in (-1, 1):
            assert dbapi.fetch_one(c, _CHECK, {"key_id": key_id}) == tuple(
                c.execute(_CHECK, {"key_id": key_id}).one()
            )
        with pytest.raises(Exception, match="row"):
            dbapi.fetch_one(c, text("SELECT 1 WHERE 1 = :x"), {"x": 0})
    engine.dispose()


def test_sqlite_pool_hands_out_the_connection_returned_last(run_store: RunStore) -> None:
    """SQLite's pool is LIFO: a thread's consecutive transactions run on one connection
    (with the pool's default FIFO order two pooled connections alternate)."""
    engine = run_store.engine
    if engine.dialect.name != "sqlite":
        pytest.skip("the pool order is set for SQLite only")
    first, second = engine.raw_connection(), engine.raw_connection()
    last = second.dbapi_connection
    first.close()
    second.close()  # returned last
    for _ in range(3):
        again = engine.raw_connection()
        assert again.dbapi_connection is last
        again.close()


def test_the_writer_writes_every_group_on_one_connection(run_store: RunStore) -> None:
    """On SQLite the run writer writes its groups — lone ones and the thread's — on one
    connection of its own (its page cache stays valid: SQLite discards it when another
    connection wrote in between), whatever else is checked out of the pool meanwhile; after a
    failed transaction it takes a fresh one and goes on."""
    engine, _, version_id, writer = run_store
    if engine.dialect.name != "sqlite":
        pytest.skip("the writer holds a connection on SQLite only")
    first, second = engine.raw_connection(), engine.raw_connection()  # two in the pool
    first.close()
    second.close()
    committed: list[Any] = []
    event.listen(engine, "commit", lambda conn: committed.append(conn.connection.dbapi_connection))
    created = datetime(2026, 12, 17, 8, 0, 0, tzinfo=UTC)
    name = f"dbapi-held-{uuid.uuid4().hex[:8]}"
    ids = [str(uuid.uuid4()) for _ in range(5)]
    for i, run_id in enumerate(ids[:4]):
        run = PredictionRun(**_run(version_id, run_id, created, name))
        # some groups written while a connection is checked out elsewhere (the WAL
        # checkpointer's, say): a connection of the pool per group would change, in FIFO
        # order as in LIFO order
        with contextlib.ExitStack() as elsewhere:
            if i in (0, 3):
                elsewhere.enter_context(engine.connect()).exec_driver_sql("SELECT 1").fetchall()
            if i == 2:  # by the writer thread
                writer.submit(run, [_row(run_id, 0)]).result()
            else:
                writer.store_now(run, [_row(run_id, 0)]).result()
    writes = committed[:]
    bad = _row(ids[4], 0)
    bad["position"] = None  # NOT NULL: the transaction fails
    failed = writer.store_now(PredictionRun(**_run(version_id, ids[4], created, name)), [bad])
    assert failed.exception() is not None
    again = str(uuid.uuid4())
    writer.store_now(
        PredictionRun(**_run(version_id, again, created, name)), [_row(again, 0)]
    ).result()
    writer.close()
    with engine.connect() as c:
        stored = c.execute(
            text("SELECT count(*) FROM prediction_runs WHERE model_name = :n"), {"n": name}
        ).scalar()
    _remove(engine, [*ids[:4], again], name)
    assert len(writes) == 4
    assert all(w is writes[0] for w in writes), "the groups alternated between connections"
    assert stored == 5  # the four, and the one after the failure


def test_a_lone_write_does_not_wake_the_writer_thread(
    run_store: RunStore, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A run written by its own request (``store_now``) with nothing queued meanwhile leaves
    the writer thread asleep (waking it cost a context switch and a GIL hand-over per lone
    run); a run queued during a lone write is still taken by the thread."""
    engine, _, version_id, writer = run_store
    if engine.dialect.name != "sqlite":
        pytest.skip("a lone request writes its own run on SQLite only")
    created = datetime(2026, 12, 17, 8, 30, 0, tzinfo=UTC)
    name = f"dbapi-wake-{uuid.uuid4().hex[:8]}"
    ids = [str(uuid.uuid4()) for _ in range(5)]
    # the thread runs and waits (a run handed over by submit started it)
    writer.submit(PredictionRun(**_run(version_id, ids[0], created, name)), [_row(ids[0], 0)])
    writer.submit(
        PredictionRun(**_run(version_id, ids[1], created, name)), [_row(ids[1], 0)]
    ).result()
    deadline = time.monotonic() + 30
    while True:  # the thread done with its group (its future is set before that)
        with writer._cond:
            if not writer._busy and not writer._pending:
                break
        assert time.monotonic() < deadline
        time.sleep(0.001)
    wakes: list[str] = []
    cond = writer._cond
    for method in ("notify", "notify_all"):
        original = getattr(cond, method)

        def counted(*args: Any, _original: Any = original, _name: str = method) -> None:
            wakes.append(_name)
            _original(*args)

        monkeypatch.setattr(cond, method, counted)
    inline = writer.inline_commits
    writer.store_now(
        PredictionRun(**_run(version_id, ids[2], created, name)), [_row(ids[2], 0)]
    ).result()
    assert writer.inline_commits == inline + 1  # written by this thread
    assert wakes == []
    # a run submitted while the lone write is busy: the lone write's end wakes the thread
    queued: list[Any] = []
    write = writer._write

    def write_and_queue(group: Any, **options: Any) -> None:
        if not queued:
            queued.append(
                writer.submit(
                    PredictionRun(**_run(version_id, ids[3], created, name)), [_row(ids[3], 0)]
                )
            )
        write(group, **options)

    monkeypatch.setattr(writer, "_write", write_and_queue)
    writer.store_now(
        PredictionRun(**_run(version_id, ids[4], created, name)), [_row(ids[4], 0)]
    ).result()
    queued[0].result(timeout=30)
    assert "notify_all" in wakes
    writer.close()
    _remove(engine, ids, name)


def test_a_lone_write_never_waits_for_another_connections_write_lock(run_store: RunStore) -> None:
    """On SQLite, while another connection holds the write lock (another process of ``hpinn
    serve --workers N``, a job), ``store_now`` returns at once with the run handed to the
    writer thread — its caller, the event loop, does not wait for the busy timeout — and the
    thread stores it once the lock is released; the writer keeps its connection, and the next
    lone run is written by its caller again."""
    engine, _, version_id, writer = run_store
    if engine.dialect.name != "sqlite":
        pytest.skip("a lone request writes its own run on SQLite only")
    created = datetime(2026, 12, 17, 12, 30, 0, tzinfo=UTC)
    name = f"dbapi-locked-{uuid.uuid4().hex[:8]}"
    ids = [str(uuid.uuid4()) for _ in range(3)]
    writer.store_now(
        PredictionRun(**_run(version_id, ids[0], created, name)), [_row(ids[0], 0)]
    ).result()
    held, inline = writer._held, writer.inline_commits
    assert held is not None
    other = sqlite3.connect(str(engine.url.database), isolation_level=None)
    other.execute("BEGIN IMMEDIATE")  # the write lock, held by another connection
    returned = threading.Event()
    handed: list[Any] = []

    def lone() -> None:
        handed.append(
            writer.store_now(
                PredictionRun(**_run(version_id, ids[1], created, name)), [_row(ids[1], 0)]
            )
        )
        returned.set()

    caller = threading.Thread(target=lone, daemon=True)
    caller.start()
    try:
        # a caller that waited for the lock would return after the 30 s busy timeout, failing
        assert returned.wait(20), "the lone write waited for another connection's lock"
        assert not handed[0].done()  # the thread has it, waiting for the lock
        assert writer.locked_handovers == 1 and writer.inline_commits == inline
    finally:
        other.execute("COMMIT")
        other.close()
    handed[0].result(timeout=60)
    assert writer._held is held  # a lock is no failure of the connection
    writer.store_now(
        PredictionRun(**_run(version_id, ids[2], created, name)), [_row(ids[2], 0)]
    ).result()
    assert writer.inline_commits == inline + 1
    writer.close()
    with engine.connect() as c:
        stored = c.execute(
            text("SELECT count(*) FROM prediction_runs WHERE model_name = :n"), {"n": name}
        ).scalar()
    _remove(engine, ids, name)
    assert stored == 3

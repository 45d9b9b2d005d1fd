"""The start-up lock serialises start-ups across processes on a SQLite file, and two
processes migrating the same fresh SQLite file at once both succeed (the race that stopped
``hpinn serve --workers 2``)."""

from __future__ import annotations

import multiprocessing as mp
import time
from pathlib import Path

from sqlalchemy import create_engine, inspect

from app.core.startup_lock import sqlite_lock_path, startup_lock


def _hold(url: str, log: str, hold_s: float) -> None:
    engine = create_engine(url)
    with startup_lock(engine):
        with open(log, "a") as out:
            out.write(f"in {time.monotonic()}\n")
        time.sleep(hold_s)
        with open(log, "a") as out:
            out.write(f"out {time.monotonic()}\n")
    engine.dispose()


def _migrate(url: str) -> None:
    from app.core.migrate import upgrade

    engine = create_engine(url)
    with startup_lock(engine):
        upgrade(engine)
    engine.dispose()


def test_lock_path_only_for_sqlite_files(tmp_path: Path) -> None:
    db = tmp_path / "hpinn.db"
    assert sqlite_lock_path(create_engine(f"sqlite:///{db}")) == tmp_path / "hpinn.db.startup-lock"
    assert sqlite_lock_path(create_engine("sqlite://")) is None
    assert sqlite_lock_path(create_engine("sqlite:///:memory:")) is None


def test_two_processes_hold_the_lock_one_after_the_other(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'hpinn.db'}"
    log = tmp_path / "log.txt"
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_hold, args=(url, str(log), 0.5)) for _ in range(2)]
    for proc in procs:
        proc.start()
    for proc in procs:
        proc.join(60)
        assert proc.exitcode == 0
    events = [line.split() for line in log.read_text().splitlines()]
    assert [kind for kind, _ in events] == ["in", "out", "in", "out"]  # never interleaved
    assert float(events[2][1]) >= float(events[1][1])


def test_two_processes_migrate_one_fresh_file(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'hpinn.db'}"
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_migrate, args=(url,)) for _ in range(3)]
    for proc in procs:
        proc.start()
    for proc in procs:
        proc.join(120)
        assert proc.exitcode == 0
    tables = set(inspect(create_engine(url)).get_table_names())
    assert {"api_keys", "alembic_version"} <= tables

"""Helpers shared by the dataset, job, restart and worker tests (no tests in here).

* :func:`dataset_table` / :func:`write_test_dataset`: a small, valid long-form dataset
  (conventions §4) with motor forces, written with hpinn.data so that it round-trips.
* :func:`fresh_database`: a migrated, empty database on SQLite (a temp file) or PostgreSQL (a
  uniquely named database created on the server of ``HPINN_TEST_POSTGRES_URL`` and dropped
  afterwards), for tests of the service functions below the HTTP layer.
* :func:`insert_dataset` / :func:`insert_job`: rows for those tests.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session, sessionmaker

from app.core.db import make_engine, make_session_factory, session_scope, utcnow
from app.core.migrate import upgrade
from app.datasets.models import Dataset
from app.jobs.models import JobStatus, TrainingJob
from hpinn.data import DatasetMeta, write_dataset
from hpinn.physics.config import load_material, load_shovel

POSTGRES_URL = os.environ.get(
    "HPINN_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test"
)
BACKENDS = ("sqlite", pytest.param("postgresql", marks=pytest.mark.postgres))


def dataset_table(
    *, n_cycles: int = 6, n_samples: int = 40, dt: float = 0.1, seed: int = 0
) -> dict[str, Any]:
    """Columns of a small dataset: smooth joint paths and made-up but finite motor forces."""
    rng = np.random.default_rng(seed)
    cols: dict[str, list[Any]] = {
        k: [] for k in ("cycle_id", "t", "psi", "r", "depth", "hoist_force", "crowd_force")
    }
    for c in range(n_cycles):
        t = np.arange(n_samples) * dt
        s = t / t[-1]
        cols["cycle_id"] += [f"cycle-{c}"] * n_samples
        cols["t"] += list(t)
        cols["psi"] += list(0.2 + 0.6 * s + 0.01 * rng.standard_normal())
        cols["r"] += list(9.5 + 2.0 * s)
        cols["depth"] += list(np.clip(1.5 * np.sin(np.pi * s), 0.0, None))
        cols["hoist_force"] += list(1.2e6 + 3e5 * s + 1e4 * rng.standard_normal(n_samples))
        cols["crowd_force"] += list(4e5 - 1e5 * s + 1e4 * rng.standard_normal(n_samples))
    return {k: (v if k == "cycle_id" else np.asarray(v, dtype=np.float64)) for k, v in cols.items()}


def dataset_meta(dt: float = 0.1) -> DatasetMeta:
    return DatasetMeta(shovel=load_shovel("wk55"), material=load_material("ore"), dt=dt)


def write_test_dataset(path: Path, **table_args: Any) -> Path:
    """Write :func:`dataset_table` to ``path`` (.parquet, or .csv plus its .meta.json)."""
    return write_dataset(dataset_table(**table_args), path, dataset_meta())


@contextmanager
def fresh_database(backend: str, tmp_path: Path) -> Iterator[sessionmaker[Session]]:
    """A migrated empty database of ``backend`` ("sqlite" or "postgresql")."""
    if backend == "sqlite":
        engine = make_engine(f"sqlite:///{tmp_path / 'jobs.db'}")
        try:
            upgrade(engine)
            yield make_session_factory(engine)
        finally:
            engine.dispose()
        return
    maintenance = make_url(POSTGRES_URL)
    admin = create_engine(maintenance, isolation_level="AUTOCOMMIT")
    name = f"hpinn_f_{uuid.uuid4().hex[:12]}"
    try:
        with admin.connect() as conn:
            conn.execute(text(f'CREATE DATABASE "{name}"'))
    except OperationalError as exc:
        admin.dispose()
        if os.environ.get("CI") == "true":
            pytest.fail(f"PostgreSQL unreachable at {POSTGRES_URL}: {exc}")
        pytest.skip(f"PostgreSQL unreachable at {POSTGRES_URL}")
    engine = make_engine(maintenance.set(database=name).render_as_string(hide_password=False))
    try:
        upgrade(engine)
        yield make_session_factory(engine)
    finally:
        engine.dispose()
        with admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()


def insert_dataset(factory: sessionmaker[Session]) -> str:
    """A dataset row (no file behind it: enough for queue tests); returns its id."""
    dataset_id = str(uuid.uuid4())
    with session_scope(factory) as session:
        session.add(
            Dataset(
                id=dataset_id,
                name="queue-test",
                format="parquet",
                fingerprint=uuid.uuid4().hex + uuid.uuid4().hex,
                path=f"datasets/{dataset_id}/data.parquet",
                size_bytes=1,
                n_cycles=1,
                n_samples=3,
                dt=0.1,
                columns=["t", "psi", "r", "depth"],
                shovel_name="wk55",
                material_name="ore",
                meta={},
                created_at=utcnow(),
                created_by=None,
            )
        )
    return dataset_id


def insert_job(
    factory: sessionmaker[Session],
    dataset_id: str,
    *,
    status: JobStatus = JobStatus.QUEUED,
    created_at: datetime | None = None,
    **columns: Any,
) -> str:
    """A job row with the given ``status`` and column values; returns its id."""
    job_id = str(uuid.uuid4())
    values: dict[str, Any] = {
        "id": job_id,
        "status": status.value,
        "dataset_id": dataset_id,
        "model_kind": "analytical",
        "hyperparameters": {},
        "created_at": created_at or utcnow(),
        "attempts": 0,
        "cancel_requested": False,
    }
    values.update(columns)
    with session_scope(factory) as session:
        session.add(TrainingJob(**values))
    return job_id


def job_row(factory: sessionmaker[Session], job_id: str) -> TrainingJob:
    with session_scope(factory) as session:
        job = session.get(TrainingJob, job_id)
        assert job is not None
        session.expunge(job)
        return job

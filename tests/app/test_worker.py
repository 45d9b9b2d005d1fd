"""The database job queue and the stand-alone worker.

* claiming takes the oldest queued job, records the owner and counts the attempt;
* many concurrent claimers never take the same job (PostgreSQL: FOR UPDATE SKIP LOCKED; SQLite:
  one atomic UPDATE ... RETURNING), and together they take every job;
* heartbeats are fenced by the owner token and report cancellation requests;
* ``run_worker`` in its own process trains a real (tiny, analytical) job to ``succeeded``,
  registers the model version without moving any alias, and stops cleanly on SIGTERM.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import threading
import time
from datetime import timedelta
from pathlib import Path

import pytest
from sqlalchemy import select

from app.core.db import session_scope, utcnow
from app.core.settings import Settings
from app.datasets.models import Dataset
from app.jobs import fenced, queue
from app.jobs.models import JobStatus
from app.registry.models import ModelAlias, ModelVersion
from tests.app.test_jobs_support import (
    BACKENDS,
    fresh_database,
    insert_dataset,
    insert_job,
    job_row,
    write_test_dataset,
)


def _owner(name: str) -> queue.JobOwner:
    return queue.JobOwner(host=f"host-{name}", pid=10_000, token=f"token-{name}")


@pytest.mark.parametrize("backend", BACKENDS)
def test_claim_takes_the_oldest_queued_job_and_records_the_owner(
    backend: str, tmp_path: Path
) -> None:
    with fresh_database(backend, tmp_path) as factory:
        dataset = insert_dataset(factory)
        now = utcnow()
        newer = insert_job(factory, dataset, created_at=now)
        older = insert_job(factory, dataset, created_at=now - timedelta(seconds=5))
        insert_job(factory, dataset, status=JobStatus.CANCELLED, created_at=now - timedelta(1))
        owner = _owner("a")
        claimed = []
        for _ in range(3):
            with session_scope(factory) as session:
                job = queue.claim_next_job(session=session, owner=owner)
                claimed.append(None if job is None else job.id)
        assert claimed == [older, newer, None]
        row = job_row(factory, older)
        assert row.status == JobStatus.RUNNING.value
        assert (row.owner_host, row.owner_pid, row.owner_token) == ("host-a", 10_000, "token-a")
        assert row.attempts == 1
        assert row.started_at is not None and row.heartbeat_at is not None


@pytest.mark.parametrize("backend", BACKENDS)
def test_concurrent_claimers_never_take_the_same_job(backend: str, tmp_path: Path) -> None:
    n_jobs, n_claimers = 30, 4
    with fresh_database(backend, tmp_path) as factory:
        dataset = insert_dataset(factory)
        job_ids = {insert_job(factory, dataset) for _ in range(n_jobs)}
        taken: dict[str, list[str]] = {str(i): [] for i in range(n_claimers)}
        errors: list[BaseException] = []
        barrier = threading.Barrier(n_claimers)

        def claimer(name: str) -> None:
            owner = _owner(name)
            try:
                barrier.wait()
                misses = 0
                while misses < 3:  # a miss can be a lost race; three in a row: queue empty
                    with session_scope(factory) as session:
                        job = queue.claim_next_job(session=session, owner=owner)
                        got = None if job is None else job.id
                    if got is None:
                        misses += 1
                    else:
                        misses = 0
                        taken[name].append(got)
            except BaseException as exc:
                errors.append(exc)

        threads = [threading.Thread(target=claimer, args=(n,)) for n in taken]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=60)
        assert not errors, errors
        every = [j for ids in taken.values() for j in ids]
        assert len(every) == len(set(every)), "a job was claimed twice"
        assert set(every) == job_ids
        for name, ids in taken.items():  # the row names the claimer that got it
            for job_id in ids:
                row = job_row(factory, job_id)
                assert row.owner_token == f"token-{name}" and row.attempts == 1


@pytest.mark.parametrize("backend", BACKENDS)
def test_heartbeat_is_fenced_by_owner_and_reports_cancel_requests(
    backend: str, tmp_path: Path
) -> None:
    with fresh_database(backend, tmp_path) as factory:
        dataset = insert_dataset(factory)
        old = utcnow() - timedelta(minutes=5)
        mine = insert_job(
            factory,
            dataset,
            status=JobStatus.RUNNING,
            owner_token="token-a",
            heartbeat_at=old,
            owner_host="host-a",
            owner_pid=1,
            attempts=1,
        )
        cancelled = insert_job(
            factory,
            dataset,
            status=JobStatus.RUNNING,
            owner_token="token-a",
            heartbeat_at=old,
            owner_host="host-a",
            owner_pid=1,
            attempts=1,
            cancel_requested=True,
        )
        theirs = insert_job(
            factory,
            dataset,
            status=JobStatus.RUNNING,
            owner_token="token-b",
            heartbeat_at=old,
            owner_host="host-b",
            owner_pid=1,
            attempts=1,
        )
        with session_scope(factory) as session:
            asked = queue.heartbeat(
                session=session, owner=_owner("a"), job_ids=[mine, cancelled, theirs]
            )
        assert asked == {cancelled}
        assert job_row(factory, mine).heartbeat_at > old  # type: ignore[operator]
        assert job_row(factory, theirs).heartbeat_at == old
        # a fenced-off writer cannot finish someone else's job
        with session_scope(factory) as session:
            assert not fenced.finish_job(
                session=session, job_id=theirs, token="token-a", status=JobStatus.SUCCEEDED
            )
        assert job_row(factory, theirs).status == JobStatus.RUNNING.value


def _worker_main(settings: Settings) -> None:
    from app.jobs.runtime import RuntimeOptions
    from app.jobs.worker import run_worker

    run_worker(settings, options=RuntimeOptions(heartbeat_interval_s=0.5))


@pytest.mark.slow
def test_worker_process_trains_a_job_and_stops_on_sigterm(tmp_path: Path) -> None:
    """`hpinn worker` end to end on SQLite: a queued analytical job on a real dataset file is
    claimed by the worker process, trained in its spawned child, registered as a new model
    version (no alias moved) and marked succeeded; SIGTERM then stops the worker."""
    settings = Settings(
        data_dir=tmp_path / "var",
        database_url=f"sqlite:///{tmp_path / 'jobs.db'}",  # the file fresh_database makes
        job_executor="worker",
        job_poll_interval_s=0.2,
        default_checkpoint=None,
    )
    with fresh_database("sqlite", tmp_path) as factory:
        data_file = write_test_dataset(
            settings.data_dir / "datasets" / "d1" / "data.parquet", n_cycles=5
        )
        dataset_id = insert_dataset(factory)
        with session_scope(factory) as session:
            row = session.get(Dataset, dataset_id)
            assert row is not None
            row.path = data_file.relative_to(settings.data_dir).as_posix()
        job_id = insert_job(factory, dataset_id, model_kind="analytical", model_name="worker-test")

        context = multiprocessing.get_context("spawn")
        worker = context.Process(target=_worker_main, args=(settings,))
        worker.start()
        try:
            deadline = time.monotonic() + 90
            while time.monotonic() < deadline:
                row_now = job_row(factory, job_id)
                if JobStatus(row_now.status).is_final:
                    break
                time.sleep(0.3)
            final = job_row(factory, job_id)
            assert final.status == JobStatus.SUCCEEDED.value, final.error
            assert final.attempts == 1 and final.error is None
            assert final.result_model_name == "worker-test"
            assert final.result_model_version == f"job-{job_id}"
            with session_scope(factory) as session:
                version = session.scalars(
                    select(ModelVersion).where(ModelVersion.version == f"job-{job_id}")
                ).one()
                assert version.sha256 == final.result_sha256
                assert version.source == f"training-job:{job_id}"
                assert (settings.data_dir / version.storage_path / "manifest.json").is_file()
                assert session.scalars(select(ModelAlias)).all() == []  # nothing promoted
        finally:
            if worker.pid is not None and worker.is_alive():
                os.kill(worker.pid, signal.SIGTERM)
            worker.join(timeout=30)
            if worker.is_alive():
                worker.kill()
        assert worker.exitcode == 0

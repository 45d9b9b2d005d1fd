"""The task engine on PostgreSQL (procrastinate, :mod:`app.jobs.engine`): the task is deferred
in the transaction of the job row, cancel reaches procrastinate, the task claims exactly its
job row (the restart policy first when a stalled attempt left it running), the periodic sweep
retries the tasks of silent workers only, and a worker polling only every 30 s picks a job up
within a second or two, woken by LISTEN/NOTIFY."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import multiprocessing
import os
import signal
import threading
import time
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import attr
import pytest
from croniter import croniter
from procrastinate.job_context import JobContext
from procrastinate.jobs import Job
from sqlalchemy import text
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session, sessionmaker

from app.core.db import session_scope
from app.core.settings import Settings
from app.datasets.models import Dataset
from app.jobs import engine, service
from app.jobs.models import JobStatus, TrainingJob
from app.jobs.queue import JobOwner
from tests.app.test_jobs_support import (
    fresh_database,
    insert_dataset,
    insert_job,
    job_row,
    write_test_dataset,
)

pytestmark = pytest.mark.postgres


def _settings(factory: sessionmaker[Session], tmp_path: Path, **extra: Any) -> Settings:
    url = factory.kw["bind"].url.render_as_string(hide_password=False)
    return Settings(
        database_url=url,
        data_dir=tmp_path / "data",
        job_executor="worker",
        default_checkpoint=None,
        **extra,
    )


@pytest.fixture
def engine_db(tmp_path: Path) -> Iterator[tuple[sessionmaker[Session], Settings]]:
    with fresh_database("postgresql", tmp_path) as factory:
        settings = _settings(factory, tmp_path)
        assert engine.configure(factory, settings)
        yield factory, settings


def _submit(session: Session, dataset_id: str) -> str:
    job = service.submit_job(
        session=session,
        dataset_id=dataset_id,
        model_kind="hpinn",
        hyperparameters={"epochs": 1},
        model_name=None,
        promote_to=None,
        created_by=None,
    )
    return job.id


def _tasks(factory: sessionmaker[Session]) -> list[Any]:
    with factory() as session:
        return list(
            session.execute(
                text(
                    "SELECT task_name, queueing_lock, args->>'job_id' AS job, status::text, "
                    "abort_requested FROM procrastinate_jobs WHERE task_name = :t ORDER BY id"
                ),
                {"t": engine.TRAIN_TASK},
            )
        )


def test_the_task_commits_and_rolls_back_with_the_job_row(
    engine_db: tuple[sessionmaker[Session], Settings],
) -> None:
    factory, _ = engine_db
    dataset_id = insert_dataset(factory)
    with factory() as session:
        _submit(session, dataset_id)
        session.rollback()
    assert _tasks(factory) == []
    with session_scope(factory) as session:
        job_id = _submit(session, dataset_id)
    assert [tuple(t) for t in _tasks(factory)] == [
        (engine.TRAIN_TASK, job_id, job_id, "todo", False)
    ]
    with session_scope(factory) as session:  # a second defer of the same job: still one,
        engine.defer_job(session, job_id)  # and the rest of the transaction commits
        row = session.get(TrainingJob, job_id)
        assert row is not None
        row.error = "still committed"
    assert len(_tasks(factory)) == 1
    assert job_row(factory, job_id).error == "still committed"


def test_cancel_cancels_a_queued_task_and_aborts_a_running_one(
    engine_db: tuple[sessionmaker[Session], Settings],
) -> None:
    factory, _ = engine_db
    dataset_id = insert_dataset(factory)
    with session_scope(factory) as session:
        queued, running = _submit(session, dataset_id), _submit(session, dataset_id)
    with session_scope(factory) as session:  # as if a worker had taken the second one
        session.execute(
            text("UPDATE procrastinate_jobs SET status = 'doing' WHERE queueing_lock = :j"),
            {"j": running},
        )
        session.execute(
            text("UPDATE training_jobs SET status = 'running' WHERE id = :j"), {"j": running}
        )
    with session_scope(factory) as session:
        assert service.cancel_job(session=session, job_id=queued).immediate
        assert not service.cancel_job(session=session, job_id=running).immediate
    states = {t.job: t for t in _tasks(factory)}
    assert states[queued].status == "cancelled"  # no worker will take it
    assert (states[running].status, states[running].abort_requested) == ("doing", True)
    assert job_row(factory, running).cancel_requested


def test_the_task_claims_its_row_and_applies_the_restart_policy_to_a_stalled_attempt(
    tmp_path: Path,
) -> None:
    with fresh_database("postgresql", tmp_path) as factory:
        dataset_id = insert_dataset(factory)
        me = JobOwner(host="host-new", pid=2, token="token-new")
        fresh = insert_job(factory, dataset_id)
        stalled = insert_job(
            factory,
            dataset_id,
            status=JobStatus.RUNNING,
            attempts=1,
            owner_host="host-old",
            owner_pid=1,
            owner_token="token-old",
        )
        spent = insert_job(factory, dataset_id, status=JobStatus.RUNNING, attempts=2)
        done = insert_job(factory, dataset_id, status=JobStatus.CANCELLED)
        with session_scope(factory) as session:
            claimed = [engine.claim_job(session, j, me) for j in (fresh, stalled, spent, done)]
            got = [None if j is None else (j.id, j.attempts, j.owner_token) for j in claimed]
        assert got == [(fresh, 1, "token-new"), (stalled, 2, "token-new"), None, None]
        assert job_row(factory, stalled).status == JobStatus.RUNNING.value
        assert "host-old:1" in (job_row(factory, stalled).error or "")
        failed = job_row(factory, spent)
        assert failed.status == JobStatus.FAILED.value and "2 of 2" in (failed.error or "")
        assert job_row(factory, done).status == JobStatus.CANCELLED.value


def test_a_worker_polling_every_30_s_picks_a_job_up_on_notify(
    engine_db: tuple[sessionmaker[Session], Settings],
) -> None:
    factory, settings = engine_db
    dataset_id = insert_dataset(factory)  # no file behind it: the child fails fast
    supervisor = engine.Supervisor(settings=settings, factory=factory)
    options = engine.worker_options(settings, supervisor) | {
        "fetch_job_polling_interval": 30.0,
        "install_signal_handlers": False,
    }
    loop = asyncio.new_event_loop()
    listening = threading.Event()

    async def run() -> None:
        with engine.tasks.replace_connector(engine.connector_for(settings)) as app:
            async with app.open_async():
                listening.set()
                with contextlib.suppress(asyncio.CancelledError):  # how the test stops it
                    await app.run_worker_async(**options)

    worker = loop.create_task(run())
    thread = threading.Thread(target=loop.run_until_complete, args=(worker,), daemon=True)
    thread.start()
    try:
        assert listening.wait(20)
        deadline = time.monotonic() + 20
        while True:  # the worker listens once its LISTEN shows in pg_stat_activity
            with factory() as session:
                n = session.scalar(
                    text(
                        "SELECT count(*) FROM pg_stat_activity WHERE datname = "
                        "current_database() AND query ILIKE 'LISTEN%procrastinate%'"
                    )
                )
            if n:
                break
            assert time.monotonic() < deadline, "the worker never listened"
            time.sleep(0.1)
        time.sleep(0.5)  # past the first fetch
        with session_scope(factory) as session:
            job_id = _submit(session, dataset_id)
        submitted = time.monotonic()
        while True:
            with factory() as session:
                row = session.get(TrainingJob, job_id)
                assert row is not None
                status, attempts = row.status, row.attempts
            if status != JobStatus.QUEUED.value:
                break
            assert time.monotonic() - submitted < 5.0, "not picked up within 5 s (poll: 30 s)"
            time.sleep(0.02)
        assert attempts == 1
        deadline = time.monotonic() + 60
        while (row := job_row(factory, job_id)).status == JobStatus.RUNNING.value:
            assert time.monotonic() < deadline, "the child never settled its job"
            time.sleep(0.2)
        assert row.status == JobStatus.FAILED.value, row.error  # the dataset file is missing
        assert "dataset" in (row.error or "").lower() or "no such file" in (row.error or "").lower()
        deadline = time.monotonic() + 10
        while (done := [t.status for t in _tasks(factory)]) != ["succeeded"]:
            assert time.monotonic() < deadline, done  # the task ends; the job record is ours
            time.sleep(0.1)
    finally:
        loop.call_soon_threadsafe(worker.cancel)
        thread.join(timeout=30)
        loop.close()


def test_retry_stalled_requeues_only_the_tasks_of_silent_workers(
    engine_db: tuple[sessionmaker[Session], Settings],
) -> None:
    factory, settings = engine_db
    dataset_id = insert_dataset(factory)
    with session_scope(factory) as session:
        silent_job, live_job = _submit(session, dataset_id), _submit(session, dataset_id)
    with session_scope(factory) as session:  # both taken by a worker; one worker went silent
        for job_id, beat in ((silent_job, "1 hour"), (live_job, "0 seconds")):
            worker_id = session.scalar(
                text(
                    "INSERT INTO procrastinate_workers (last_heartbeat) "
                    "VALUES (now() - CAST(:beat AS interval)) RETURNING id"
                ),
                {"beat": beat},
            )
            session.execute(
                text(
                    "UPDATE procrastinate_jobs SET status = 'doing', worker_id = :w "
                    "WHERE queueing_lock = :j"
                ),
                {"w": worker_id, "j": job_id},
            )

    async def sweep() -> int:
        with engine.tasks.replace_connector(engine.connector_for(settings)) as app:
            async with app.open_async():
                context = JobContext(
                    app=app,
                    job=Job(queue=engine.QUEUE, lock=None, queueing_lock=None, task_name="t"),
                    start_timestamp=0.0,
                    abort_reason=lambda: None,
                    additional_context={"hpinn": engine.Supervisor(settings, factory)},
                )
                return int(await engine.retry_stalled.func(context, 0))

    assert asyncio.run(sweep()) == 1
    states = {t.job: t.status for t in _tasks(factory)}
    assert states == {silent_job: "todo", live_job: "doing"}  # a free worker takes it again


def _engine_worker_main(settings: Settings) -> None:
    from app.jobs.worker import run_worker

    run_worker(settings)


@pytest.mark.slow
def test_sigterm_of_a_procrastinate_worker_requeues_its_job_and_the_next_worker_resumes_it(
    engine_db: tuple[sessionmaker[Session], Settings],
) -> None:
    """`hpinn worker` on the task engine, end to end: SIGTERM in the middle of a job stops the
    child (it saves its state), the job goes back to ``queued`` without using an attempt and
    its task is deferred again; a fresh worker resumes it from the saved epoch to success."""
    factory, settings = engine_db
    data_file = write_test_dataset(settings.data_dir / "datasets" / "d1" / "data.parquet")
    dataset_id = insert_dataset(factory)
    with session_scope(factory) as session:
        row = session.get(Dataset, dataset_id)
        assert row is not None
        row.path = data_file.relative_to(settings.data_dir).as_posix()
        job = service.submit_job(
            session=session,
            dataset_id=dataset_id,
            model_kind="hpinn",
            hyperparameters={
                "epochs": 300,
                "patience": 300,
                "batch_size": 3,
                "model": {"hidden": 8},
            },
            model_name="engine-sigterm",
            promote_to=None,
            created_by=None,
        )
        job_id = job.id
    context = multiprocessing.get_context("spawn")

    def wait_for(check: Any, what: str, timeout: float = 120) -> TrainingJob:
        deadline = time.monotonic() + timeout
        while not check(now := job_row(factory, job_id)):
            assert time.monotonic() < deadline, f"{what}: {now.status} {now.progress} {now.error}"
            time.sleep(0.2)
        return now

    first = context.Process(target=_engine_worker_main, args=(settings,))
    first.start()
    try:
        before = wait_for(
            lambda j: j.status == "running" and (j.progress or {}).get("epoch", 0) >= 2,
            "never reached epoch 2",
        )
        assert first.pid is not None
        os.kill(first.pid, signal.SIGTERM)
        first.join(timeout=60)
        assert first.exitcode == 0
    finally:
        if first.is_alive():
            first.kill()
    requeued = job_row(factory, job_id)
    assert requeued.status == JobStatus.QUEUED.value, requeued.error
    assert requeued.attempts == 0  # a shutdown uses no attempt
    assert [t.status for t in _tasks(factory)] == ["succeeded", "todo"]  # deferred again
    second = context.Process(target=_engine_worker_main, args=(settings,))
    second.start()
    try:
        final = wait_for(lambda j: JobStatus(j.status).is_final, "never finished", timeout=240)
        assert final.status == JobStatus.SUCCEEDED.value, final.error
        assert final.attempts == 1
        history = [h["epoch"] for h in (final.progress or {})["history"]]
        assert history == list(range(1, len(history) + 1))  # resumed: every epoch once
        assert len(history) > before.progress["epoch"]  # type: ignore[index]
    finally:
        if second.pid is not None and second.is_alive():
            os.kill(second.pid, signal.SIGTERM)
        second.join(timeout=60)
        if second.is_alive():
            second.kill()


def test_the_periodic_tasks_run_every_10_s_and_hourly() -> None:
    """The stalled sweep's cadence bounds how long a dead worker's job waits (cron's seconds
    field is the last of six for croniter: an easy one to get wrong)."""
    start = datetime(2026, 12, 16, 20, 13, 3, tzinfo=UTC)
    gaps = {}
    for (name, _), periodic in engine.tasks.periodic_registry.periodic_tasks.items():
        it = croniter(periodic.cron, start)
        ticks = [it.get_next(datetime) for _ in range(4)]
        gaps[name] = {(b - a).total_seconds() for a, b in itertools.pairwise(ticks)}
    assert gaps == {"hpinn.retry_stalled": {10.0}, "hpinn.prune_outputs": {3600.0}}


def test_the_task_is_retried_with_backoff_for_database_faults_only() -> None:
    strategy = engine.train.retry_strategy
    assert strategy is not None
    job = Job(queue=engine.QUEUE, lock=None, queueing_lock=None, task_name=engine.TRAIN_TASK)
    fault = OperationalError("SELECT 1", {}, Exception("server closed the connection"))
    waits = []
    for n in range(3):
        before = datetime.now(UTC)
        decision = strategy.get_retry_decision(exception=fault, job=attr.evolve(job, attempts=n))
        assert decision is not None and decision.retry_at is not None
        waits.append(round((decision.retry_at - before).total_seconds()))
    assert waits == [2, 4, 8]  # exponential backoff
    for not_infra in (ValueError("bad hyper-parameters"), LookupError("dataset gone")):
        assert strategy.get_retry_decision(exception=not_infra, job=job) is None
    assert strategy.get_retry_decision(exception=fault, job=attr.evolve(job, attempts=6)) is None

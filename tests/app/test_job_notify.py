"""LISTEN/NOTIFY job pick-up on PostgreSQL: a worker runtime polling only every 30 s claims a
job within a second or two of its submission, woken by the NOTIFY of the submitting
transaction."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from sqlalchemy import text

from app.core.db import session_scope
from app.core.settings import Settings
from app.jobs import service
from app.jobs.models import JobStatus, TrainingJob
from app.jobs.notify import NotifiedJobRuntime
from tests.app.test_jobs_support import fresh_database, insert_dataset

pytestmark = pytest.mark.postgres


def test_a_queued_job_is_claimed_on_notify_long_before_the_next_poll(tmp_path: Path) -> None:
    with fresh_database("postgresql", tmp_path) as factory:
        url = factory.kw["bind"].url.render_as_string(hide_password=False)
        settings = Settings(
            database_url=url,
            data_dir=tmp_path / "data",
            job_poll_interval_s=30.0,
            default_checkpoint=None,
        )
        runtime = NotifiedJobRuntime(settings, factory)
        dataset_id = insert_dataset(factory)
        runtime.start()
        try:
            deadline = time.monotonic() + 20
            while True:  # the listener is connected once its LISTEN shows in pg_stat_activity
                with factory() as session:
                    listening = session.scalar(
                        text(
                            "SELECT count(*) FROM pg_stat_activity WHERE datname = "
                            "current_database() AND query ILIKE 'LISTEN hpinn_jobs%'"
                        )
                    )
                if listening:
                    break
                assert time.monotonic() < deadline, "the runtime never listened"
                time.sleep(0.1)
            time.sleep(0.5)  # past the poll the listener's connection triggered
            with session_scope(factory) as session:
                job = service.submit_job(
                    session=session,
                    dataset_id=dataset_id,
                    model_kind="hpinn",
                    hyperparameters={"epochs": 1},
                    model_name=None,
                    promote_to=None,
                    created_by=None,
                )
                job_id = job.id
            submitted = time.monotonic()
            while True:
                with factory() as session:
                    row = session.get(TrainingJob, job_id)
                    assert row is not None
                    status = row.status
                if status != JobStatus.QUEUED.value:
                    break
                assert time.monotonic() - submitted < 5.0, "not claimed within 5 s (poll: 30 s)"
                time.sleep(0.02)
            assert time.monotonic() - submitted < 5.0
        finally:
            runtime.stop()

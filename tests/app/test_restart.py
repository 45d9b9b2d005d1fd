"""Restart safety: a job is never left ``running`` without a live owner.

Policy (docs/service.md): a running job whose owner is dead is requeued if it has used fewer
than 2 attempts, else failed with the reason; a job whose cancellation was asked ends
cancelled. An owner is dead when it is on this host and its pid is gone (or is this very pid
with another token: a restarted container is PID 1 again), or when its heartbeat is stale.
A clean shutdown stops the children (they save their state), requeues their jobs without
using an attempt, and the next start resumes them.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
import uuid
from datetime import timedelta
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app.core.db import make_engine, make_session_factory, utcnow
from app.core.settings import Settings
from app.jobs import queue
from app.jobs.models import JobStatus
from app.main import create_app
from app.registry.runtime import ModelCache
from tests.app.conftest import MakeClient
from tests.app.test_jobs_support import (
    BACKENDS,
    fresh_database,
    insert_dataset,
    insert_job,
    job_row,
    write_test_dataset,
)

HOST = socket.gethostname()


def _dead_pid() -> int:
    """The pid of a process that has exited (and been reaped)."""
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def _running(**columns: Any) -> dict[str, Any]:
    base: dict[str, Any] = {
        "status": JobStatus.RUNNING,
        "owner_host": HOST,
        "owner_pid": _dead_pid(),
        "owner_token": "old-token",
        "heartbeat_at": utcnow(),
        "started_at": utcnow(),
        "attempts": 1,
    }
    return base | columns


@pytest.mark.parametrize("backend", BACKENDS)
def test_recovery_applies_the_policy_to_dead_owners_only(backend: str, tmp_path: Path) -> None:
    with fresh_database(backend, tmp_path) as factory:
        ds = insert_dataset(factory)
        stale = utcnow() - timedelta(minutes=10)
        me = queue.JobOwner.current()
        jobs = {
            "dead_first": insert_job(factory, ds, **_running(attempts=1)),
            "dead_second": insert_job(factory, ds, **_running(attempts=2)),
            "dead_cancel": insert_job(factory, ds, **_running(cancel_requested=True)),
            "same_pid_old_token": insert_job(factory, ds, **_running(owner_pid=os.getpid())),
            "mine": insert_job(factory, ds, **_running(owner_pid=me.pid, owner_token=me.token)),
            "remote_fresh": insert_job(factory, ds, **_running(owner_host="elsewhere")),
            "remote_stale": insert_job(
                factory, ds, **_running(owner_host="elsewhere", heartbeat_at=stale)
            ),
            "no_owner": insert_job(factory, ds, **_running(owner_host=None, owner_pid=None)),
            "queued": insert_job(factory, ds),
        }
        report = queue.recover_interrupted_jobs(factory, owner=me)
        state = {k: job_row(factory, v) for k, v in jobs.items()}

        assert sorted(report.requeued) == sorted(
            jobs[k] for k in ("dead_first", "same_pid_old_token", "remote_stale", "no_owner")
        )
        assert report.failed == [jobs["dead_second"]]
        assert report.cancelled == [jobs["dead_cancel"]]
        for key in ("dead_first", "same_pid_old_token", "remote_stale", "no_owner"):
            row = state[key]
            assert row.status == JobStatus.QUEUED.value, key
            assert row.owner_token is None and row.owner_pid is None
            assert row.error is not None and "interrupted by service restart" in row.error
        failed = state["dead_second"]
        assert failed.status == JobStatus.FAILED.value and failed.finished_at is not None
        assert failed.error is not None
        assert "interrupted by service restart" in failed.error and "2 of 2" in failed.error
        assert "is gone" in failed.error  # names why the owner was taken for dead
        assert state["dead_cancel"].status == JobStatus.CANCELLED.value
        for key in ("mine", "remote_fresh"):
            assert state[key].status == JobStatus.RUNNING.value, key
        assert state["queued"].status == JobStatus.QUEUED.value
        # a second sweep changes nothing
        assert queue.recover_interrupted_jobs(factory, owner=me).changed == 0


def _wait(client: TestClient, job_id: str, headers: dict[str, str], until: Any, timeout: float):
    deadline = time.monotonic() + timeout
    body: dict[str, Any] = {}
    while time.monotonic() < deadline:
        body = client.get(f"/v1/training-jobs/{job_id}", headers=headers).json()
        if until(body):
            return body
        time.sleep(0.25)
    raise AssertionError(f"job {job_id} did not get there in {timeout} s: {body}")


def _upload(client: TestClient, headers: dict[str, str], tmp_path: Path) -> str:
    path = write_test_dataset(tmp_path / "restart.parquet", seed=uuid.uuid4().int % 10_000)
    r = client.post(
        "/v1/datasets", headers=headers, files={"file": ("restart.parquet", path.read_bytes())}
    )
    assert r.status_code == 201, r.text
    return str(r.json()["id"])


@pytest.mark.slow
def test_app_start_recovers_jobs_left_running_by_a_dead_process(
    client: TestClient,
    settings: Settings,
    admin_headers: dict[str, str],
    make_client: MakeClient,
    tmp_path: Path,
) -> None:
    """Two jobs were 'running' under an API process that died: at the next start the one on
    its first attempt is requeued and then trained to the end; the one on its second attempt
    is failed with the reason. Neither stays running."""
    dataset_id = _upload(client, admin_headers, tmp_path)
    engine = make_engine(settings.database_url)
    factory = make_session_factory(engine)
    try:
        first = insert_job(factory, dataset_id, **_running(attempts=1))
        second = insert_job(factory, dataset_id, **_running(attempts=2))
    finally:
        engine.dispose()
    local = settings.model_copy(update={"job_executor": "local", "job_poll_interval_s": 0.2})
    restarted = make_client(local)

    failed = restarted.get(f"/v1/training-jobs/{second}", headers=admin_headers).json()
    assert failed["status"] == "failed"
    assert "interrupted by service restart" in failed["error"]
    done = _wait(
        restarted, first, admin_headers, lambda b: b["status"] not in ("queued", "running"), 90
    )
    assert done["status"] == "succeeded", done["error"]
    assert done["attempts"] == 2
    assert done["result"]["model_version"] == f"job-{first}"


@pytest.mark.slow
def test_shutdown_requeues_a_running_job_which_resumes_at_the_next_start(
    client: TestClient,
    settings: Settings,
    admin_headers: dict[str, str],
    model_cache: ModelCache,
    tmp_path: Path,
) -> None:
    dataset_id = _upload(client, admin_headers, tmp_path)
    local = settings.model_copy(update={"job_executor": "local", "job_poll_interval_s": 0.2})
    body = {
        "dataset_id": dataset_id,
        "model_kind": "hpinn",
        "hyperparameters": {"epochs": 400, "batch_size": 2, "patience": 400},
    }
    with TestClient(create_app(local, model_cache=model_cache)) as first_run:
        job_id = first_run.post("/v1/training-jobs", json=body, headers=admin_headers).json()["id"]
        before = _wait(
            first_run,
            job_id,
            admin_headers,
            lambda b: b["status"] == "running" and (b["progress"] or {}).get("epoch", 0) >= 2,
            120,
        )
    # the lifespan has ended: the child was stopped and the job requeued
    stopped = client.get(f"/v1/training-jobs/{job_id}", headers=admin_headers).json()
    assert stopped["status"] == "queued", stopped
    assert stopped["attempts"] == 0  # a clean shutdown does not use up an attempt
    assert "shutdown" in stopped["error"]
    with TestClient(create_app(local, model_cache=model_cache)) as second_run:
        resumed = _wait(
            second_run,
            job_id,
            admin_headers,
            lambda b: (
                b["status"] == "running"
                and b["progress"] is not None
                and b["progress"]["epoch"] > before["progress"]["epoch"]
            ),
            120,
        )
        assert resumed["attempts"] == 1
        r = second_run.post(f"/v1/training-jobs/{job_id}/cancel", headers=admin_headers)
        assert r.status_code == 202 and r.json()["cancel_requested"] is True
        final = _wait(second_run, job_id, admin_headers, lambda b: b["status"] != "running", 60)
    assert final["status"] == "cancelled", final
    assert final["result"] is None
    # the history runs through both attempts: every epoch once, in order
    history = [h["epoch"] for h in final["progress"]["history"]]
    assert history == list(range(1, final["progress"]["epoch"] + 1))
    assert len(history) > before["progress"]["epoch"]

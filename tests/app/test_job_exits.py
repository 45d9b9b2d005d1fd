"""A training child that dies: the reason names the signal and exit code; a child killed from
outside the job (SIGKILL of the out-of-memory killer, SIGTERM) is retried once from the saved
state, a crash (another signal, a non-zero exit code) fails the job at once."""

from __future__ import annotations

import signal
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from app.core.db import session_scope, utcnow
from app.core.settings import Settings
from app.jobs.models import JobStatus
from app.jobs.runtime import JobRuntime, _Child, describe_exit, is_external_cause
from tests.app.test_jobs_support import (
    BACKENDS,
    fresh_database,
    insert_dataset,
    insert_job,
    job_row,
)


@dataclass
class _Exited:
    """Stands for a child process that has already exited with ``exitcode``."""

    exitcode: int
    pid: int = 12345

    def join(self, timeout: float | None = None) -> None:
        return None

    def is_alive(self) -> bool:
        return False


def _runtime(factory: Any, tmp_path: Path) -> JobRuntime:
    settings = Settings(data_dir=tmp_path, job_executor="worker", _env_file=None)  # type: ignore[call-arg]
    return JobRuntime(settings, factory)


def _reap(runtime: JobRuntime, job_id: str, code: int) -> None:
    runtime._children[job_id] = _Child(process=_Exited(code))  # type: ignore[arg-type]
    runtime._reap()


def _mine(runtime: JobRuntime, attempts: int) -> dict[str, Any]:
    return {
        "status": JobStatus.RUNNING,
        "owner_host": runtime.owner.host,
        "owner_pid": runtime.owner.pid,
        "owner_token": runtime.owner.token,
        "heartbeat_at": utcnow(),
        "started_at": utcnow(),
        "attempts": attempts,
    }


def test_exit_descriptions_name_signal_and_code() -> None:
    assert "SIGKILL" in describe_exit(-9) and "exit code -9" in describe_exit(-9)
    assert "out of memory" in describe_exit(-9)
    assert "SIGSEGV" in describe_exit(-11)
    assert describe_exit(1) == "exited with code 1"
    assert is_external_cause(-signal.SIGKILL) and is_external_cause(-signal.SIGTERM)
    assert not is_external_cause(-signal.SIGSEGV) and not is_external_cause(1)


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_killed_child_is_retried_once_then_fails_naming_the_signal(
    backend: str, tmp_path: Path
) -> None:
    with fresh_database(backend, tmp_path) as factory:
        runtime = _runtime(factory, tmp_path)
        job_id = insert_job(factory, insert_dataset(factory), **_mine(runtime, attempts=1))
        _reap(runtime, job_id, -signal.SIGKILL)
        first = job_row(factory, job_id)
        assert first.status == JobStatus.QUEUED.value  # retried: resumes from its state
        assert first.error is not None and "SIGKILL" in first.error and "-9" in first.error
        # the second start dies the same way: the job fails, naming the signal
        with session_scope(factory) as session:
            job = session.get(type(first), job_id)
            assert job is not None
            for key, value in _mine(runtime, attempts=2).items():
                setattr(job, key, value.value if hasattr(value, "value") else value)
        _reap(runtime, job_id, -signal.SIGKILL)
        second = job_row(factory, job_id)
        assert second.status == JobStatus.FAILED.value
        assert second.error is not None and "SIGKILL" in second.error
        assert "2 of 2" in second.error


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("code", [1, -signal.SIGSEGV])
def test_a_crashed_child_fails_at_once_naming_the_code(
    backend: str, tmp_path: Path, code: int
) -> None:
    with fresh_database(backend, tmp_path) as factory:
        runtime = _runtime(factory, tmp_path)
        job_id = insert_job(factory, insert_dataset(factory), **_mine(runtime, attempts=1))
        _reap(runtime, job_id, code)
        row = job_row(factory, job_id)
        assert row.status == JobStatus.FAILED.value
        assert row.error is not None and str(code) in row.error
        if code < 0:
            assert "SIGSEGV" in row.error

"""The database artifact store (HPINN_ARTIFACTS_URL=db) on SQLite and PostgreSQL: chunked
round trips between two data directories, content addressing, verification on read, the
sweep, and the registry/dataset hooks publishing in the caller's transaction."""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterator
from pathlib import Path

import pytest
from sqlalchemy import func, select, update
from sqlalchemy.orm import Session, sessionmaker

from app.artifacts import store
from app.artifacts.models import ArtifactBlob, ArtifactChunk, ArtifactRef
from app.core.db import session_scope
from app.registry.service import register_version
from tests.app.conftest import write_checkpoint
from tests.app.test_jobs_support import BACKENDS, fresh_database


@pytest.fixture(params=BACKENDS)
def db_factory(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[sessionmaker[Session]]:
    with fresh_database(request.param, tmp_path) as factory:
        store.configure(factory, "db")
        yield factory


def _tree(root: Path) -> dict[str, str]:
    return {
        p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in root.rglob("*")
        if p.is_file()
    }


def test_a_directory_published_from_one_data_dir_is_fetched_into_another_in_chunks(
    db_factory: sessionmaker[Session], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(store, "CHUNK_BYTES", 1000)
    a, b = tmp_path / "a", tmp_path / "b"
    src = a / "jobs" / "j1"
    (src / "state").mkdir(parents=True)
    (src / "state" / "model.bin").write_bytes(os.urandom(4500))  # 5 chunks
    (src / "history.json").write_text("[]")
    (src / "empty.txt").write_bytes(b"")
    with session_scope(db_factory) as session:
        tree = store.publish(session, a, src)
    assert tree is not None
    with session_scope(db_factory) as session:
        big = hashlib.sha256((src / "state" / "model.bin").read_bytes()).hexdigest()
        assert session.get(ArtifactBlob, big).n_chunks == 5  # type: ignore[union-attr]
        assert (
            session.scalar(
                select(func.max(func.length(ArtifactChunk.data))).where(ArtifactChunk.sha256 == big)
            )
            == 1000
        )
    assert store.ensure_local(db_factory, b, b / "jobs" / "j1")
    assert _tree(b / "jobs" / "j1") == _tree(src)
    assert not store.ensure_local(db_factory, b, b / "jobs" / "never-published")


def test_the_same_content_is_stored_once(db_factory: sessionmaker[Session], tmp_path: Path) -> None:
    for name in ("x", "y"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "f.bin").write_bytes(b"same bytes")
    with session_scope(db_factory) as session:
        store.publish(session, tmp_path, tmp_path / "x")
        store.publish(session, tmp_path, tmp_path / "y")
    with session_scope(db_factory) as session:
        # one file blob + one tree blob (identical listings), two refs
        assert session.scalar(select(func.count()).select_from(ArtifactBlob)) == 2
        assert session.scalar(select(func.count()).select_from(ArtifactRef)) == 2


def test_altered_bytes_are_refused_on_read_and_leave_nothing_behind(
    db_factory: sessionmaker[Session], tmp_path: Path
) -> None:
    src = tmp_path / "a" / "models" / "m"
    src.mkdir(parents=True)
    (src / "w.bin").write_bytes(b"original weights")
    with session_scope(db_factory) as session:
        store.publish(session, tmp_path / "a", src)
    sha = hashlib.sha256(b"original weights").hexdigest()
    with session_scope(db_factory) as session:
        session.execute(
            update(ArtifactChunk)
            .where(ArtifactChunk.sha256 == sha)
            .values(data=b"tampered weights")
        )
    target = tmp_path / "b" / "models" / "m"
    with pytest.raises(store.ArtifactCorruptError, match=sha):
        store.ensure_local(db_factory, tmp_path / "b", target)
    assert not target.exists()
    assert not any((tmp_path / "b" / ".artifacts-incoming").iterdir())


def test_sweep_deletes_only_blobs_no_directory_uses(
    db_factory: sessionmaker[Session], tmp_path: Path
) -> None:
    from datetime import timedelta

    for name, content in (("keep", b"kept"), ("gone", b"dropped")):
        (tmp_path / name).mkdir()
        (tmp_path / name / "f").write_bytes(content)
        with session_scope(db_factory) as session:
            store.publish(session, tmp_path, tmp_path / name)
    with session_scope(db_factory) as session:
        assert store.drop(session, tmp_path, tmp_path / "gone")
        assert store.sweep(session, grace=timedelta(hours=1)) == 0  # too young
        assert store.sweep(session, grace=timedelta(0)) == 2  # its file and its tree
    with session_scope(db_factory) as session:
        assert store.materialise(session, tmp_path / "c", tmp_path / "c" / "keep")
        assert (tmp_path / "c" / "keep" / "f").read_bytes() == b"kept"


def test_a_registered_version_is_published_with_its_row(
    db_factory: sessionmaker[Session], tmp_path: Path
) -> None:
    ckpt = write_checkpoint(tmp_path / "ckpt", name="art-model", version="1")
    a, b = tmp_path / "a", tmp_path / "b"
    with session_scope(db_factory) as session:
        row = register_version(
            session=session, data_dir=a, checkpoint_dir=ckpt, source="upload", smoke_test=False
        )
        storage_path = row.storage_path
    assert store.ensure_local(db_factory, b, b / storage_path)
    assert _tree(b / storage_path) == _tree(a / storage_path)


def test_the_local_default_publishes_nothing(tmp_path: Path) -> None:
    with fresh_database("sqlite", tmp_path) as factory:
        assert store.configure(factory, "") == "local"
        (tmp_path / "d").mkdir()
        (tmp_path / "d" / "f").write_bytes(b"x")
        with session_scope(factory) as session:
            assert store.publish(session, tmp_path, tmp_path / "d") is None
            assert session.scalar(select(func.count()).select_from(ArtifactBlob)) == 0


@pytest.mark.parametrize("url", ["s3://bucket/prefix", "file:///tmp", "DB"])
def test_unknown_stores_are_refused_naming_the_accepted_values(url: str) -> None:
    from app.core.settings import Settings

    with pytest.raises(ValueError, match=r"use '' .* or 'db'"):
        Settings(artifacts_url=url, default_checkpoint=None)


def test_prune_removes_only_old_finished_jobs_outputs_here_and_in_the_store(
    db_factory: sessionmaker[Session], tmp_path: Path
) -> None:
    from datetime import timedelta

    from app.artifacts.prune import prune_job_outputs
    from app.core.db import utcnow
    from app.jobs.models import JobStatus
    from tests.app.test_jobs_support import insert_dataset, insert_job

    dataset_id = insert_dataset(db_factory)
    old = utcnow() - timedelta(days=8)
    ended_long_ago = insert_job(db_factory, dataset_id, status=JobStatus.SUCCEEDED, finished_at=old)
    ended_today = insert_job(db_factory, dataset_id, status=JobStatus.FAILED, finished_at=utcnow())
    still_running = insert_job(db_factory, dataset_id, status=JobStatus.RUNNING)
    for job_id in (ended_long_ago, ended_today, still_running):
        out = tmp_path / "jobs" / job_id / "state"
        out.mkdir(parents=True)
        (out / "state.json").write_text(job_id)
        with session_scope(db_factory) as session:
            store.publish(session, tmp_path, out.parent)
    with session_scope(db_factory) as session:
        report = prune_job_outputs(session, tmp_path, older_than=timedelta(days=7))
    assert report.jobs == [ended_long_ago]
    assert not (tmp_path / "jobs" / ended_long_ago).exists()
    with session_scope(db_factory) as session:
        refs = set(session.scalars(select(ArtifactRef.path)).all())
    assert refs == {f"jobs/{ended_today}", f"jobs/{still_running}"}

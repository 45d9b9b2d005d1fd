"""Scale-out for real: two ``hpinn serve`` replicas and two ``hpinn worker`` processes, each
with its OWN data directory, sharing only one PostgreSQL database (``HPINN_ARTIFACTS_URL=db``).

One module-scoped deployment on loopback ports; the tests run in order on it:

1. a model uploaded through replica A is served by replica B;
2. an alias moved on A is served by B within 2 s;
3. a dataset uploaded on B and four training jobs: both workers run them, each exactly once,
   and every resulting model predicts on both replicas;
4. ``kill -9`` of the worker running a job: the other worker takes it over (resuming the
   state its predecessor published) and it ends succeeded with exactly one model version.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url
from sqlalchemy.exc import OperationalError

from tests.app.conftest import write_checkpoint
from tests.app.test_jobs_support import POSTGRES_URL, write_test_dataset

pytestmark = [pytest.mark.postgres, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[2]
ADMIN_KEY = "hpinn_scaleout_" + "s" * 24
HEADERS = {"Authorization": f"Bearer {ADMIN_KEY}"}
WINDOW = {
    "psi": [0.3 + 0.01 * i for i in range(20)],
    "r": [9.5 + 0.05 * i for i in range(20)],
    "depth": [0.5] * 20,
    "dt": 0.1,
}
TINY = {"epochs": 2, "batch_size": 3, "model": {"hidden": 8}}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Deployment:
    database_url: str
    a: httpx.Client
    b: httpx.Client
    workers: list[subprocess.Popen[bytes]]
    env: dict[str, str]
    tmp: Path
    logs: list[Path]

    def sql(self, query: str, **params: Any) -> list[Any]:
        engine = create_engine(self.database_url)
        try:
            with engine.begin() as conn:
                return list(conn.execute(text(query), params))
        finally:
            engine.dispose()


def _start(args: list[str], env: dict[str, str], log: Path) -> subprocess.Popen[bytes]:
    with log.open("wb") as out:  # the child keeps its own descriptor
        return subprocess.Popen(
            [sys.executable, "-m", "app.cli", *args],
            cwd=ROOT,
            env=env,
            stdout=out,
            stderr=subprocess.STDOUT,
        )


def _wait_ready(client: httpx.Client, proc: subprocess.Popen[bytes], log: Path) -> None:
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        assert proc.poll() is None, log.read_text()[-3000:]
        try:
            if client.get("/readyz").status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.3)
    pytest.fail(f"replica not ready within 90 s:\n{log.read_text()[-3000:]}")


@pytest.fixture(scope="module")
def deployment(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Deployment]:
    tmp = tmp_path_factory.mktemp("scaleout")
    maintenance = make_url(POSTGRES_URL)
    admin = create_engine(maintenance, isolation_level="AUTOCOMMIT")
    name = f"hpinn_scale_{uuid.uuid4().hex[:10]}"
    try:
        with admin.connect() as conn:
            conn.execute(text(f'CREATE DATABASE "{name}"'))
    except OperationalError as exc:
        admin.dispose()
        if os.environ.get("CI") == "true":
            pytest.fail(f"PostgreSQL unreachable at {POSTGRES_URL}: {exc}")
        pytest.skip(f"PostgreSQL unreachable at {POSTGRES_URL}")
    url = maintenance.set(database=name).render_as_string(hide_password=False)
    ckpt = write_checkpoint(tmp / "default-ckpt", name="scale-default", version="1")
    env = {
        **os.environ,
        "PYTHONPATH": str(ROOT),
        "OMP_NUM_THREADS": "1",
        "HPINN_DATABASE_URL": url,
        "HPINN_ARTIFACTS_URL": "db",
        "HPINN_JOB_EXECUTOR": "worker",
        "HPINN_JOB_POLL_INTERVAL_S": "0.2",
        "HPINN_BOOTSTRAP_ADMIN_KEY": ADMIN_KEY,
        "HPINN_DEFAULT_CHECKPOINT": str(ckpt),
        "HPINN_TORCH_THREADS": "1",
        "HPINN_LOG_LEVEL": "info",
    }
    procs: list[subprocess.Popen[bytes]] = []
    clients: list[httpx.Client] = []
    logs: list[Path] = []
    try:
        for replica in ("a", "b"):
            port = _free_port()
            log = tmp / f"serve-{replica}.log"
            renv = env | {"HPINN_DATA_DIR": str(tmp / f"data-{replica}")}
            proc = _start(["serve", "--port", str(port)], renv, log)
            procs.append(proc)
            logs.append(log)
            client = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30, headers=HEADERS)
            clients.append(client)
        for client, proc, log in zip(clients, procs, logs, strict=True):  # started together:
            _wait_ready(client, proc, log)  # the start-up lock lets them in one at a time
        workers = []
        for w in ("w1", "w2"):
            log = tmp / f"worker-{w}.log"
            wenv = env | {"HPINN_DATA_DIR": str(tmp / f"data-{w}")}
            workers.append(_start(["worker"], wenv, log))
            logs.append(log)
        procs += workers
        yield Deployment(url, clients[0], clients[1], workers, env, tmp, logs)
    finally:
        for client in clients:
            client.close()
        for proc in procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in procs:
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        with admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()


def _upload_model(client: httpx.Client, ckpt: Path, name: str, **data: str) -> dict[str, Any]:
    files = {
        "manifest": ("manifest.json", (ckpt / "manifest.json").read_bytes()),
        "weights": ("model.safetensors", (ckpt / "model.safetensors").read_bytes()),
    }
    r = client.post("/v1/models", files=files, data={"name": name, **data})
    assert r.status_code == 201, r.text
    return dict(r.json())


def _predict(client: httpx.Client, model: dict[str, str]) -> dict[str, Any]:
    r = client.post("/v1/predictions", json={**WINDOW, "model": model})
    assert r.status_code == 200, r.text
    return dict(r.json())


def test_a_model_uploaded_through_a_is_served_by_b(deployment: Deployment) -> None:
    ckpt = write_checkpoint(deployment.tmp / "m1", name="scale-m", version="1", seed=1)
    uploaded = _upload_model(deployment.a, ckpt, "scale-m", version="1", aliases="production")
    served = _predict(deployment.b, {"name": "scale-m"})
    assert served["model"]["version"] == "1"
    assert served["model"]["sha256"] == uploaded["sha256"]
    # B fetched the files into its own data directory (nothing shared on disk)
    assert list((deployment.tmp / "data-b" / "models" / "scale-m" / "1").iterdir())


def test_an_alias_moved_on_a_is_served_by_b_within_2_s(deployment: Deployment) -> None:
    ckpt = write_checkpoint(deployment.tmp / "m2", name="scale-m", version="2", seed=2)
    second = _upload_model(deployment.a, ckpt, "scale-m", version="2")
    assert _predict(deployment.b, {"name": "scale-m"})["model"]["version"] == "1"
    moved = deployment.a.put("/v1/models/scale-m/aliases/production", json={"version": "2"})
    assert moved.status_code == 200, moved.text
    start = time.monotonic()
    while (served := _predict(deployment.b, {"name": "scale-m"}))["model"]["version"] != "2":
        assert time.monotonic() - start < 2.0, "replica B still serves version 1 after 2 s"
        time.sleep(0.05)
    assert served["model"]["sha256"] == second["sha256"]
    back = deployment.b.post("/v1/models/scale-m/aliases/production:rollback")
    assert back.status_code == 200, back.text
    assert _predict(deployment.a, {"name": "scale-m"})["model"]["version"] == "1"


def _upload_dataset(deployment: Deployment) -> str:
    path = write_test_dataset(deployment.tmp / "scale.parquet")
    r = deployment.b.post("/v1/datasets", files={"file": (path.name, path.read_bytes())})
    assert r.status_code in (200, 201), r.text
    return str(r.json()["id"])


def _queue(client: httpx.Client, dataset_id: str, name: str, hyper: dict[str, Any]) -> str:
    r = client.post(
        "/v1/training-jobs",
        json={
            "dataset_id": dataset_id,
            "model_kind": "hpinn",
            "model_name": name,
            "hyperparameters": hyper,
        },
    )
    assert r.status_code == 202, r.text
    return str(r.json()["id"])


def _wait_final(client: httpx.Client, job_ids: list[str], timeout: float) -> list[dict[str, Any]]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        jobs = [client.get(f"/v1/training-jobs/{j}").json() for j in job_ids]
        if all(j["status"] in ("succeeded", "failed", "cancelled") for j in jobs):
            return jobs
        time.sleep(0.5)
    pytest.fail(f"jobs not finished within {timeout} s: {jobs}")


def test_both_workers_run_queued_jobs_exactly_once(deployment: Deployment) -> None:
    dataset_id = _upload_dataset(deployment)
    names = [f"scale-job-{i}" for i in range(4)]
    job_ids = [_queue(deployment.b, dataset_id, n, TINY) for n in names]
    jobs = _wait_final(deployment.a, job_ids, timeout=240)
    assert [j["status"] for j in jobs] == ["succeeded"] * 4, jobs
    assert [j["attempts"] for j in jobs] == [1] * 4
    worker_pids = {str(w.pid) for w in deployment.workers}
    owners = {j["owner"].rsplit(":", 1)[1] for j in jobs}
    assert owners == worker_pids, (owners, worker_pids)  # both workers took part
    for name, job in zip(names, jobs, strict=True):
        version = f"job-{job['id']}"
        rows = deployment.sql(
            "SELECT v.version FROM model_versions v JOIN models m ON m.id = v.model_id "
            "WHERE m.name = :name",
            name=name,
        )
        assert [r[0] for r in rows] == [version]
        for replica in (deployment.a, deployment.b):
            served = _predict(replica, {"name": name, "version": version})
            assert served["model"]["version"] == version


def test_a_job_of_a_killed_worker_resumes_elsewhere_and_ends_with_one_version(
    deployment: Deployment,
) -> None:
    dataset_id = _upload_dataset(deployment)
    hyper = {"epochs": 60, "patience": 60, "batch_size": 3, "model": {"hidden": 8}}
    job_id = _queue(deployment.a, dataset_id, "scale-killed", hyper)
    deadline = time.monotonic() + 120
    while True:
        job = deployment.b.get(f"/v1/training-jobs/{job_id}").json()
        if job["status"] == "running" and (job.get("progress") or {}).get("epoch", 0) >= 3:
            break
        assert job["status"] in ("queued", "running"), job
        assert time.monotonic() < deadline, job
        time.sleep(0.1)
    pid = int(job["owner"].rsplit(":", 1)[1])
    (victim,) = [w for w in deployment.workers if w.pid == pid]
    victim.send_signal(signal.SIGKILL)
    victim.wait()
    published = deployment.sql(
        "SELECT count(*) FROM artifact_refs WHERE path = :p", p=f"jobs/{job_id}"
    )
    assert published[0][0] == 1  # its state went to the database with each epoch
    (final,) = _wait_final(deployment.a, [job_id], timeout=240)
    assert final["status"] == "succeeded", final
    assert final["attempts"] == 2
    assert final["owner"].rsplit(":", 1)[1] != str(pid)
    rows = deployment.sql(
        "SELECT v.version FROM model_versions v JOIN models m ON m.id = v.model_id "
        "WHERE m.name = 'scale-killed'"
    )
    assert [r[0] for r in rows] == [f"job-{job_id}"]
    survivor_log = next(
        log.read_text()
        for log, w in zip(deployment.logs[2:], deployment.workers, strict=True)
        if w.pid != pid
    )
    assert f"fetched jobs/{job_id}" in survivor_log  # resumed from the published state
    served = _predict(deployment.b, {"name": "scale-killed", "version": f"job-{job_id}"})
    assert served["model"]["version"] == f"job-{job_id}"

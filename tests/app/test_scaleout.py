"""Scale-out for real: two ``hpinn serve`` replicas and two ``hpinn worker`` processes, each
with its OWN data directory, sharing only one PostgreSQL database (``HPINN_ARTIFACTS_URL=db``).

One module-scoped deployment on loopback ports; the tests run in order on it:

1. a model uploaded through replica A is served by replica B;
2. an alias moved on A is served by B within 2 s;
3. a dataset uploaded on B and four training jobs: both workers run them, each exactly once,
   and every resulting model predicts on both replicas;
4. ``kill -9`` of the worker running a job: procrastinate takes its silent worker for stalled,
   the task is retried on the other worker, which takes the job over (resuming the state its
   predecessor published); it ends succeeded with exactly one model version;
5. 60 s of 32 clients spread over both replicas while replica A is killed (``kill -9``, at 10 s) and
   restarted: every 2xx response has its stored run, no run id is answered twice, no run is
   stored twice (each request carries an ``Idempotency-Key``), and the clients that retried on
   the other replica lost nothing.

The workers are procrastinate's (``HPINN_JOB_EXECUTOR=worker`` on PostgreSQL).
"""

from __future__ import annotations

import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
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
class Replica:
    """One ``hpinn serve`` process (restartable on the same port and data directory)."""

    port: int
    env: dict[str, str]
    log: Path
    proc: subprocess.Popen[bytes]
    restarts: list[subprocess.Popen[bytes]] = field(default_factory=list)

    def restart(self) -> None:
        self.restarts.append(self.proc)
        self.proc = _start(["serve", "--port", str(self.port)], self.env, self.log)


@dataclass
class Deployment:
    database_url: str
    a: httpx.Client
    b: httpx.Client
    workers: list[subprocess.Popen[bytes]]
    env: dict[str, str]
    tmp: Path
    logs: list[Path]
    replicas: list[Replica]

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
        "HPINN_JOB_STALLED_AFTER_S": "4",  # a kill -9ed worker's job moves on within ~15 s
        "HPINN_BOOTSTRAP_ADMIN_KEY": ADMIN_KEY,
        "HPINN_DEFAULT_CHECKPOINT": str(ckpt),
        "HPINN_TORCH_THREADS": "1",
        "HPINN_LOG_LEVEL": "info",
    }
    workers: list[subprocess.Popen[bytes]] = []
    replicas: list[Replica] = []
    clients: list[httpx.Client] = []
    logs: list[Path] = []
    try:
        for name in ("a", "b"):
            port = _free_port()
            log = tmp / f"serve-{name}.log"
            renv = env | {"HPINN_DATA_DIR": str(tmp / f"data-{name}")}
            replicas.append(
                Replica(port, renv, log, _start(["serve", "--port", str(port)], renv, log))
            )
            logs.append(log)
            client = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30, headers=HEADERS)
            clients.append(client)
        for client, replica in zip(clients, replicas, strict=True):  # started together:
            _wait_ready(client, replica.proc, replica.log)  # the start-up lock: one at a time
        for w in ("w1", "w2"):
            log = tmp / f"worker-{w}.log"
            wenv = env | {"HPINN_DATA_DIR": str(tmp / f"data-{w}")}
            workers.append(_start(["worker"], wenv, log))
            logs.append(log)
        yield Deployment(url, clients[0], clients[1], workers, env, tmp, logs, replicas)
    finally:
        for client in clients:
            client.close()
        procs = [p for r in replicas for p in (r.proc, *r.restarts)] + workers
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


def _train_tasks(deployment: Deployment, job_ids: list[str]) -> list[tuple[str, str]]:
    rows = deployment.sql(
        "SELECT args->>'job_id', status::text FROM procrastinate_jobs "
        "WHERE task_name = 'hpinn.train' AND args->>'job_id' = ANY(:ids)",
        ids=job_ids,
    )
    return sorted((str(j), str(s)) for j, s in rows)


def test_both_workers_run_queued_jobs_exactly_once(deployment: Deployment) -> None:
    dataset_id = _upload_dataset(deployment)
    names = [f"scale-job-{i}" for i in range(4)]
    job_ids = [_queue(deployment.b, dataset_id, n, TINY) for n in names]
    jobs = _wait_final(deployment.a, job_ids, timeout=240)
    assert [j["status"] for j in jobs] == ["succeeded"] * 4, jobs
    assert [j["attempts"] for j in jobs] == [1] * 4
    expected = sorted((j, "succeeded") for j in job_ids)  # one task each, run once
    deadline = time.monotonic() + 10  # the task returns just after the child settled the job
    while (tasks := _train_tasks(deployment, job_ids)) != expected:
        assert time.monotonic() < deadline, tasks
        time.sleep(0.2)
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
    assert "of a stalled worker" in survivor_log  # procrastinate's heartbeats found it out
    served = _predict(deployment.b, {"name": "scale-killed", "version": f"job-{job_id}"})
    assert served["model"]["version"] == f"job-{job_id}"


LOAD_S = 60.0
CLIENTS = 32
KILL_AT_S = 10.0  # leaves 50 s for the restart under load


@dataclass
class _Answer:
    tag: str
    run_id: str
    replica: int
    retried: bool
    at: float


@dataclass
class _Load:
    answers: list[_Answer] = field(default_factory=list)
    lost: list[str] = field(default_factory=list)  # a request neither replica answered
    failed_tries: int = 0
    unexpected: list[str] = field(default_factory=list)  # a 4xx: the test's own fault
    lock: threading.Lock = field(default_factory=threading.Lock)


def _client_loop(index: int, ports: list[int], stop: float, load: _Load) -> None:
    """One client: its requests alternate between the replicas; a request that finds its replica
    down (transport error, 5xx) is retried on the other one, with the same tag."""
    clients = [
        httpx.Client(base_url=f"http://127.0.0.1:{p}", timeout=15, headers=HEADERS) for p in ports
    ]
    rng = random.Random(index)
    seq = 0
    try:
        while time.monotonic() < stop:
            seq += 1
            tag = f"load-{index}-{seq}"
            body = {**WINDOW, "shovel_id": "scale-load", "cycle_id": tag}
            first = rng.randrange(2)
            for attempt, replica in enumerate((first, 1 - first, first, 1 - first)):
                try:  # the tag is the idempotency key: a retry never stores a second run
                    r = clients[replica].post(
                        "/v1/predictions", json=body, headers={"Idempotency-Key": tag}
                    )
                except httpx.TransportError:
                    r = None
                if r is not None and r.status_code == 200:
                    with load.lock:
                        load.answers.append(
                            _Answer(tag, r.json()["id"], replica, attempt > 0, time.monotonic())
                        )
                    break
                with load.lock:
                    load.failed_tries += 1
                    if r is not None and r.status_code < 500:
                        load.unexpected.append(f"{r.status_code} {r.text[:200]}")
                time.sleep(0.2)
            else:
                with load.lock:
                    load.lost.append(tag)
    finally:
        for c in clients:
            c.close()


def test_32_clients_over_both_replicas_while_one_is_killed_and_restarted(
    deployment: Deployment,
) -> None:
    a = deployment.replicas[0]
    ports = [r.port for r in deployment.replicas]
    load = _Load()
    start = time.monotonic()
    stop = start + LOAD_S
    threads = [
        threading.Thread(target=_client_loop, args=(i, ports, stop, load), daemon=True)
        for i in range(CLIENTS)
    ]
    for t in threads:
        t.start()
    time.sleep(KILL_AT_S)
    a.proc.send_signal(signal.SIGKILL)
    a.proc.wait()
    killed_at = time.monotonic()
    with load.lock:
        answered_before_kill = len(load.answers)
    a.restart()
    _wait_ready(deployment.a, a.proc, a.log)
    back_at = time.monotonic()
    assert back_at < stop - 5, f"replica A took {back_at - killed_at:.0f} s to come back"
    for t in threads:
        t.join(timeout=LOAD_S + 30)
    assert not load.unexpected, load.unexpected[:3]
    assert not load.lost, f"requests neither replica answered: {load.lost[:5]}"
    assert answered_before_kill > 0
    ids = [x.run_id for x in load.answers]
    assert len(ids) == len(set(ids)), "a run id was answered twice"
    rows = deployment.sql(
        "SELECT r.id, w.cycle_id FROM prediction_runs r JOIN prediction_windows w "
        "ON w.run_id = r.id WHERE w.shovel_id = 'scale-load'"
    )
    stored = {str(run_id): str(tag) for run_id, tag in rows}
    for answer in load.answers:  # every 2xx response has its stored run, with its request's tag
        assert stored.get(answer.run_id) == answer.tag, answer
    per_tag: dict[str, int] = {}
    for tag in stored.values():
        per_tag[tag] = per_tag.get(tag, 0) + 1
    twice = {t for t, n in per_tag.items() if n > 1}
    # no run is stored twice: a request whose answer was lost in the kill (the killed replica
    # committed its run) is retried with the same Idempotency-Key and answered with that run
    assert not twice, sorted(twice)[:5]
    retried = [x for x in load.answers if x.retried]
    assert retried, "no client had to retry: the kill did not hit any request"
    after_restart = [x for x in load.answers if x.replica == 0 and x.at > back_at]
    assert after_restart, "the restarted replica A served nothing"
    print(
        f"\n{len(load.answers)} answers in {LOAD_S:.0f} s by {CLIENTS} clients "
        f"({len(load.answers) / LOAD_S:.1f}/s); {len(retried)} answered on a retry, "
        f"{load.failed_tries} failed tries, no run stored twice; "
        f"replica A back after {back_at - killed_at:.1f} s"
    )

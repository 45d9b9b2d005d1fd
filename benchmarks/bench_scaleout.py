"""Scale-out figures on one machine: two ``hpinn serve`` replicas (separate data directories,
``HPINN_ARTIFACTS_URL=db``) on one PostgreSQL database, and one ``hpinn worker``.

Printed, side by side in one run:

* **promotion propagation**: the alias ``production`` is moved on replica A ``--moves`` times
  (between two versions); after each move's 200 the clock runs until replica B serves the new
  version (B polled every 10 ms): median and max;
* **throughput, 2 replicas vs 1**: ``--clients`` threads post single-window predictions for
  ``--seconds`` to A alone, then spread over A and B: requests per second and the ratio;
* **job pick-up latency**, the old in-process claim loop polling every ``--poll`` seconds
  (``HPINN_JOB_ENGINE=builtin``) against procrastinate's worker woken by LISTEN/NOTIFY (the
  default on PostgreSQL): ``--jobs`` tiny training jobs queued one at a time (the builtin worker
  is started before the other phases, so it is warm, with room for 4 children; the
  procrastinate worker gets 15 s to start); pick-up = ``started_at - created_at`` of each job
  (the time a queued job waits before a worker claims it), median and max.

On a machine with fewer cores than processes the throughput ratio says more about the CPU
than about the replicas: say so when you report it.

    PYTHONPATH=. OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_scaleout.py \\
        [--postgres postgresql+psycopg://postgres@127.0.0.1:5432/test]
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

import httpx
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.app.conftest import write_checkpoint  # noqa: E402
from tests.app.test_jobs_support import write_test_dataset  # noqa: E402

KEY = "hpinn_benchsca_" + "b" * 24
HEADERS = {"Authorization": f"Bearer {KEY}"}
WINDOW = {
    "psi": [0.3 + 0.01 * i for i in range(60)],
    "r": [9.5 + 0.02 * i for i in range(60)],
    "depth": [0.5] * 60,
    "dt": 0.1,
}


_PENDING = ("queued", "running")


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _start(args: list[str], env: dict[str, str], log: Path) -> subprocess.Popen[bytes]:
    with log.open("wb") as out:
        return subprocess.Popen(
            [sys.executable, "-m", "app.cli", *args],
            cwd=ROOT,
            env=env,
            stdout=out,
            stderr=subprocess.STDOUT,
        )


def _ready(client: httpx.Client) -> None:
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        try:
            if client.get("/readyz").status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.3)
    raise SystemExit("a replica did not become ready within 120 s")


def _upload(client: httpx.Client, ckpt: Path, version: str) -> None:
    files = {
        "manifest": ("manifest.json", (ckpt / "manifest.json").read_bytes()),
        "weights": ("model.safetensors", (ckpt / "model.safetensors").read_bytes()),
    }
    r = client.post("/v1/models", files=files, data={"name": "bench", "version": version})
    r.raise_for_status()


def _served(client: httpx.Client) -> str:
    r = client.post("/v1/predictions", json={**WINDOW, "model": {"name": "bench"}})
    r.raise_for_status()
    return str(r.json()["model"]["version"])


def propagation(a: httpx.Client, b: httpx.Client, moves: int) -> list[float]:
    times = []
    for i in range(moves):
        target = "2" if i % 2 == 0 else "1"
        a.put("/v1/models/bench/aliases/production", json={"version": target}).raise_for_status()
        start = time.perf_counter()
        while _served(b) != target:
            time.sleep(0.01)
        times.append(time.perf_counter() - start)
    return times


def throughput(urls: list[str], clients: int, seconds: float) -> float:
    done = [0] * clients
    stop = time.monotonic() + seconds

    def run(i: int) -> None:
        with httpx.Client(base_url=urls[i % len(urls)], headers=HEADERS, timeout=30) as c:
            while time.monotonic() < stop:
                r = c.post("/v1/predictions", json={**WINDOW, "model": {"name": "bench"}})
                if r.status_code == 200:
                    done[i] += 1

    threads = [threading.Thread(target=run, args=(i,)) for i in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return sum(done) / seconds


def pickup(client: httpx.Client, url: str, jobs: int, tmp: Path, label: str) -> list[float]:
    path = write_test_dataset(tmp / "bench.parquet")
    r = client.post("/v1/datasets", files={"file": (path.name, path.read_bytes())})
    r.raise_for_status()  # the same content twice: the same dataset
    dataset_id = r.json()["id"]
    waits = []
    engine = create_engine(url)
    try:
        for i in range(jobs):
            time.sleep(0.37 * (i + 1) % 1.0)  # submit at varying phases of the poll
            r = client.post(
                "/v1/training-jobs",
                json={
                    "dataset_id": dataset_id,
                    "model_kind": "hpinn",
                    "model_name": f"bench-{label}-{i}",
                    "hyperparameters": {"epochs": 1, "batch_size": 3, "model": {"hidden": 8}},
                },
            )
            r.raise_for_status()
            job_id = r.json()["id"]
            while client.get(f"/v1/training-jobs/{job_id}").json()["status"] in (
                "queued",
                "running",
            ):
                time.sleep(0.2)
            with engine.connect() as conn:
                created, started = conn.execute(
                    text("SELECT created_at, started_at FROM training_jobs WHERE id = :i"),
                    {"i": job_id},
                ).one()
            waits.append((started - created).total_seconds())
    finally:
        engine.dispose()
    return waits


def _drop_tasks(url: str) -> None:
    """Delete the procrastinate tasks the replicas deferred while the builtin worker ran (it
    claimed their rows itself; procrastinate's worker would find nothing to run in them)."""
    engine = create_engine(url)
    try:
        with engine.begin() as conn:
            conn.execute(text("DELETE FROM procrastinate_jobs WHERE status = 'todo'"))
    finally:
        engine.dispose()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--postgres",
        default=os.environ.get(
            "HPINN_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test"
        ),
    )
    parser.add_argument("--moves", type=int, default=10)
    parser.add_argument("--clients", type=int, default=8)
    parser.add_argument("--seconds", type=float, default=8.0)
    parser.add_argument("--jobs", type=int, default=3)
    parser.add_argument("--poll", type=float, default=1.0)
    args = parser.parse_args()

    maintenance = make_url(args.postgres)
    admin = create_engine(maintenance, isolation_level="AUTOCOMMIT")
    name = f"hpinn_bench_{uuid.uuid4().hex[:8]}"
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    url = maintenance.set(database=name).render_as_string(hide_password=False)
    procs: list[subprocess.Popen[bytes]] = []
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        env = {
            **os.environ,
            "PYTHONPATH": str(ROOT),
            "OMP_NUM_THREADS": "1",
            "HPINN_DATABASE_URL": url,
            "HPINN_ARTIFACTS_URL": "db",
            "HPINN_JOB_EXECUTOR": "worker",
            "HPINN_JOB_POLL_INTERVAL_S": str(args.poll),
            "HPINN_BOOTSTRAP_ADMIN_KEY": KEY,
            "HPINN_DEFAULT_CHECKPOINT": str(write_checkpoint(tmp / "d", name="bench-default")),
            "HPINN_TORCH_THREADS": "1",
            "HPINN_LOG_LEVEL": "warning",
        }
        try:
            urls, clients = [], []
            for replica in ("a", "b"):
                port = _port()
                renv = env | {"HPINN_DATA_DIR": str(tmp / replica)}
                procs.append(_start(["serve", "--port", str(port)], renv, tmp / f"{replica}.log"))
                urls.append(f"http://127.0.0.1:{port}")
                clients.append(httpx.Client(base_url=urls[-1], headers=HEADERS, timeout=30))
                time.sleep(1.0)
            a, b = clients
            for c in clients:
                _ready(c)
            _upload(a, write_checkpoint(tmp / "c1", name="bench", version="1", seed=1), "1")
            _upload(a, write_checkpoint(tmp / "c2", name="bench", version="2", seed=2), "2")
            a.put("/v1/models/bench/aliases/production", json={"version": "1"}).raise_for_status()
            _served(a), _served(b)  # both replicas have fetched and loaded version 1
            b.put("/v1/models/bench/aliases/production", json={"version": "2"}).raise_for_status()
            _served(a), _served(b)
            # the first worker (1 s poll, no NOTIFY) starts now, warm by the pick-up phase, and
            # may run several children, so a finishing child's teardown never delays a claim
            wenv = env | {"HPINN_DATA_DIR": str(tmp / "w"), "HPINN_JOB_MAX_CONCURRENCY": "4"}
            builtin = wenv | {"HPINN_JOB_ENGINE": "builtin"}
            procs.append(_start(["worker"], builtin, tmp / "w.log"))
            moves = propagation(a, b, args.moves)
            one = throughput(urls[:1], args.clients, args.seconds)
            two = throughput(urls, args.clients, args.seconds)
            waits = pickup(a, url, args.jobs, tmp, "poll")
            procs[-1].send_signal(signal.SIGTERM)
            procs[-1].wait(timeout=60)
            _drop_tasks(url)
            procs.append(_start(["worker"], wenv, tmp / "w2.log"))  # procrastinate
            time.sleep(15)  # started and listening
            notified = pickup(a, url, args.jobs, tmp, "notify")
            print(f"cpus: {os.cpu_count()}; load average: {os.getloadavg()[0]:.1f}")
            print(
                f"promotion propagation A->B over {len(moves)} moves: median "
                f"{statistics.median(moves) * 1000:.0f} ms, max {max(moves) * 1000:.0f} ms"
            )
            print(
                f"throughput, {args.clients} clients, single-window predictions: 1 replica "
                f"{one:.1f} req/s, 2 replicas {two:.1f} req/s, ratio {two / one:.2f}"
            )
            print(
                f"job pick-up latency, builtin claim loop polling every {args.poll:g} s, "
                f"{len(waits)} jobs: median "
                f"{statistics.median(waits) * 1000:.0f} ms, max {max(waits) * 1000:.0f} ms"
            )
            print(
                f"job pick-up latency, procrastinate LISTEN/NOTIFY, "
                f"{len(notified)} jobs: median {statistics.median(notified) * 1000:.0f} ms, "
                f"max {max(notified) * 1000:.0f} ms"
            )
            for c in clients:
                c.close()
        finally:
            for p in procs:
                if p.poll() is None:
                    p.send_signal(signal.SIGTERM)
            for p in procs:
                try:
                    p.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    p.kill()
            with admin.connect() as conn:
                conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
            admin.dispose()


if __name__ == "__main__":
    main()

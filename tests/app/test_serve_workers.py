"""``hpinn serve --workers 2``: two uvicorn worker processes on one port, /readyz ready, and
/metrics aggregated over both through PROMETHEUS_MULTIPROC_DIR (prometheus-client's
multiprocess mode), whichever process answers the scrape."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import pytest

from tests.app.conftest import write_checkpoint

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _healthz_count(body: str) -> float:
    pattern = r'hpinn_http_requests_total\{[^}]*route="/healthz"[^}]*status="200"[^}]*\} (\S+)'
    return sum(float(m) for m in re.findall(pattern, body))


def _fresh_healthz(port: int) -> int:
    with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30) as fresh:  # new connection
        return fresh.get("/healthz").status_code


def test_two_workers_answer_and_metrics_count_every_process(tmp_path: Path) -> None:
    port = _free_port()
    metrics_dir = tmp_path / "prom"
    metrics_dir.mkdir()
    (metrics_dir / "counter_999.db").write_bytes(b"stale file of an earlier run")
    env = {
        **os.environ,
        "PYTHONPATH": str(ROOT),
        "OMP_NUM_THREADS": "1",
        "HPINN_DATA_DIR": str(tmp_path / "data"),
        "HPINN_DEFAULT_CHECKPOINT": str(write_checkpoint(tmp_path / "ckpt")),
        "HPINN_AUTH_ENABLED": "false",
        "HPINN_JOB_EXECUTOR": "worker",
        "HPINN_TORCH_THREADS": "1",
        "PROMETHEUS_MULTIPROC_DIR": str(metrics_dir),
    }
    env.pop("HPINN_DATABASE_URL", None)
    log = tmp_path / "serve.log"
    with log.open("wb") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", "app.cli", "serve", "--port", str(port), "--workers", "2"],
            cwd=ROOT,
            env=env,
            stdout=out,
            stderr=subprocess.STDOUT,
        )
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30) as client:
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline:
                assert proc.poll() is None, log.read_text()[-3000:]
                try:
                    if client.get("/readyz").status_code == 200:
                        break
                except httpx.TransportError:
                    pass
                time.sleep(0.3)
            else:
                pytest.fail(f"not ready within 120 s:\n{log.read_text()[-3000:]}")
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline:  # both workers serving (each logs its own line)
                text = log.read_text()
                if len(re.findall(r"Application startup complete", text)) >= 2:
                    break
                # both workers migrate the fresh SQLite file: the start-up lock serialises
                # them (app/core/startup_lock.py); a failed start-up stops the whole server
                assert "Application startup failed" not in text, text[-3000:]
                time.sleep(0.3)
            else:
                pytest.fail(f"two workers did not start:\n{log.read_text()[-3000:]}")
            before = _healthz_count(client.get("/metrics").text)
            # Requests on new connections, 8 at a time, until both workers have answered some
            # (each process writes its own counter_<pid>.db): the kernel hands a connection to
            # whichever worker accepts first, so sequential requests may all reach one of them.
            n = 0
            deadline = time.monotonic() + 60
            with ThreadPoolExecutor(max_workers=8) as pool:
                while n < 40 or len(list(metrics_dir.glob("counter_*.db"))) < 2:
                    assert time.monotonic() < deadline, (
                        n,
                        list(metrics_dir.iterdir()),
                        log.read_text()[-3000:],
                    )
                    statuses = list(pool.map(lambda _: _fresh_healthz(port), range(8)))
                    assert statuses == [200] * 8, statuses
                    n += 8
            counts = []
            for _ in range(8):  # new connections: the scrapes reach either worker
                with httpx.Client(base_url=f"http://127.0.0.1:{port}") as fresh:
                    counts.append(_healthz_count(fresh.get("/metrics").text))
        # every scrape, whichever worker answered it, counts all n requests of both workers
        assert counts == [before + n] * 8, (before, counts)
        assert not (metrics_dir / "counter_999.db").exists()  # stale values were cleared
        assert len(list(metrics_dir.glob("counter_*.db"))) >= 2, list(metrics_dir.iterdir())
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()

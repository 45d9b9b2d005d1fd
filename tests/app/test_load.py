"""Load and outage tests against a real uvicorn server (in a thread of this process).

* load: ``HPINN_TEST_LOAD_CLIENTS`` (32) keep-alive clients post single windows for
  ``HPINN_TEST_LOAD_SECONDS`` (10 here; the figures of docs/results.md are from 60) on SQLite
  and PostgreSQL: no 5xx but 503/429 with Retry-After, no connection reset, and the stored runs
  equal the 2xx responses;
* outage (PostgreSQL): the service reaches the database through a TCP proxy that drops every
  connection and refuses new ones for ``HPINN_TEST_OUTAGE_SECONDS`` (4) while 8 clients post:
  every answer is 200 or a 503 problem document with Retry-After, no connection is reset, and
  predictions succeed again after the outage without a restart.

Both print their figures (requests/s, latency percentiles, status counts).
"""

from __future__ import annotations

import os
import socket
import threading
import time
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from typing import Any

import httpx
import numpy as np
import pytest
import uvicorn
from sqlalchemy.engine import make_url

from app.core.settings import Settings
from app.main import create_app
from app.registry.runtime import ModelCache
from tests.app.test_predictions import count_runs, window

LOAD_SECONDS = float(os.environ.get("HPINN_TEST_LOAD_SECONDS", "10"))
LOAD_CLIENTS = int(os.environ.get("HPINN_TEST_LOAD_CLIENTS", "32"))
OUTAGE_SECONDS = float(os.environ.get("HPINN_TEST_OUTAGE_SECONDS", "4"))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextmanager
def _serve(settings: Settings, cache: ModelCache) -> Iterator[str]:
    port = _free_port()
    config = uvicorn.Config(
        create_app(settings, model_cache=cache),
        host="127.0.0.1",
        port=port,
        log_level="warning",
        server_header=False,
    )
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 60
    while not server.started:
        if time.monotonic() > deadline or not thread.is_alive():
            raise RuntimeError("the test server did not start")
        time.sleep(0.05)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout=30)


def _hammer(
    base: str, headers: dict[str, str], clients: int, seconds: float
) -> tuple[Counter[str], list[float], int]:
    """``clients`` threads post windows for ``seconds``; returns outcome counts, latencies of
    the 2xx answers (ms) and the number of 2xx answers."""
    ready = threading.Barrier(clients + 1)
    stop = [0.0]
    counts: Counter[str] = Counter()
    latencies: list[float] = []
    lock = threading.Lock()
    body = window(120)

    def client() -> None:
        with httpx.Client(base_url=base, headers=headers, timeout=60) as http:
            ready.wait()  # clients are built first (an SSL context each): then the clock runs
            while time.monotonic() < stop[0]:
                t0 = time.perf_counter()
                try:
                    resp = http.post("/v1/predictions", json=body)
                except Exception as exc:  # a reset, a timeout: counted, and fails the test
                    with lock:
                        counts[f"client error {type(exc).__name__}: {exc}"[:200]] += 1
                    continue
                ms = (time.perf_counter() - t0) * 1e3
                key = str(resp.status_code)
                if resp.status_code in (429, 503) and not resp.headers.get("retry-after"):
                    key += " without Retry-After"
                if resp.status_code >= 400 and not resp.headers.get("content-type", "").startswith(
                    "application/problem+json"
                ):
                    key += " not a problem document"
                with lock:
                    counts[key] += 1
                    if resp.is_success:
                        latencies.append(ms)
                if resp.status_code in (429, 503):
                    time.sleep(0.05)

    threads = [threading.Thread(target=client) for _ in range(clients)]
    for t in threads:
        t.start()
    stop[0] = time.monotonic() + 3600.0
    ready.wait()
    stop[0] = time.monotonic() + seconds
    for t in threads:
        t.join()
    return counts, latencies, len(latencies)


def _report(name: str, counts: Counter[str], latencies: list[float], seconds: float) -> None:
    p50, p99 = np.percentile(latencies, [50, 99]) if latencies else (float("nan"),) * 2
    print(
        f"\n{name}: {sum(counts.values())} requests in {seconds:.0f} s "
        f"({len(latencies) / seconds:.1f} ok/s), p50 {p50:.0f} ms, p99 {p99:.0f} ms, "
        f"outcomes {dict(counts)}"
    )


@pytest.mark.slow
def test_load_no_5xx_no_reset_and_stored_runs_equal_responses(
    settings: Settings, client: Any, predict_headers: dict[str, str], model_cache: ModelCache
) -> None:
    before, _ = count_runs(settings)
    with _serve(settings, model_cache) as base:
        counts, latencies, ok = _hammer(base, predict_headers, LOAD_CLIENTS, LOAD_SECONDS)
    _report(f"load {settings.database_url.split(':')[0]}", counts, latencies, LOAD_SECONDS)
    after, _ = count_runs(settings)
    allowed = {"200", "429", "503"}
    assert set(counts) <= allowed, counts
    assert ok > 0
    assert after - before == ok


class _Proxy:
    """A TCP proxy to ``target`` that can drop every connection and refuse new ones."""

    def __init__(self, target: tuple[str, int]) -> None:
        self.target = target
        self.listener = socket.socket()
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.listener.bind(("127.0.0.1", 0))
        self.listener.listen(64)
        self.port = int(self.listener.getsockname()[1])
        self.down = threading.Event()
        self.closed = threading.Event()
        self._sockets: list[socket.socket] = []
        self._lock = threading.Lock()
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while not self.closed.is_set():
            try:
                conn, _ = self.listener.accept()
            except OSError:
                return
            if self.down.is_set():
                conn.close()
                continue
            try:
                upstream = socket.create_connection(self.target, timeout=5)
            except OSError:
                conn.close()
                continue
            with self._lock:
                self._sockets += [conn, upstream]
            for a, b in ((conn, upstream), (upstream, conn)):
                threading.Thread(target=self._pipe, args=(a, b), daemon=True).start()

    @staticmethod
    def _pipe(src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(65536):
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                with suppress(OSError):
                    s.close()

    def outage(self) -> None:
        self.down.set()
        with self._lock:
            sockets, self._sockets = self._sockets, []
        for s in sockets:
            with suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
            s.close()

    def restore(self) -> None:
        self.down.clear()

    def close(self) -> None:
        self.closed.set()
        self.outage()
        self.listener.close()


@pytest.mark.slow
def test_database_outage_is_503_with_retry_after_and_recovers(
    settings: Settings, client: Any, predict_headers: dict[str, str], model_cache: ModelCache
) -> None:
    if settings.is_sqlite:
        pytest.skip("the outage is a PostgreSQL server going away")
    url = make_url(settings.database_url)
    proxy = _Proxy((url.host or "127.0.0.1", url.port or 5432))
    proxied = url.set(host="127.0.0.1", port=proxy.port).render_as_string(hide_password=False)
    cfg = settings.model_copy(update={"database_url": proxied, "database_connect_timeout_s": 2.0})
    results: dict[str, Any] = {}
    try:
        with _serve(cfg, model_cache) as base:

            def load() -> None:
                results["during"] = _hammer(base, predict_headers, 8, OUTAGE_SECONDS + 6)

            worker = threading.Thread(target=load)
            worker.start()
            time.sleep(3)
            proxy.outage()
            time.sleep(OUTAGE_SECONDS)
            proxy.restore()
            worker.join()
            with httpx.Client(base_url=base, headers=predict_headers, timeout=60) as http:
                recovered = [http.post("/v1/predictions", json=window(60)) for _ in range(3)]
    finally:
        proxy.close()
    counts, latencies, _ = results["during"]
    _report(f"outage {OUTAGE_SECONDS:.0f} s", counts, latencies, OUTAGE_SECONDS + 6)
    assert set(counts) <= {"200", "503"}, counts
    assert counts["503"] > 0  # the outage was seen, and answered as 503
    assert all(r.status_code == 200 for r in recovered), [r.text for r in recovered]

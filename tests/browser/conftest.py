"""A real ``hpinn serve`` on a temporary SQLite database and a free loopback port, seeded through
the public API, and headless Chromium (Debian's ``chromium`` package, driven by Playwright for
Python; Playwright's own browser download is never used).

The tests skip, with the reason, only when no ``chromium`` executable is on PATH (``.ci/run``
installs it with apt-get, so CI always runs them).
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import httpx
import numpy as np
import pytest

from hpinn.checkpoint import default_checkpoint_path
from tests.app.test_jobs_support import write_test_dataset

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
ROOT = Path(__file__).resolve().parents[2]
ADMIN_KEY = "hpinn_0badc0de_browser-test-admin-key-0123456789"

NO_CHROMIUM = "no chromium executable on PATH (apt-get install -y chromium; .ci/run does this)"


@dataclass
class Server:
    """The running service: its base URL, keys and what was seeded."""

    url: str
    admin_key: str
    predict_key: str
    model: str
    versions: list[str]
    run_ids: list[str] = field(default_factory=list)
    long_run: str = ""
    clients: dict[str, httpx.Client] = field(default_factory=dict)

    def api(self, key: str | None = None) -> httpx.Client:
        """An API client with ``key`` (default the admin key), kept open until the end."""
        key = key or self.admin_key
        if key not in self.clients:
            headers = {"Authorization": f"Bearer {key}"}
            self.clients[key] = httpx.Client(base_url=self.url, headers=headers, timeout=60)
        return self.clients[key]

    def close(self) -> None:
        for client in self.clients.values():
            client.close()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _window(n: int, *, seed: int, shovel: str, cycle: str) -> dict[str, Any]:
    """A smooth dig: ψ and r follow smoothsteps (no noise: the service differentiates them)."""
    s = np.linspace(0.0, 1.0, n)
    ease = s * s * (3.0 - 2.0 * s)
    lift = 0.05 * (seed % 5) / 4
    return {
        "psi": (0.2 + (0.6 + lift) * ease).tolist(),
        "r": (9.6 + 1.8 * ease - 0.4 * np.sin(np.pi * s)).tolist(),
        "depth": np.clip(1.6 * np.sin(np.pi * s), 0.0, None).tolist(),
        "dt": 12.0 / n,
        "shovel_id": shovel,
        "cycle_id": cycle,
    }


def _seed(server: Server, tmp: Path) -> None:
    api = server.api()
    checkpoint = Path(default_checkpoint_path())
    with (
        (checkpoint / "manifest.json").open("rb") as m,
        (checkpoint / "model.safetensors").open("rb") as w,
    ):
        resp = api.post(
            "/v1/models", files={"manifest": m, "weights": w}, data={"version": "candidate"}
        )
    resp.raise_for_status()
    server.versions.append("candidate")
    predict = server.api(server.predict_key)
    rng = np.random.default_rng(0)
    for i in range(6):
        body = _window(240, seed=i, shovel=f"shovel-{i % 2 + 1}", cycle=f"cycle-{i}")
        if i % 3 == 2:
            body["model"] = {"name": server.model, "version": "candidate"}
        first = predict.post("/v1/predictions", json=body)
        first.raise_for_status()
        offset = 3e5 if i % 3 == 2 else 0.0
        body["hoist_force"] = (
            np.asarray(first.json()["hoist_force"]) + offset + 4e4 * rng.standard_normal(240)
        ).tolist()
        body["crowd_force"] = (
            np.asarray(first.json()["crowd_force"]) + 2e4 * rng.standard_normal(240)
        ).tolist()
        resp = predict.post("/v1/predictions", json=body)
        resp.raise_for_status()
        server.run_ids.append(resp.json()["id"])
    batch = {
        "windows": [_window(120, seed=10 + k, shovel="shovel-3", cycle=f"b-{k}") for k in range(3)]
    }
    predict.post("/v1/predictions:batch", json=batch).raise_for_status()
    long = predict.post(
        "/v1/predictions", json=_window(4096, seed=99, shovel="shovel-1", cycle="long")
    )
    long.raise_for_status()
    server.long_run = long.json()["id"]
    path = write_test_dataset(tmp / "train.parquet", n_cycles=6)
    with path.open("rb") as f:
        api.post("/v1/datasets", files={"file": ("train.parquet", f)}).raise_for_status()


@pytest.fixture(scope="session")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    tmp = tmp_path_factory.mktemp("browser")
    port = _free_port()
    env = {
        **os.environ,
        "PYTHONPATH": str(ROOT),
        "HPINN_DATA_DIR": str(tmp / "data"),
        "HPINN_DATABASE_URL": f"sqlite:///{tmp / 'data' / 'hpinn.db'}",
        "HPINN_BOOTSTRAP_ADMIN_KEY": ADMIN_KEY,
        "HPINN_JOB_EXECUTOR": "local",
        "HPINN_TORCH_THREADS": "1",
        "HPINN_LOG_LEVEL": "warning",
        "OMP_NUM_THREADS": "1",
    }
    log = (tmp / "server.log").open("wb")
    proc = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "serve", "--host", "127.0.0.1", "--port", str(port)],
        env=env,
        cwd=tmp,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 90
        while True:
            try:
                if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(
                    f"hpinn serve did not become ready: {(tmp / 'server.log').read_text()}"
                )
            time.sleep(0.3)
        admin = httpx.Client(base_url=url, headers={"Authorization": f"Bearer {ADMIN_KEY}"})
        predict_key = admin.post("/v1/keys", json={"scope": "predict", "name": "shift engineer"})
        predict_key.raise_for_status()
        model = admin.get("/v1/models").json()[0]["name"]
        admin.close()
        srv = Server(
            url=url,
            admin_key=ADMIN_KEY,
            predict_key=predict_key.json()["key"],
            model=model,
            versions=[],
        )
        try:
            _seed(srv, tmp)
            yield srv
        finally:
            srv.close()
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()


@dataclass
class Watch:
    """What a browser context did that a page must not: console errors, foreign requests."""

    host: str
    errors: list[str] = field(default_factory=list)
    foreign: list[str] = field(default_factory=list)

    def check(self) -> None:
        assert self.errors == [], f"console errors: {self.errors}"
        assert self.foreign == [], f"requests to other hosts: {self.foreign}"


@pytest.fixture(scope="session")
def browser() -> Iterator[Any]:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        launched = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        try:
            yield launched
        finally:
            launched.close()


@pytest.fixture
def open_context(browser: Any, server: Server) -> Iterator[Any]:
    """``open_context(width, height) -> (context, watch)``; every context is closed after the
    test, and its watch checked: zero console errors, zero requests to another host."""
    made: list[tuple[Any, Watch]] = []
    host = urlparse(server.url).netloc

    def make(width: int = 1280, height: int = 800) -> tuple[Any, Watch]:
        context = browser.new_context(viewport={"width": width, "height": height})
        context.set_default_timeout(20_000)
        watch = Watch(host=host)

        def on_request(request: Any) -> None:
            parsed = urlparse(request.url)
            if parsed.scheme in {"data", "blob", "about"}:
                return
            if parsed.netloc != host:
                watch.foreign.append(request.url)

        def on_page(page: Any) -> None:
            page.on(
                "console",
                lambda m: watch.errors.append(m.text) if m.type == "error" else None,
            )
            page.on("pageerror", lambda e: watch.errors.append(str(e)))

        context.on("request", on_request)
        context.on("page", on_page)
        made.append((context, watch))
        return context, watch

    yield make
    for context, watch in made:
        context.close()
        watch.check()

"""`hpinn serve` end to end in a fresh directory, and the service commands' --help."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from typer.testing import CliRunner

from app.cli import app, service_log_config

ROOT = Path(__file__).resolve().parents[2]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_serve_starts_on_embedded_defaults_in_a_fresh_directory(
    tmp_path: Path, checkpoint: Path
) -> None:
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("HPINN_")}
    # the shipped checkpoint stands in for hpinn/checkpoints/wk55-hpinn (built by a fixture)
    env |= {"HPINN_PORT": str(port), "HPINN_DEFAULT_CHECKPOINT": str(checkpoint)}
    env |= {"OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "serve"],
        cwd=tmp_path,
        env={**env, "PYTHONPATH": str(ROOT)},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        base = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 90
        ready = None
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                ready = httpx.get(f"{base}/readyz", timeout=2)
                break
            except httpx.TransportError:
                time.sleep(0.3)
        assert ready is not None and ready.status_code == 200, ready and ready.text
        assert (tmp_path / "var" / "hpinn.db").is_file()  # SQLite under ./var by default
        assert httpx.get(f"{base}/v1/models", timeout=5).status_code == 401
    finally:
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    key = next(line.strip() for line in out.splitlines() if line.strip().startswith("hpinn_"))
    assert "First start: created an admin API key" in out
    # the service's own INFO notices reach the log, not only uvicorn's
    assert "hpinn.service: registered the default checkpoint as test-hpinn:1" in err
    assert "job recovery at start-up" in err and "job runtime started" in err
    assert key not in err  # the key is printed once, to stdout only


def test_service_log_config_adds_the_hpinn_loggers_at_the_level() -> None:
    config = service_log_config("debug")
    assert config["loggers"]["hpinn"] == {
        "handlers": ["service"],
        "level": "DEBUG",
        "propagate": False,
    }
    assert config["loggers"]["uvicorn"]["handlers"] == ["default"]  # uvicorn's own kept
    assert "%(name)s" in config["formatters"]["service"]["fmt"]


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["serve", "--help"], ["--host", "--port", "--log-level", "/readyz answers 503"]),
        (["keys", "create", "--help"], ["--scope", "predict", "admin"]),
        (["db", "--help"], ["upgrade", "current", "downgrade"]),
        (["worker", "--help"], ["SIGTERM"]),
    ],
)
def test_help_of_the_service_commands(args: list[str], expected: list[str]) -> None:
    result = CliRunner().invoke(app, args, env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    for word in expected:
        assert word in result.output, (word, result.output)


def test_serve_refuses_a_bad_log_level() -> None:
    result = CliRunner().invoke(app, ["serve", "--log-level", "loud"], env={"COLUMNS": "200"})
    assert result.exit_code != 0 and "loud" in result.output

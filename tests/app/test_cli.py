"""`hpinn serve` end to end in a fresh directory, and the service commands' --help."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx
import pytest
import typer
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


def test_help_of_db_lists_wait() -> None:
    result = CliRunner().invoke(app, ["db", "--help"], env={"COLUMNS": "200"})
    assert result.exit_code == 0 and "wait" in result.output


@pytest.mark.parametrize(
    ("args", "choices"),
    [
        (["train", "--help"], ["hpinn|lstm|analytical", "constant|cosine"]),
        (["evaluate", "--help"], ["test|train|all"]),
        (["keys", "create", "--help"], ["predict|admin"]),
    ],
)
def test_options_with_a_fixed_set_of_values_list_them(args: list[str], choices: list[str]) -> None:
    result = CliRunner().invoke(app, args, env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    for choice in choices:
        assert choice in result.output, (choice, result.output)


def test_bad_choice_names_the_option_and_the_choices() -> None:
    result = CliRunner().invoke(app, ["keys", "create", "--scope", "root"])
    assert result.exit_code == 2
    assert "--scope" in result.output and "predict" in result.output


def test_console_script_builds_its_own_app_and_leaves_the_librarys_alone() -> None:
    """The service's commands live on app.cli's Typer app only; the library's set is the same
    whether or not app.cli was imported."""
    import hpinn.cli

    def names(cli: typer.Typer) -> set[str]:
        return {c.name or "" for c in cli.registered_commands} | {
            g.name or "" for g in cli.registered_groups
        }

    library = names(hpinn.cli.build_app())
    assert {"simulate", "plot-cycle", "train", "evaluate", "reproduce"} <= library
    assert not library & {"serve", "db", "keys", "worker"}
    assert names(app) == library | {"serve", "db", "keys", "worker"}


def test_help_imports_neither_torch_nor_the_web_stack() -> None:
    """`hpinn --help` (and a command's --help) stays fast: run in a fresh interpreter and look
    at what it imported."""
    code = (
        "import sys\n"
        "from app.cli import app\n"
        "for args in (['--help'], ['train', '--help'], ['serve', '--help']):\n"
        "    try:\n"
        "        app(args)\n"
        "    except SystemExit:\n"
        "        pass\n"
        "heavy = ('torch', 'matplotlib', 'fastapi', 'uvicorn', 'sqlalchemy')\n"
        "print('IMPORTED', sorted(m for m in heavy if m in sys.modules))\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False
    )
    assert done.returncode == 0, done.stderr
    assert "IMPORTED []" in done.stdout, done.stdout[-500:]


def test_worker_refuses_a_database_whose_schema_is_not_at_head(tmp_path: Path) -> None:
    """A worker never migrates: on an empty database it exits 2 naming the revisions and the
    command that upgrades; once upgraded, the check passes (the worker itself is tested in
    tests/app/test_worker.py)."""
    from app.cli.worker import _check_schema
    from app.core.db import make_engine
    from app.core.migrate import head_revision, upgrade
    from app.core.settings import Settings

    url = f"sqlite:///{tmp_path / 'w.db'}"
    env = {"HPINN_DATABASE_URL": url, "HPINN_DATA_DIR": str(tmp_path / "var")}
    result = CliRunner().invoke(app, ["worker"], env=env)
    assert result.exit_code == 2, result.output
    assert "none (empty database)" in result.output and str(head_revision()) in result.output
    assert "hpinn db upgrade" in result.output
    engine = make_engine(url)
    try:
        upgrade(engine)
    finally:
        engine.dispose()
    _check_schema(Settings(database_url=url, data_dir=tmp_path / "var", _env_file=None))


def test_serve_workers_give_uvicorns_supervisor_a_patient_health_check(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import uvicorn

    from app.cli import serve
    from app.core.settings import Settings

    seen: dict[str, Any] = {}
    monkeypatch.setattr(uvicorn, "run", lambda app, **kwargs: seen.update(kwargs, app=app))
    monkeypatch.setenv("PROMETHEUS_MULTIPROC_DIR", str(tmp_path / "prom"))
    serve._serve_workers(Settings(data_dir=tmp_path), 2, None)
    assert seen["workers"] == 2 and seen["factory"] is True
    # the default 5 s kills a worker busy loading torch or a model on a loaded machine
    assert seen["timeout_worker_healthcheck"] == serve.WORKER_HEALTHCHECK_S >= 30

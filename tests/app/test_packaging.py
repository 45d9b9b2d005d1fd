"""Packaging: Dockerfile, compose file and entry point.

No Docker engine runs on the test machines, so the image is never built here. These tests
check what can be checked without one: the compose file's services, healthchecks and shared
volume; the Dockerfile's base image, pinned CPU torch, non-root user and HEALTHCHECK; the entry
point's shell syntax; and the entry point's database wait (`hpinn db wait`, app.core.wait)
against a real PostgreSQL and an unreachable one.
"""

from __future__ import annotations

import os
import re
import shutil
import socket
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml
from typer.testing import CliRunner

from app.cli import app as cli_app
from app.core import wait

ROOT = Path(__file__).resolve().parents[2]
DOCKERFILE = ROOT / "Dockerfile"
COMPOSE = ROOT / "docker" / "compose.yaml"
ENTRYPOINT = ROOT / "docker" / "entrypoint.sh"
POSTGRES_URL = os.environ.get(
    "HPINN_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test"
)


def _compose() -> dict[str, Any]:
    data = yaml.safe_load(COMPOSE.read_text(encoding="utf-8"))
    assert isinstance(data, dict)
    return data


def _dockerfile_instructions() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) pairs with line continuations joined, comments dropped."""
    text = DOCKERFILE.read_text(encoding="utf-8")
    joined = re.sub(r"\\\n", " ", text)
    out = []
    for line in joined.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        word, _, rest = line.partition(" ")
        out.append((word.upper(), rest.strip()))
    return out


def _db_wait(*args: str) -> int:
    """Exit status of `hpinn db wait ARGS`."""
    return CliRunner().invoke(cli_app, ["db", "wait", *args]).exit_code


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# -- compose -----------------------------------------------------------------------------------


def test_compose_has_postgres_two_replicas_a_proxy_and_two_workers() -> None:
    services = _compose()["services"]
    assert set(services) == {"api-a", "api-b", "proxy", "worker", "postgres"}
    for name in ("api-a", "api-b", "proxy", "postgres"):
        test = services[name]["healthcheck"]["test"]
        assert test and test[0] in {"CMD", "CMD-SHELL"}, name
    assert "pg_isready" in " ".join(services["postgres"]["healthcheck"]["test"])
    for name in ("api-a", "api-b"):  # the proxy sends traffic only to ready replicas
        assert "/readyz" in " ".join(services[name]["healthcheck"]["test"])
    assert services["worker"]["deploy"]["replicas"] == 2
    proxy = services["proxy"]
    assert {d: c["condition"] for d, c in proxy["depends_on"].items()} == {
        "api-a": "service_healthy",
        "api-b": "service_healthy",
    }
    conf = (COMPOSE.parent / "nginx.conf").read_text(encoding="utf-8")
    assert "server api-a:8000" in conf and "server api-b:8000" in conf
    assert "proxy_next_upstream error timeout http_502 http_503" in conf
    assert any(v.endswith(":/etc/nginx/nginx.conf:ro") for v in proxy["volumes"])


def test_compose_replicas_and_workers_share_only_the_database() -> None:
    compose = _compose()
    services = compose["services"]
    api_a, api_b, worker = services["api-a"], services["api-b"], services["worker"]
    assert api_a["command"] == api_b["command"] == ["hpinn", "serve"]
    assert worker["command"] == ["hpinn", "worker"]
    assert api_a["image"] == api_b["image"] == worker["image"]
    urls = set()
    for service in (api_a, api_b, worker):
        env = service["environment"]
        assert env["HPINN_DATABASE_URL"].startswith("postgresql+psycopg://")
        assert "@postgres:5432/" in env["HPINN_DATABASE_URL"]
        assert env["HPINN_JOB_EXECUTOR"] == "worker"  # the API never trains in compose
        assert env["HPINN_ARTIFACTS_URL"] == "db"  # files travel through the database
        assert service["depends_on"]["postgres"]["condition"] == "service_healthy"
        urls.add(env["HPINN_DATABASE_URL"])
    assert len(urls) == 1
    # no volume is shared: each replica has its own cache, the workers none named
    cache_a = {m.split(":")[0] for m in api_a["volumes"]}
    cache_b = {m.split(":")[0] for m in api_b["volumes"]}
    assert cache_a and cache_b and not cache_a & cache_b
    assert "volumes" not in worker
    # the replicas migrate (one at a time); the workers wait until one is healthy
    assert worker["environment"]["HPINN_MIGRATE"] == "0"
    assert worker["depends_on"]["api-a"]["condition"] == "service_healthy"


def test_compose_build_context_points_at_the_dockerfile() -> None:
    build = _compose()["services"]["api-a"]["build"]
    context = (COMPOSE.parent / build["context"]).resolve()
    assert (context / build["dockerfile"]).resolve() == DOCKERFILE


def test_compose_settings_are_settings_the_service_reads() -> None:
    from app.core.settings import Settings

    known = {f"HPINN_{name.upper()}" for name in Settings.model_fields}
    # container-only switches read by docker/entrypoint.sh
    known |= {"HPINN_MIGRATE", "HPINN_DB_WAIT_TIMEOUT"}
    for name in ("api-a", "api-b", "worker"):
        env = _compose()["services"][name]["environment"]
        assert set(env) <= known, set(env) - known
        Settings.model_validate(  # values parse (log level spelling, executor, env)
            {k.removeprefix("HPINN_").lower(): v for k, v in env.items() if k != "HPINN_MIGRATE"}
        )


# -- Dockerfile --------------------------------------------------------------------------------


def test_dockerfile_is_slim_non_root_with_healthcheck_and_cpu_torch() -> None:
    instructions = _dockerfile_instructions()
    froms = [args for word, args in instructions if word == "FROM"]
    args = dict(a.split("=", 1) for word, a in instructions if word == "ARG" and "=" in a)
    assert args["PYTHON_IMAGE"] == "python:3.11-slim"
    assert all(f.startswith("${PYTHON_IMAGE}") for f in froms) and len(froms) == 2
    runs = " ".join(a for word, a in instructions if word == "RUN")
    assert re.search(r"--index-url https://download\.pytorch\.org/whl/cpu torch==2\.13\.0", runs)
    assert "pip install ." in runs and "[dev]" not in runs and "[test]" not in runs
    last_stage = instructions[
        max(i for i, (word, _) in enumerate(instructions) if word == "FROM") :
    ]
    users = [a for word, a in last_stage if word == "USER"]
    assert users and not users[-1].startswith(("root", "0"))
    health = [a for word, a in last_stage if word == "HEALTHCHECK"]
    assert health and "/healthz" in health[0]
    entry = [a for word, a in last_stage if word == "ENTRYPOINT"]
    assert entry and "entrypoint.sh" in entry[0]


def test_dockerfile_points_the_installed_package_at_the_copied_migrations() -> None:
    """app.core.migrate looks beside the package unless HPINN_MIGRATIONS_DIR says otherwise;
    in the image the package lives in site-packages, so the variable must name the copy."""
    instructions = _dockerfile_instructions()
    env = " ".join(a for word, a in instructions if word == "ENV")
    match = re.search(r"HPINN_MIGRATIONS_DIR=(\S+)", env)
    assert match, "HPINN_MIGRATIONS_DIR is not set"
    workdirs = [a for word, a in instructions if word == "WORKDIR"]
    copies = [a.split() for word, a in instructions if word == "COPY" and "migrations" in a]
    assert copies and copies[-1][0] == "migrations"
    target = copies[-1][1]
    resolved = target if target.startswith("/") else f"{workdirs[-1]}/{target.removeprefix('./')}"
    assert match.group(1).rstrip("/") == resolved.rstrip("/")
    assert (ROOT / "migrations" / "env.py").is_file()


def test_dockerfile_copies_only_paths_that_exist_and_are_not_ignored() -> None:
    ignored = {
        line.strip()
        for line in (ROOT / ".dockerignore").read_text(encoding="utf-8").splitlines()
        if line.strip() and not line.startswith("#")
    }
    for word, args in _dockerfile_instructions():
        if word != "COPY" or args.startswith("--from"):
            continue
        *sources, _target = args.split()
        for source in sources:
            assert (ROOT / source).exists(), source
            assert source not in ignored and source.split("/")[0] not in ignored, source


# -- entry point -------------------------------------------------------------------------------


@pytest.mark.skipif(shutil.which("sh") is None, reason="no POSIX shell")
def test_entrypoint_is_valid_posix_shell_and_execs_the_command() -> None:
    subprocess.run(["sh", "-n", str(ENTRYPOINT)], check=True)
    assert os.access(ENTRYPOINT, os.X_OK)
    text = ENTRYPOINT.read_text(encoding="utf-8")
    assert 'exec "$@"' in text and "hpinn db upgrade" in text and "hpinn db wait" in text


@pytest.mark.skipif(shutil.which("sh") is None, reason="no POSIX shell")
def test_entrypoint_runs_wait_then_migration_then_command(tmp_path: Path) -> None:
    """Run the real entry point with a fake `hpinn` on PATH that records its calls."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    log = tmp_path / "calls.log"
    fake = bin_dir / "hpinn"
    fake.write_text(f'#!/bin/sh\necho "hpinn $*" >> {log}\n', encoding="utf-8")
    fake.chmod(0o755)
    env = {"PATH": f"{bin_dir}:/usr/bin:/bin", "HPINN_DATABASE_URL": "postgresql://x@db/y"}
    subprocess.run([str(ENTRYPOINT), "echo", "started"], env=env, check=True, capture_output=True)
    calls = log.read_text(encoding="utf-8").splitlines()
    assert calls[0] == "hpinn db wait --timeout 60"
    assert calls[1] == "hpinn db upgrade"
    log.unlink()
    out = subprocess.run(
        [str(ENTRYPOINT), "echo", "started"],
        env=env | {"HPINN_MIGRATE": "0"},
        check=True,
        capture_output=True,
        text=True,
    )
    assert out.stdout.strip() == "started"
    assert "hpinn db upgrade" not in log.read_text(encoding="utf-8")


# -- database wait -----------------------------------------------------------------------------


def test_wait_for_db_gives_up_on_an_unreachable_database() -> None:
    url = f"postgresql+psycopg://postgres@127.0.0.1:{_free_port()}/none"
    fake_time = [0.0]

    def sleep(seconds: float) -> None:
        fake_time[0] += seconds

    result = wait.wait_for_database(
        url, timeout_s=3.0, interval_s=1.0, clock=lambda: fake_time[0], sleep=sleep
    )
    assert not result.ok
    assert result.attempts == 4  # at t = 0, 1, 2 and 3 s
    assert "connect" in result.last_error.lower() or "refused" in result.last_error.lower()


def test_wait_for_db_rejects_a_malformed_url() -> None:
    with pytest.raises(ValueError, match="HPINN_DATABASE_URL"):
        wait.wait_for_database("not a url")
    assert _db_wait("not a url") == 2
    assert _db_wait() == 2 or os.environ.get("HPINN_DATABASE_URL")


@pytest.mark.postgres
def test_wait_for_db_then_migrate_against_the_local_postgres(tmp_path: Path) -> None:
    """The entry point's logic for real: wait for PostgreSQL, then `alembic upgrade head` into
    a fresh database, twice (the second run is a no-op)."""
    sqlalchemy = pytest.importorskip("sqlalchemy")
    from sqlalchemy.engine import make_url

    maintenance = make_url(POSTGRES_URL)
    probe = wait.wait_for_database(POSTGRES_URL, timeout_s=5.0, interval_s=0.5)
    if not probe.ok:
        if os.environ.get("CI") == "true":
            pytest.fail(f"PostgreSQL unreachable at {POSTGRES_URL}: {probe.last_error}")
        pytest.skip(f"PostgreSQL unreachable at {POSTGRES_URL}: {probe.last_error}")
    name = f"hpinn_entry_{os.getpid()}_{tmp_path.name[-8:]}".lower().replace("-", "_")
    admin = sqlalchemy.create_engine(maintenance, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(sqlalchemy.text(f'CREATE DATABASE "{name}"'))
    url = maintenance.set(database=name).render_as_string(hide_password=False)
    try:
        assert _db_wait("--timeout", "5", url) == 0
        for _ in range(2):
            subprocess.run(
                [sys.executable, "-m", "alembic", "-x", f"url={url}", "upgrade", "head"],
                cwd=ROOT,
                check=True,
                capture_output=True,
            )
        engine = sqlalchemy.create_engine(url)
        with engine.connect() as conn:
            tables = set(sqlalchemy.inspect(conn).get_table_names())
            version = conn.execute(sqlalchemy.text("SELECT version_num FROM alembic_version"))
            head = version.scalar_one()
        engine.dispose()
        assert {"datasets", "training_jobs"} <= tables
        assert head >= "0002"
    finally:
        with admin.connect() as conn:
            conn.execute(sqlalchemy.text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()

"""`hpinn serve`: run the prediction service (and the log configuration it shares with the
worker)."""

from __future__ import annotations

import copy
from typing import Annotated, Any, Literal

import typer

__all__ = ["LogLevel", "register", "serve", "service_log_config"]

LogLevel = Literal["debug", "info", "warning", "error", "critical"]


def service_log_config(level: str) -> dict[str, Any]:
    """uvicorn's logging configuration plus the service's own ``hpinn`` loggers at ``level``
    (to stderr, ``LEVEL:    hpinn.service: message``), so that start-up notices (registered
    default model, job recovery, NOT READY reasons) are visible, not only warnings."""
    # in the body: uvicorn is needed only by the commands that run the service
    from uvicorn.config import LOGGING_CONFIG

    config = copy.deepcopy(LOGGING_CONFIG)
    config["formatters"]["service"] = {
        "()": "uvicorn.logging.DefaultFormatter",
        "fmt": "%(levelprefix)s %(name)s: %(message)s",
        "use_colors": None,
    }
    config["handlers"]["service"] = {
        "formatter": "service",
        "class": "logging.StreamHandler",
        "stream": "ext://sys.stderr",
    }
    config["loggers"]["hpinn"] = {
        "handlers": ["service"],
        "level": level.upper(),
        "propagate": False,
    }
    return config


def serve(
    host: Annotated[
        str | None, typer.Option(help="Interface to bind (default HPINN_HOST, 127.0.0.1).")
    ] = None,
    port: Annotated[
        int | None, typer.Option(min=1, max=65535, help="Port (default HPINN_PORT, 8000).")
    ] = None,
    log_level: Annotated[
        LogLevel | None, typer.Option(help="Log level (default HPINN_LOG_LEVEL, info).")
    ] = None,
    workers: Annotated[
        int,
        typer.Option(
            min=1,
            max=64,
            help="Worker processes sharing the port (more than 1: /metrics aggregates them "
            "through PROMETHEUS_MULTIPROC_DIR, a fresh temporary directory when unset).",
        ),
    ] = 1,
) -> None:
    """Start the prediction service on the HPINN_* settings (SQLite and the shipped model by
    default).

    At start-up it migrates the database, prints a first admin API key when none exists
    (authentication on), registers the default checkpoint with alias production and warms it,
    and runs training jobs in spawned processes (HPINN_JOB_EXECUTOR=local). Without a default
    model it still starts, and /readyz answers 503 with the reason.
    """
    # in the body: `hpinn --help` must not import the web stack or torch
    import uvicorn

    from app.core.settings import Settings
    from app.main import create_app

    given = {"host": host, "port": port, "log_level": log_level}
    # validated like the environment; only the options given count as set explicitly
    settings = _checked_settings(
        lambda: Settings.model_validate({k: v for k, v in given.items() if v is not None})
    )
    _check_database(settings)
    if workers > 1:
        _serve_workers(settings, workers, log_level)
        return
    uvicorn.run(
        create_app(settings),
        host=settings.host,
        port=settings.port,
        log_level=settings.log_level,
        log_config=service_log_config(settings.log_level),
        server_header=False,
    )


WORKER_HEALTHCHECK_S = 60
"""Seconds a ``--workers`` process may take to answer uvicorn's supervisor (its ping)."""


def _serve_workers(settings: Any, workers: int, log_level: str | None) -> None:
    """uvicorn with ``workers`` processes, each building the app from the environment."""
    import os
    import tempfile
    from pathlib import Path

    import uvicorn

    if log_level is not None:
        os.environ["HPINN_LOG_LEVEL"] = log_level  # the workers read the environment
    given = os.environ.get("PROMETHEUS_MULTIPROC_DIR")
    metrics_dir = Path(given) if given else Path(tempfile.mkdtemp(prefix="hpinn-metrics-"))
    metrics_dir.mkdir(parents=True, exist_ok=True)
    for stale in metrics_dir.glob("*.db"):  # values of an earlier run of this server
        stale.unlink()
    os.environ["PROMETHEUS_MULTIPROC_DIR"] = str(metrics_dir)
    uvicorn.run(
        "app.main:create_app_from_environment",
        factory=True,
        workers=workers,
        # uvicorn's supervisor kills a worker that does not answer its ping within this many
        # seconds (default 5), resetting every connection it holds; a worker busy importing
        # torch, loading a model or predicting a big batch on a loaded machine can miss 5 s
        timeout_worker_healthcheck=WORKER_HEALTHCHECK_S,
        host=settings.host,
        port=settings.port,
        log_level=settings.log_level,
        log_config=service_log_config(settings.log_level),
        server_header=False,
    )


def _checked_settings(build: Any) -> Any:
    """The settings, or exit 2 with one line per invalid setting (no traceback)."""
    from pydantic import ValidationError

    try:
        return build()
    except ValidationError as exc:
        for err in exc.errors():
            loc = ".".join(str(p) for p in err.get("loc", ()))
            name = f"HPINN_{loc.upper()}" if loc else "settings"
            msg = str(err.get("msg", "invalid")).removeprefix("Value error, ")
            typer.echo(f"hpinn: invalid setting {name}: {msg}", err=True)
        raise typer.Exit(2) from None


def _check_database(settings: Any) -> None:
    """Exit 2 with one line when the database cannot be reached within
    HPINN_DATABASE_CONNECT_TIMEOUT_S."""
    from app.core.db import DatabaseUnreachable, check_connection, make_engine

    engine = make_engine(settings.database_url, connect_timeout=settings.database_connect_timeout_s)
    try:
        check_connection(engine)
    except DatabaseUnreachable as exc:
        typer.echo(f"hpinn: {exc}", err=True)
        raise typer.Exit(2) from None
    finally:
        engine.dispose()


def register(app: typer.Typer) -> None:
    """Add ``hpinn serve`` to ``app``."""
    app.command("serve")(serve)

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
    settings = Settings.model_validate({k: v for k, v in given.items() if v is not None})
    uvicorn.run(
        create_app(settings),
        host=settings.host,
        port=settings.port,
        log_level=settings.log_level,
        log_config=service_log_config(settings.log_level),
    )


def register(app: typer.Typer) -> None:
    """Add ``hpinn serve`` to ``app``."""
    app.command("serve")(serve)

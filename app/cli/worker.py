"""`hpinn worker`: run jobs (training, long trajectory optimisations; the compose 'worker'):
procrastinate's worker on PostgreSQL with HPINN_JOB_EXECUTOR=worker, the in-process claim loop
otherwise."""

from __future__ import annotations

from typing import Any

import typer

from app.cli.serve import service_log_config

__all__ = ["register", "worker"]


def worker() -> None:
    """Run jobs (training, and optimize jobs: long trajectory optimisations) until SIGTERM (the
    compose 'worker'): with PostgreSQL and HPINN_JOB_EXECUTOR=worker procrastinate hands them
    out (LISTEN/NOTIFY, retries, stalled-worker detection); otherwise the database is polled."""
    # in the body: `hpinn --help` must not import the service or torch
    import logging.config

    from app.core.settings import get_settings
    from app.jobs.worker import run_worker

    settings = get_settings()
    _check_schema(settings)
    config = service_log_config(settings.log_level)
    # procrastinate logs each task at INFO (a periodic one every 10 s): its warnings only
    config["loggers"]["procrastinate"] = {
        "handlers": ["service"],
        "level": "WARNING",
        "propagate": False,
    }
    logging.config.dictConfig(config)
    run_worker(settings)


def _check_schema(settings: Any) -> None:
    """Exit 2 with one line when the database cannot be reached or its schema is not at this
    release's head: a worker never migrates (``hpinn serve`` or ``hpinn db upgrade`` does), and
    a worker on an older schema would fail on its first job instead of at start-up."""
    from app.cli.serve import _check_database
    from app.core.db import make_engine
    from app.core.migrate import current_revision, head_revision

    _check_database(settings)
    engine = make_engine(settings.database_url, connect_timeout=settings.database_connect_timeout_s)
    try:
        current, head = current_revision(engine), head_revision()
    finally:
        engine.dispose()
    if current != head:
        typer.echo(
            f"hpinn: the database schema is at revision {current or 'none (empty database)'}, "
            f"this worker needs {head}: run `hpinn db upgrade` (or start `hpinn serve` once, "
            "which upgrades it) with the same HPINN_DATABASE_URL, then start the worker",
            err=True,
        )
        raise typer.Exit(2)


def register(app: typer.Typer) -> None:
    """Add ``hpinn worker`` to ``app``."""
    app.command("worker")(worker)

"""`hpinn worker`: run jobs (training, long trajectory optimisations; the compose 'worker'):
procrastinate's worker on PostgreSQL with HPINN_JOB_EXECUTOR=worker, the in-process claim loop
otherwise."""

from __future__ import annotations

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
    config = service_log_config(settings.log_level)
    # procrastinate logs each task at INFO (a periodic one every 10 s): its warnings only
    config["loggers"]["procrastinate"] = {
        "handlers": ["service"],
        "level": "WARNING",
        "propagate": False,
    }
    logging.config.dictConfig(config)
    run_worker(settings)


def register(app: typer.Typer) -> None:
    """Add ``hpinn worker`` to ``app``."""
    app.command("worker")(worker)

"""`hpinn worker`: run jobs (training, long trajectory optimisations) claimed from the database
(the compose 'worker')."""

from __future__ import annotations

import typer

from app.cli.serve import service_log_config

__all__ = ["register", "worker"]


def worker() -> None:
    """Run jobs (training, and optimize jobs: long trajectory optimisations) claimed from the
    database until SIGTERM (the compose 'worker')."""
    # in the body: `hpinn --help` must not import the service or torch
    import logging.config

    from app.core.settings import get_settings
    from app.jobs.worker import run_worker

    settings = get_settings()
    logging.config.dictConfig(service_log_config(settings.log_level))
    run_worker(settings)


def register(app: typer.Typer) -> None:
    """Add ``hpinn worker`` to ``app``."""
    app.command("worker")(worker)

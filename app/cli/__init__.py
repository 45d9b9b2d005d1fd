"""Entry point of the ``hpinn`` console script: the library's commands plus the service's.

`build_app` makes a Typer app of its own, adds the library's commands with
`hpinn.cli.register` (simulate, plot-cycle, train, evaluate, reproduce) and then the
service's, one module per group (`SERVICE_MODULES`):

* ``hpinn serve [--host --port --log-level]`` (`app.cli.serve`) — migrate, then run the API
  with uvicorn (the service's ``hpinn.*`` loggers at the log level, beside uvicorn's).
* ``hpinn db upgrade [REVISION]`` / ``db current`` / ``db downgrade REVISION`` / ``db wait``
  (`app.cli.db`).
* ``hpinn keys create --scope predict|admin [--name]`` / ``keys list`` / ``keys revoke ID``
  (`app.cli.keys`).
* ``hpinn worker`` (`app.cli.worker`) — run training jobs claimed from the database
  (``HPINN_JOB_EXECUTOR=worker``).

Each reads the ``HPINN_*`` settings (the README's settings table). Command modules import
only typer at import time and the rest in their command bodies, so that ``hpinn --help``
imports neither torch nor the web stack.
"""

from __future__ import annotations

import importlib

import typer

import hpinn.cli
from app.cli.serve import service_log_config

__all__ = ["SERVICE_MODULES", "app", "build_app", "main", "service_log_config"]

SERVICE_MODULES: tuple[str, ...] = ("app.cli.serve", "app.cli.db", "app.cli.keys", "app.cli.worker")
"""The service's command modules; each has ``register(app)``."""


def build_app() -> typer.Typer:
    """The ``hpinn`` command line: the library's commands, then the service's."""
    cli = typer.Typer(
        name="hpinn",
        help=hpinn.cli.HELP,
        no_args_is_help=True,
        add_completion=False,
        pretty_exceptions_enable=False,
    )
    hpinn.cli.register(cli)
    for name in SERVICE_MODULES:
        importlib.import_module(name).register(cli)
    return cli


app = build_app()


def main() -> None:
    """Console-script entry point."""
    app()

"""The library's commands of the ``hpinn`` command line; `register` adds them to a Typer app.

The console script is `app.cli` (the service's package): it builds its own Typer app, calls
``register(app)`` for the library's commands, and adds the service's (`serve`, `db`, `keys`,
`worker`). The library never imports the service, and nothing here changes a Typer object it
did not receive. ``python -m hpinn.cli`` runs the library's commands alone.

A command module (one per command) defines ``register(app: typer.Typer) -> None``; to add
one, add its module name to `COMMAND_MODULES`. Modules import only typer and the standard
library at import time, and the rest inside their command bodies: ``hpinn --help`` imports
every command module, and must not pay for torch.
"""

from __future__ import annotations

import importlib

import typer

__all__ = ["COMMAND_MODULES", "build_app", "main", "register"]

COMMAND_MODULES: tuple[str, ...] = (
    "hpinn.cli.simulate",
    "hpinn.cli.plot_cycle",
    "hpinn.cli.train",
    "hpinn.cli.evaluate",
    "hpinn.cli.reproduce",
    "hpinn.cli.predict",
    "hpinn.cli.calibrate",
    "hpinn.cli.identify",
    "hpinn.cli.robustness",
    "hpinn.cli.plan",
)
"""The library's command modules, in ``--help`` order; each has ``register(app)``."""

HELP = "HPINN: physics-informed load prediction for electric cable shovels."


def register(app: typer.Typer) -> None:
    """Add every library command (`COMMAND_MODULES`) to ``app``."""
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(app)


def build_app() -> typer.Typer:
    """A Typer app with the library's commands only."""
    app = typer.Typer(
        name="hpinn",
        help=HELP,
        no_args_is_help=True,
        add_completion=False,
        pretty_exceptions_enable=False,
    )
    register(app)
    return app


def main() -> None:
    """``python -m hpinn.cli``: the library's commands without the service's."""
    build_app()()

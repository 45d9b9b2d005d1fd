"""The ``hpinn`` command line: a thin shell around the library and the service.

Each sub-module registers its own commands; this module only assembles them.
"""

from __future__ import annotations

import typer

from hpinn.cli import db, evaluate, keys, reproduce, serve, simulate, train

__all__ = ["app", "main"]

app = typer.Typer(
    name="hpinn",
    help="HPINN: physics-informed load prediction for electric cable shovels.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

for _module in (simulate, train, evaluate, reproduce, serve, db, keys):
    _module.register(app)


def main() -> None:
    """Entry point of the ``hpinn`` console script."""
    app()

"""The ``hpinn`` command line: a thin shell around the library and the service.

Each sub-module registers its own commands; this module only assembles them. The service
commands (`serve`, `db`, `keys`, `worker`) are added by `app.cli`, the console script's entry
point, so that the library never imports the web service.
"""

from __future__ import annotations

import typer

from hpinn.cli import evaluate, predict, reproduce, robustness, simulate, train

__all__ = ["app", "main"]

app = typer.Typer(
    name="hpinn",
    help="HPINN: physics-informed load prediction for electric cable shovels.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

for _module in (simulate, train, evaluate, reproduce, predict, robustness):
    _module.register(app)


def main() -> None:
    """Entry point of the ``hpinn`` console script."""
    app()

"""`hpinn db`: the database schema (Alembic migrations) and the container's start-up wait."""

from __future__ import annotations

import os
from typing import TYPE_CHECKING, Annotated

import typer

if TYPE_CHECKING:
    from sqlalchemy import Engine

__all__ = ["db_app", "register", "settings_engine"]

db_app = typer.Typer(help="Database schema (Alembic migrations).", no_args_is_help=True)


def settings_engine() -> Engine:
    """An engine on HPINN_DATABASE_URL (the settings)."""
    # in the body (as every import of the service below): `hpinn --help` stays light
    from app.core.db import make_engine
    from app.core.settings import get_settings

    return make_engine(get_settings().database_url)


@db_app.command("upgrade")
def db_upgrade(
    revision: Annotated[str, typer.Argument(help="Target revision.")] = "head",
) -> None:
    """Migrate the database (HPINN_DATABASE_URL) up to REVISION (default: head)."""
    from app.core.migrate import current_revision, upgrade

    engine = settings_engine()
    upgrade(engine, revision)
    typer.echo(f"database at revision {current_revision(engine)}")


@db_app.command("current")
def db_current() -> None:
    """Print the revision the database is at, and the newest one."""
    from app.core.migrate import current_revision, head_revision

    typer.echo(
        f"current: {current_revision(settings_engine()) or '<empty>'}  head: {head_revision()}"
    )


@db_app.command("downgrade")
def db_downgrade(
    revision: Annotated[str, typer.Argument(help="Target revision ('base' empties it).")],
) -> None:
    """Migrate the database down to REVISION."""
    from app.core.migrate import current_revision, downgrade

    engine = settings_engine()
    downgrade(engine, revision)
    typer.echo(f"database at revision {current_revision(engine) or '<empty>'}")


@db_app.command("wait")
def db_wait(
    url: Annotated[
        str | None,
        typer.Argument(help="Database URL (default: HPINN_DATABASE_URL, as the service reads it)."),
    ] = None,
    timeout: Annotated[float, typer.Option(min=0, help="Seconds to wait.")] = 60.0,
    interval: Annotated[float, typer.Option(min=0, help="Seconds between two tries.")] = 1.0,
) -> None:
    """Wait until the database answers SELECT 1 (the container's entry point runs it before
    `hpinn db upgrade`). Exit status 0 once it answers, 1 when the time passed (the last
    connection error is printed), 2 when the URL is missing or malformed. SQLite URLs return at
    once."""
    from app.core.wait import wait_for_database

    target = url if url is not None else os.environ.get("HPINN_DATABASE_URL", "")
    if not target:
        typer.echo(
            "db wait: no database URL; set HPINN_DATABASE_URL or pass it as an argument",
            err=True,
        )
        raise typer.Exit(code=2)
    try:
        result = wait_for_database(target, timeout_s=timeout, interval_s=interval)
    except ValueError as exc:
        typer.echo(f"db wait: {exc}", err=True)
        raise typer.Exit(code=2) from exc
    if not result.ok:
        typer.echo(
            f"db wait: database not reachable after {result.elapsed_s:.0f} s "
            f"({result.attempts} attempts): {result.last_error}",
            err=True,
        )
        raise typer.Exit(code=1)
    typer.echo(f"db wait: database ready after {result.attempts} attempt(s)", err=True)


def register(app: typer.Typer) -> None:
    """Add the ``hpinn db`` group to ``app``."""
    app.add_typer(db_app, name="db")

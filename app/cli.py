"""Entry point of the ``hpinn`` console script: the library's commands plus the service's.

Service commands (each reads the ``HPINN_*`` settings, see the README's settings table):

* ``hpinn serve [--host --port --log-level]`` — migrate, then run the API with uvicorn (the
  service's ``hpinn.*`` loggers at the log level, beside uvicorn's).
* ``hpinn db upgrade [REVISION]`` / ``hpinn db current`` / ``hpinn db downgrade REVISION``.
* ``hpinn keys create --scope predict|admin [--name]`` / ``hpinn keys list`` /
  ``hpinn keys revoke ID``.
* ``hpinn worker`` — run training jobs claimed from the database (``HPINN_JOB_EXECUTOR=worker``).
"""

from __future__ import annotations

import copy
from typing import TYPE_CHECKING, Annotated, Any, Literal

import typer

from hpinn.cli import app

if TYPE_CHECKING:
    from sqlalchemy import Engine

__all__ = ["app", "main"]

db_app = typer.Typer(help="Database schema (Alembic migrations).", no_args_is_help=True)
keys_app = typer.Typer(help="API keys (stored hashed; a key is shown once).", no_args_is_help=True)


LogLevel = Literal["debug", "info", "warning", "error", "critical"]


def service_log_config(level: str) -> dict[str, Any]:
    """uvicorn's logging configuration plus the service's own ``hpinn`` loggers at ``level``
    (to stderr, ``LEVEL:    hpinn.service: message``), so that start-up notices (registered
    default model, job recovery, NOT READY reasons) are visible, not only warnings."""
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


@app.command()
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
    import uvicorn

    from app.core.settings import Settings
    from app.main import create_app

    given = {"host": host, "port": port, "log_level": log_level}
    # validated like the environment; only the options given count as set explicitly
    settings = _checked_settings(
        lambda: Settings.model_validate({k: v for k, v in given.items() if v is not None})
    )
    _check_database(settings)
    uvicorn.run(
        create_app(settings),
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


def _engine() -> Engine:
    from app.core.db import make_engine
    from app.core.settings import get_settings

    return make_engine(get_settings().database_url)


@db_app.command("upgrade")
def db_upgrade(
    revision: Annotated[str, typer.Argument(help="Target revision.")] = "head",
) -> None:
    """Migrate the database (HPINN_DATABASE_URL) up to REVISION (default: head)."""
    from app.core.migrate import current_revision, upgrade

    engine = _engine()
    upgrade(engine, revision)
    typer.echo(f"database at revision {current_revision(engine)}")


@db_app.command("current")
def db_current() -> None:
    """Print the revision the database is at, and the newest one."""
    from app.core.migrate import current_revision, head_revision

    typer.echo(f"current: {current_revision(_engine()) or '<empty>'}  head: {head_revision()}")


@db_app.command("downgrade")
def db_downgrade(
    revision: Annotated[str, typer.Argument(help="Target revision ('base' empties it).")],
) -> None:
    """Migrate the database down to REVISION."""
    from app.core.migrate import current_revision, downgrade

    engine = _engine()
    downgrade(engine, revision)
    typer.echo(f"database at revision {current_revision(engine) or '<empty>'}")


@keys_app.command("create")
def keys_create(
    scope: Annotated[str, typer.Option(help="predict (predictions, reads) or admin (all).")],
    name: Annotated[str, typer.Option(help="A label for the key.")] = "api key",
) -> None:
    """Create an API key and print it (once; only its hash is stored)."""
    from app.core.db import make_session_factory, session_scope
    from app.core.errors import ServiceError
    from app.core.migrate import upgrade
    from app.keys.service import create_key

    engine = _engine()
    upgrade(engine)
    try:
        with session_scope(make_session_factory(engine)) as session:
            created = create_key(session=session, scope=scope, name=name)
            key_id = created.key.id
    except ServiceError as exc:
        raise typer.BadParameter(exc.detail, param_hint="--scope") from exc
    typer.echo(f"id {key_id} scope {scope}: {created.plaintext}")


@keys_app.command("list")
def keys_list() -> None:
    """List keys (id, scope, prefix, name, created, revoked); never the keys themselves."""
    from app.core.db import make_session_factory, session_scope
    from app.keys.service import list_keys

    with session_scope(make_session_factory(_engine())) as session:
        for k in list_keys(session=session):
            revoked = k.revoked_at.isoformat() if k.revoked_at else "-"
            typer.echo(
                f"{k.id}\t{k.scope}\thpinn_{k.prefix}_…\t{k.name}\t{k.created_at.isoformat()}"
                f"\trevoked: {revoked}"
            )


@keys_app.command("revoke")
def keys_revoke(key_id: Annotated[int, typer.Argument(help="Id from `hpinn keys list`.")]) -> None:
    """Revoke a key: requests with it get 401 from then on."""
    from app.core.db import make_session_factory, session_scope
    from app.core.errors import NotFound
    from app.keys.service import revoke_key

    try:
        with session_scope(make_session_factory(_engine())) as session:
            revoke_key(session=session, key_id=key_id)
    except NotFound as exc:
        raise typer.BadParameter(exc.detail, param_hint="KEY_ID") from exc
    typer.echo(f"revoked key {key_id}")


@app.command()
def worker() -> None:
    """Run training jobs claimed from the database until SIGTERM (the compose 'worker')."""
    import logging.config

    from app.core.settings import get_settings
    from app.jobs.worker import run_worker

    settings = get_settings()
    logging.config.dictConfig(service_log_config(settings.log_level))
    run_worker(settings)


app.add_typer(db_app, name="db")
app.add_typer(keys_app, name="keys")


def main() -> None:
    """Console-script entry point."""
    app()


if __name__ == "__main__":
    main()

"""`hpinn keys`: create, list and revoke API keys (stored hashed; a key is shown once)."""

from __future__ import annotations

from typing import Annotated

import typer

from app.cli.db import settings_engine
from app.keys.scopes import Scope

__all__ = ["keys_app", "register"]

keys_app = typer.Typer(help="API keys (stored hashed; a key is shown once).", no_args_is_help=True)


@keys_app.command("create")
def keys_create(
    scope: Annotated[Scope, typer.Option(help="predict (predictions, reads) or admin (all).")],
    name: Annotated[str, typer.Option(help="A label for the key.")] = "api key",
) -> None:
    """Create an API key and print it (once; only its hash is stored)."""
    # in the body (as every import of the service below): `hpinn --help` stays light
    from app.core.db import make_session_factory, session_scope
    from app.core.errors import ServiceError
    from app.core.migrate import upgrade
    from app.keys.service import create_key

    engine = settings_engine()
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

    with session_scope(make_session_factory(settings_engine())) as session:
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
        with session_scope(make_session_factory(settings_engine())) as session:
            revoke_key(session=session, key_id=key_id)
    except NotFound as exc:
        raise typer.BadParameter(exc.detail, param_hint="KEY_ID") from exc
    typer.echo(f"revoked key {key_id}")


def register(app: typer.Typer) -> None:
    """Add the ``hpinn keys`` group to ``app``."""
    app.add_typer(keys_app, name="keys")

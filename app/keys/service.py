"""API-key service functions (keyword-only, taking the session; the caller commits).

A key reads ``hpinn_<prefix>_<secret>``: ``prefix`` (8 url-safe characters) identifies the row,
``secret`` (43 characters, 256 bits from :mod:`secrets`) makes it unguessable. The database holds
``sha256(key)`` only; the presented key's hash is compared with :func:`hmac.compare_digest`.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
from collections.abc import Sequence
from dataclasses import dataclass

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.core.db import utcnow
from app.core.errors import Conflict, InvalidInput, NotFound
from app.keys.models import ApiKey
from app.keys.scopes import SCOPES, Scope

__all__ = [
    "SCOPES",
    "CreatedKey",
    "Scope",
    "authenticate",
    "count_keys",
    "create_key",
    "hash_key",
    "key_format_error",
    "list_keys",
    "revoke_key",
]

_PREFIX = "hpinn_"


@dataclass(frozen=True)
class CreatedKey:
    """A new key: ``plaintext`` is shown once and never stored."""

    key: ApiKey
    plaintext: str


def hash_key(plaintext: str) -> str:
    """Hex sha256 of a presented key."""
    return hashlib.sha256(plaintext.encode("utf-8")).hexdigest()


def _split(plaintext: str) -> str | None:
    """The prefix of a well-formed key, else None."""
    if not plaintext.startswith(_PREFIX):
        return None
    rest = plaintext[len(_PREFIX) :]
    prefix, sep, secret = rest.partition("_")
    if not sep or len(prefix) != 8 or len(secret) < 16:
        return None
    return prefix


def key_format_error(plaintext: str) -> str | None:
    """Why ``plaintext`` is not a well-formed key, or None when it is one."""
    if _split(plaintext) is None or not plaintext.isascii() or not plaintext.isprintable():
        return (
            "a key must read hpinn_<8 characters>_<at least 16 characters> (printable ASCII, "
            "no '_' in the 8 characters); create one with `hpinn keys create` or leave the "
            "setting empty for a random key"
        )
    return None


def _new_prefix() -> str:
    # token_hex keeps the prefix free of "_" (which separates prefix and secret)
    return secrets.token_hex(4)


def create_key(
    *, session: Session, scope: str, name: str, plaintext: str | None = None
) -> CreatedKey:
    """Create a key of ``scope`` (predict|admin) named ``name``.

    Args:
        plaintext: use this key instead of a random one (deployment bootstrap); it must have
            the form ``hpinn_<8 hex>_<secret of >= 16 characters>``.

    Raises:
        InvalidInput: unknown scope or malformed ``plaintext``.
    """
    if scope not in SCOPES:
        raise InvalidInput("scope", f"scope must be one of {', '.join(SCOPES)}, got {scope!r}")
    if plaintext is None:
        prefix = _new_prefix()
        plaintext = f"{_PREFIX}{prefix}_{secrets.token_urlsafe(32)}"
    else:
        found = _split(plaintext)
        if found is None:
            raise InvalidInput(
                "plaintext",
                "a supplied key must read hpinn_<8 characters>_<at least 16 characters>",
            )
        prefix = found
    key = ApiKey(name=name, scope=scope, prefix=prefix, key_hash=hash_key(plaintext))
    session.add(key)
    session.flush()
    return CreatedKey(key=key, plaintext=plaintext)


def authenticate(*, session: Session, presented: str) -> ApiKey | None:
    """The active key matching ``presented``, or None (unknown, malformed or revoked)."""
    prefix = _split(presented)
    if prefix is None:
        return None
    key = session.scalars(select(ApiKey).where(ApiKey.prefix == prefix)).one_or_none()
    if key is None or not hmac.compare_digest(key.key_hash, hash_key(presented)):
        return None
    if key.revoked_at is not None:
        return None
    return key


def list_keys(*, session: Session, include_revoked: bool = True) -> Sequence[ApiKey]:
    """All keys, oldest first."""
    stmt = select(ApiKey).order_by(ApiKey.id)
    if not include_revoked:
        stmt = stmt.where(ApiKey.revoked_at.is_(None))
    return session.scalars(stmt).all()


def count_keys(*, session: Session) -> int:
    """Number of keys ever created (revoked ones included)."""
    return int(session.scalar(select(func.count()).select_from(ApiKey)) or 0)


def revoke_key(*, session: Session, key_id: int) -> ApiKey:
    """Revoke key ``key_id`` (idempotent).

    Raises:
        NotFound: unknown id.
        Conflict: the key is the last active admin key.
    """
    key = session.get(ApiKey, key_id)
    if key is None:
        raise NotFound(f"no API key with id {key_id}")
    if key.revoked_at is None:
        if key.scope == "admin":
            others = session.scalar(
                select(func.count())
                .select_from(ApiKey)
                .where(ApiKey.scope == "admin", ApiKey.revoked_at.is_(None), ApiKey.id != key.id)
            )
            if not others:
                raise Conflict(
                    f"API key {key_id} is the last active admin key; create another admin key "
                    "before revoking it, or nobody can manage the service any more"
                )
        key.revoked_at = utcnow()
        session.flush()
    return key

"""Request authentication: who is calling, and may they?

Keys travel in ``Authorization: Bearer <key>`` or, equivalently, ``X-API-Key: <key>``. Scopes:
``predict`` (predictions and every read) and ``admin`` (registry, datasets, jobs, keys; implies
``predict``). No key or an unknown/revoked key -> 401; a key without the needed scope -> 403.
With ``HPINN_AUTH_ENABLED=false`` every request acts as an anonymous admin (logged loudly at
start-up).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from sqlalchemy.orm import Session
from starlette.requests import HTTPConnection

from app.core.errors import Forbidden, Unauthorized
from app.keys.service import Scope, authenticate

__all__ = [
    "ANONYMOUS_ADMIN",
    "Principal",
    "authorize",
    "extract_key",
    "missing_key",
    "resolve_principal",
    "unknown_key",
]

_RANK: dict[str, int] = {"predict": 1, "admin": 2}


@dataclass(frozen=True)
class Principal:
    """The caller: ``key_id`` is None only when authentication is disabled."""

    key_id: int | None
    name: str
    scope: Scope

    def allows(self, required: Scope) -> bool:
        """True when this principal's scope covers ``required`` (admin implies predict)."""
        return _RANK[self.scope] >= _RANK[required]


ANONYMOUS_ADMIN = Principal(key_id=None, name="anonymous (auth disabled)", scope="admin")


def extract_key(conn: HTTPConnection) -> str | None:
    """The presented key from ``Authorization: Bearer`` or ``X-API-Key``, else None."""
    header = conn.headers.get("authorization")
    if header:
        scheme, _, value = header.partition(" ")
        if scheme.lower() == "bearer" and value.strip():
            return value.strip()
    api_key = conn.headers.get("x-api-key")
    if api_key and api_key.strip():
        return api_key.strip()
    return None


def resolve_principal(
    *, session: Session, conn: HTTPConnection, auth_enabled: bool, cache: Any = None
) -> Principal:
    """Authenticate the request. Raises Unauthorized (missing, malformed, unknown or revoked).

    ``cache``: the app's :class:`app.core.serving.ServingCache` (a known key costs one small
    query, which also reads the registry's alias stamp, kept in ``conn.state.alias_stamp``).
    """
    if not auth_enabled:
        return ANONYMOUS_ADMIN
    presented = extract_key(conn)
    if presented is None:
        raise missing_key()
    if cache is not None:
        principal, stamp = cache.principal(session, presented)
        conn.state.alias_stamp = stamp
        if principal is None:
            raise unknown_key()
        return principal
    key = authenticate(session=session, presented=presented)
    if key is None:
        raise unknown_key()
    scope: Scope = "admin" if key.scope == "admin" else "predict"
    return Principal(key_id=key.id, name=key.name, scope=scope)


def missing_key() -> Unauthorized:
    """The refusal of a request without a key."""
    return Unauthorized(
        "an API key is required: send 'Authorization: Bearer <key>' or 'X-API-Key: <key>'"
    )


def unknown_key() -> Unauthorized:
    """The refusal of a key that is unknown, malformed or revoked."""
    return Unauthorized("the API key is unknown or revoked")


def authorize(principal: Principal, required: Scope) -> Principal:
    """Return ``principal`` if it holds ``required``; else raise Forbidden naming the scope."""
    if not principal.allows(required):
        raise Forbidden(
            f"this endpoint needs an API key of scope {required!r}; yours is {principal.scope!r}"
        )
    return principal

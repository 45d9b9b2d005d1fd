"""Dashboard sessions and CSRF tokens.

A browser holds one cookie, ``hpinn_session``: an ``itsdangerous`` timestamp-signed payload
``{"k": key_id | None, "n": nonce}``. The signature uses a secret generated once and stored in
``<data_dir>/dashboard_secret`` (mode 0600), so sessions survive restarts and are shared by
replicas that share the data directory. A cookie is:

* signed in when ``k`` names an API key that is still active (checked on every request: revoking
  the key ends all its sessions at once) and the signature is younger than
  :data:`SESSION_MAX_AGE_S`;
* anonymous (``k`` None) before sign-in: it carries only the nonce that the sign-in form's CSRF
  token is bound to.

Cookie attributes: ``HttpOnly``, ``SameSite=Strict``, ``Path=/``, ``Max-Age`` = the session's
lifetime, and ``Secure`` when the request arrived over HTTPS (behind a TLS-terminating proxy,
run uvicorn with ``--proxy-headers`` so the scheme is seen).

CSRF: every state-changing form carries ``csrf_token`` = HMAC-SHA256(secret, "csrf:" + nonce),
compared in constant time; a new nonce is drawn at sign-in and sign-out, so a token from
before does not carry over.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from itsdangerous import BadSignature, URLSafeTimedSerializer
from sqlalchemy.orm import Session
from starlette.requests import HTTPConnection
from starlette.responses import Response

from app.core.auth import ANONYMOUS_ADMIN, Principal
from app.keys.models import ApiKey
from app.keys.service import Scope

__all__ = [
    "COOKIE",
    "SESSION_MAX_AGE_S",
    "BrowserSession",
    "SessionSigner",
    "load_secret",
]

COOKIE = "hpinn_session"
SESSION_MAX_AGE_S = 8 * 3600
"""Lifetime of a dashboard session (one shift): after it, sign in again."""
_SECRET_FILE = "dashboard_secret"


def load_secret(data_dir: Path) -> bytes:
    """The signing secret in ``data_dir``, created (32 random bytes, mode 0600) if absent."""
    path = data_dir / _SECRET_FILE
    if not path.exists():
        data_dir.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        try:
            os.write(fd, secrets.token_hex(32).encode("ascii"))
        finally:
            os.close(fd)
    return path.read_bytes().strip()


@dataclass(frozen=True)
class BrowserSession:
    """What a request's cookie says: the nonce and, when signed in, the principal."""

    nonce: str
    principal: Principal | None
    fresh: bool  # True when no valid cookie came with the request (a new one must be set)


class SessionSigner:
    """Signs and reads session cookies and derives CSRF tokens from one secret."""

    def __init__(self, secret: bytes, *, max_age_s: int = SESSION_MAX_AGE_S) -> None:
        self._secret = secret
        self._serializer = URLSafeTimedSerializer(secret, salt="hpinn-dashboard-session")
        self.max_age_s = max_age_s

    def csrf_token(self, nonce: str) -> str:
        """The CSRF token bound to ``nonce``."""
        return hmac.new(self._secret, f"csrf:{nonce}".encode(), hashlib.sha256).hexdigest()

    def check_csrf(self, nonce: str, presented: str | None) -> bool:
        """True when ``presented`` is the token of ``nonce``."""
        return presented is not None and hmac.compare_digest(self.csrf_token(nonce), presented)

    def _payload(self, conn: HTTPConnection) -> dict[str, Any] | None:
        raw = conn.cookies.get(COOKIE)
        if not raw:
            return None
        try:
            data = self._serializer.loads(raw, max_age=self.max_age_s)
        except BadSignature:  # includes SignatureExpired
            return None
        if not isinstance(data, dict) or not isinstance(data.get("n"), str):
            return None
        return data

    def read(self, conn: HTTPConnection, *, session: Session, auth_enabled: bool) -> BrowserSession:
        """The browser session of ``conn``; with authentication disabled everyone is the
        anonymous admin (the cookie then only carries the CSRF nonce)."""
        data = self._payload(conn)
        if data is None:
            nonce = secrets.token_urlsafe(16)
            principal = ANONYMOUS_ADMIN if not auth_enabled else None
            return BrowserSession(nonce=nonce, principal=principal, fresh=True)
        nonce = data["n"]
        if not auth_enabled:
            return BrowserSession(nonce=nonce, principal=ANONYMOUS_ADMIN, fresh=False)
        key_id = data.get("k")
        principal = None
        if isinstance(key_id, int):
            key = session.get(ApiKey, key_id)
            if key is not None and key.revoked_at is None:
                scope: Scope = "admin" if key.scope == "admin" else "predict"
                principal = Principal(key_id=key.id, name=key.name, scope=scope)
        return BrowserSession(nonce=nonce, principal=principal, fresh=False)

    def issue(self, response: Response, conn: HTTPConnection, *, key_id: int | None) -> str:
        """Set a new session cookie (a new nonce) on ``response``; returns the nonce."""
        nonce = secrets.token_urlsafe(16)
        self.set_cookie(response, conn, key_id=key_id, nonce=nonce)
        return nonce

    def set_cookie(
        self, response: Response, conn: HTTPConnection, *, key_id: int | None, nonce: str
    ) -> None:
        """Write the cookie for ``key_id`` and ``nonce``."""
        value = self._serializer.dumps({"k": key_id, "n": nonce})
        response.set_cookie(
            COOKIE,
            value,
            max_age=self.max_age_s,
            path="/",
            httponly=True,
            samesite="strict",
            secure=conn.url.scheme == "https",
        )

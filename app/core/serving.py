"""Request-path caches of API keys and model selections, checked against the database on
every request with ONE small query (so a revocation or an alias move takes effect at once).

Without them a prediction loads its API key row and then the model, alias and version rows
(and their lazy relationships, the manifest's JSON) through the ORM on every request. Here:

* **API keys.** A key that authenticated once is remembered by the sha256 of the presented
  text (never the text) with its id, name and scope. Each request still asks the database
  whether that key id is active (``revoked_at IS NULL``): a revoked key is refused on its
  very next request, in this process or any other replica, and forgotten.
* **Model selections.** What a selection (name and version, or name and alias) resolves to
  is remembered as a :class:`ServedVersion` snapshot (a version row is immutable). A
  selection by alias is valid only while the registry's alias stamp — the number of
  ``model_alias_events`` rows and the largest id among them — is the one it was resolved
  under. Every alias move (promotion, rollback, creation; ``app.registry.service.move_alias``)
  adds such a row in its own transaction, so the first request that reads the committed move
  resolves afresh: the registry never serves the version an alias has left. (The count as
  well as the largest id: on PostgreSQL two moves may commit out of id order.)

The stamp and the key's state come from one ``SELECT`` of three scalar subqueries
(:meth:`ServingCache.check`). With an engine, the checks are coalesced
(:meth:`ServingCache.check_soon`): a checker thread runs them, and one query answers every
request that asked before it began — so each request still sees everything committed before
it arrived, and concurrent requests share one query.

**Verified at the commit.** A request whose key is remembered and whose model selection is
cached under the latest stamp read (:meth:`ServingCache.presume`) need not wait for a check
before its prediction: it is served *presuming* that the key is still active and the stamp
unchanged, and the group commit that stores its run verifies both in its own transaction,
before its inserts (:meth:`ServingCache.verify`, the same one statement per group, made by
``app.predictions.writer``). A run whose key was revoked or whose alias stamp moved is not
stored; its request is answered as a checked request would be (401 for the revoked key, the
prediction of the version the alias names now). The check is made later than before — after
the prediction, not before it — so it still sees everything committed before the request
arrived: a revocation or an alias move takes effect on the very next request, as before,
and a lone request saves the check's round trip to the checker thread and the database.
"""

from __future__ import annotations

import hashlib
import threading
from collections.abc import Sequence
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any

from sqlalchemy import Connection, Engine, bindparam, text
from sqlalchemy.orm import Session

from app.core.auth import ANONYMOUS_ADMIN, Principal
from app.core.dbapi import fetch_one
from app.keys.service import authenticate
from app.registry.models import ModelVersion
from app.registry.runtime import manifest_digest
from app.registry.service import ModelSelection, resolve_version

__all__ = [
    "AliasMoved",
    "KeyRevoked",
    "ModelName",
    "Presumed",
    "ServedVersion",
    "ServingCache",
    "Stamp",
]

Stamp = tuple[int, int]
"""(number of alias events, largest alias-event id): moves when any alias moves."""

_MAX_ENTRIES = 256

_CHECK = text(
    "SELECT (SELECT count(id) FROM model_alias_events), "
    "(SELECT coalesce(max(id), 0) FROM model_alias_events), "
    "(SELECT count(id) FROM api_keys WHERE id = :key_id AND revoked_at IS NULL)"
)
"""The alias stamp and whether a key is active: one statement, built once (plain SQL, the
same on SQLite and PostgreSQL; ~0.1 ms against ~0.7 ms for the ORM select)."""

_STAMP = text(
    "SELECT (SELECT count(id) FROM model_alias_events), "
    "(SELECT coalesce(max(id), 0) FROM model_alias_events)"
)
_ACTIVE = text("SELECT id FROM api_keys WHERE id IN :ids AND revoked_at IS NULL").bindparams(
    bindparam("ids", expanding=True)
)
_CHECKER_IDLE_S = 60.0


def _read_state(connection: Connection, ids: Sequence[int]) -> tuple[tuple[int, int], set[int]]:
    """The alias stamp and which of the key ids ``ids`` are active, read in ``connection``:
    one statement for at most one key (the common case of a lone request; on SQLite on the
    DB-API cursor, the same statement: ``app.core.dbapi``), else two."""
    if len(ids) <= 1:
        count, last, alive = fetch_one(connection, _CHECK, {"key_id": ids[0] if ids else -1})
        active = set(ids) if alive else set()
    else:
        count, last = connection.execute(_STAMP).one()
        active = set(connection.execute(_ACTIVE, {"ids": ids}).scalars())
    return (int(count), int(last)), active


def _digest(presented: str) -> str:
    return hashlib.sha256(presented.encode("utf-8")).hexdigest()


@dataclass(frozen=True)
class ModelName:
    """The ``model`` of a :class:`ServedVersion` (``.name``, as ``ModelVersion.model``)."""

    name: str


@dataclass(frozen=True)
class ServedVersion:
    """A registry version as a request serves it: the row's values, read once (a version row
    never changes), with what the request path derives from its manifest."""

    id: int
    model: ModelName
    version: str
    kind: str
    sha256: str
    manifest: dict[str, Any]
    storage_path: str
    manifest_sha256: str
    extras: dict[str, Any] = field(default_factory=dict, compare=False)
    """Per-version values the request path derives once (``serving shovel``, bounds)."""

    @property
    def model_name(self) -> str:
        return self.model.name

    @classmethod
    def of(cls, row: ModelVersion) -> ServedVersion:
        return cls(
            id=row.id,
            model=ModelName(row.model.name),
            version=row.version,
            kind=row.kind,
            sha256=row.sha256,
            manifest=row.manifest,
            storage_path=row.storage_path,
            manifest_sha256=manifest_digest(row.manifest),
        )


@dataclass(frozen=True)
class _Check:
    stamp: Stamp
    key_active: bool


class KeyRevoked(Exception):  # noqa: N818
    """The key a request was served under presumption was found inactive at its commit."""


class AliasMoved(Exception):  # noqa: N818
    """The alias stamp a request was served under presumption had moved at its commit."""


@dataclass(frozen=True, eq=False)
class Presumed:
    """What a request served without a check before its prediction presumed
    (:meth:`ServingCache.presume`), verified by the group commit of its run
    (:meth:`ServingCache.verify`)."""

    cache: ServingCache
    key_id: int | None
    """The key that must still be active (None: authentication is off)."""
    stamp: Stamp
    """The alias stamp its model selection was cached under."""
    by_alias: bool
    """The selection follows an alias (a pinned version does not depend on the stamp)."""


class ServingCache:
    """The caches of one application (module docstring); thread-safe.

    Args:
        engine: the database of :meth:`check_soon` (the coalesced checks, made by a thread of
            their own); None: each request's check is its own query (:meth:`check`).
    """

    def __init__(self, engine: Engine | None = None) -> None:
        self._lock = threading.Lock()
        self._keys: dict[str, Principal] = {}
        self._versions: dict[tuple[str, str | None, str | None], tuple[Stamp | None, Any]] = {}
        self._engine = engine
        self._cond = threading.Condition()
        self._waiting: list[tuple[int | None, Future[_Check]]] = []
        self._checker: threading.Thread | None = None
        self._stamp: Stamp | None = None  # the latest alias stamp a check read

    def _saw(self, stamp: Stamp) -> None:
        self._stamp = stamp

    # -- the coalesced checks ---------------------------------------------------------------

    def check_soon(self, key_id: int | None) -> Future[_Check]:
        """:meth:`check`, coalesced: a checker thread makes the checks, and ONE query answers
        every request that asked before it began (so each still sees what was committed
        before it arrived, and 32 concurrent requests cost one or two queries, not 32)."""
        assert self._engine is not None, "ServingCache(engine) for check_soon"
        future: Future[_Check] = Future()
        with self._cond:
            self._waiting.append((key_id, future))
            if self._checker is None or not self._checker.is_alive():
                self._checker = threading.Thread(
                    target=self._check_loop, name="hpinn-serving-checks", daemon=True
                )
                self._checker.start()
            self._cond.notify()
        return future

    def _check_loop(self) -> None:
        assert self._engine is not None
        while True:
            with self._cond:
                while not self._waiting:
                    if not self._cond.wait(timeout=_CHECKER_IDLE_S) and not self._waiting:
                        self._checker = None  # idle: ends; the next check starts another
                        return
                waiting, self._waiting = self._waiting, []
            try:
                ids = sorted({k for k, _ in waiting if k is not None})
                with self._engine.connect() as connection:
                    stamp, active = _read_state(connection, ids)
                self._saw(stamp)
                for key_id, future in waiting:
                    future.set_result(_Check(stamp=stamp, key_active=key_id in active))
            except Exception as exc:  # the database is unreachable: each request fails alike
                for _, future in waiting:
                    if not future.done():
                        future.set_exception(exc)

    def cached_version(self, selection: ModelSelection, stamp: Stamp) -> ServedVersion | None:
        """What ``selection`` resolved to under ``stamp``, if cached (never queries)."""
        key = (selection.name, selection.version, selection.alias)
        with self._lock:
            hit = self._versions.get(key)
        if hit is not None and (selection.version is not None or hit[0] == stamp):
            served: ServedVersion = hit[1]
            return served
        return None

    # -- the request path -------------------------------------------------------------------

    @staticmethod
    def check(session: Session, key_id: int | None) -> _Check:
        """The alias stamp and whether key ``key_id`` is active, in one query."""
        row = session.connection().execute(_CHECK, {"key_id": -1 if key_id is None else key_id})
        count, last, active = row.one()
        return _Check(stamp=(int(count), int(last)), key_active=key_id is not None and bool(active))

    # -- served under presumption, verified at the commit ---------------------------------

    def presume(
        self, presented: str | None, selection: ModelSelection
    ) -> tuple[Principal, Presumed] | None:
        """The remembered key ``presented`` names (``None``: authentication is off, the
        anonymous admin) and what a request presumes when ``selection`` is cached under the
        latest stamp read — or None when either is not known without a query (a first use, a
        selection not cached, no check made yet): then the request is checked before its
        prediction, as before."""
        stamp = self._stamp
        if stamp is None:
            return None
        principal: Principal | None = None
        if presented is not None:
            with self._lock:
                principal = self._keys.get(_digest(presented))
            if principal is None:
                return None
        if self.cached_version(selection, stamp) is None:
            return None
        presumed = Presumed(
            cache=self,
            key_id=principal.key_id if principal is not None else None,
            stamp=stamp,
            by_alias=selection.version is None,
        )
        return principal or ANONYMOUS_ADMIN, presumed

    def verify(
        self, connection: Connection, presumed: Sequence[Presumed]
    ) -> list[Exception | None]:
        """Whether each presumption still holds, read in ``connection`` (the group commit's
        transaction, before its inserts) by one statement of the stamp and the keys' states:
        per presumption None, :class:`KeyRevoked` or :class:`AliasMoved`. A revoked key is
        forgotten."""
        ids = sorted({p.key_id for p in presumed if p.key_id is not None})
        stamp, active = _read_state(connection, ids)
        self._saw(stamp)
        verdicts: list[Exception | None] = []
        for p in presumed:
            if p.key_id is not None and p.key_id not in active:
                verdicts.append(KeyRevoked(f"API key {p.key_id} is no longer active"))
                self.forget_key(p.key_id)
            elif p.by_alias and p.stamp != stamp:
                verdicts.append(AliasMoved(f"the alias stamp moved from {p.stamp} to {stamp}"))
            else:
                verdicts.append(None)
        return verdicts

    def forget_key(self, key_id: int) -> None:
        """Forget every remembered presentation of key ``key_id`` (revoked)."""
        with self._lock:
            for digest in [d for d, p in self._keys.items() if p.key_id == key_id]:
                del self._keys[digest]

    def known_key(self, presented: str) -> tuple[str, Principal | None]:
        """The digest of ``presented`` and the key it authenticated as before, if remembered
        (never queries: the key's state is still to be checked, :meth:`settle`)."""
        digest = _digest(presented)
        with self._lock:
            return digest, self._keys.get(digest)

    def settle(self, digest: str, known: Principal, checked: _Check) -> Principal | None:
        """``known`` if ``checked`` says it is still active; else forget it (revoked since)
        and return None."""
        if checked.key_active:
            return known
        with self._lock:
            self._keys.pop(digest, None)
        return None

    def principal(self, session: Session, presented: str) -> tuple[Principal | None, Stamp]:
        """The active key ``presented`` names (None: unknown, malformed or revoked) and the
        alias stamp read in the same query."""
        digest, known = self.known_key(presented)
        key_id = known.key_id if known is not None else None
        if self._engine is not None:  # one query for every request waiting meanwhile
            checked = self.check_soon(key_id).result()
        else:
            checked = self.check(session, key_id)
        if known is not None:
            return self.settle(digest, known, checked), checked.stamp
        key = authenticate(session=session, presented=presented)
        if key is None:
            return None, checked.stamp
        principal = Principal(
            key_id=key.id, name=key.name, scope="admin" if key.scope == "admin" else "predict"
        )
        with self._lock:
            if len(self._keys) >= _MAX_ENTRIES:
                self._keys.clear()
            self._keys[digest] = principal
        return principal, checked.stamp

    def version(self, session: Session, selection: ModelSelection, stamp: Stamp) -> ServedVersion:
        """What ``selection`` resolves to under alias stamp ``stamp`` (read by :meth:`check` or
        :meth:`principal` after the request arrived; on a miss the version is resolved in
        ``session`` and remembered under that stamp).

        Raises:
            NotFound, InvalidInput: as :func:`app.registry.service.resolve_version` (not
                cached).
        """
        key = (selection.name, selection.version, selection.alias)
        by_alias = selection.version is None
        cached = self.cached_version(selection, stamp)
        if cached is not None:
            return cached
        served = ServedVersion.of(resolve_version(session=session, selection=selection))
        with self._lock:
            if len(self._versions) >= _MAX_ENTRIES:
                self._versions.clear()
            self._versions[key] = (stamp if by_alias else None, served)
        return served

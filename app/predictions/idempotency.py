"""Idempotent prediction requests (the ``Idempotency-Key`` header).

A client that loses an answer (a replica killed while it replied, a timeout) retries the same
request with the same key, on any replica: the first run stored under that key answers it,
and nothing is predicted or stored twice. The key is scoped by API key (two callers may use
the same string); the run keeps the sha256 of the request body, and a key sent again with a
different body is refused (409) rather than answered with the other request's run. Two
concurrent tries with one key race on the unique index ``ux_prediction_runs_idempotency_key``:
the loser's flush fails, it rolls back and answers with the winner's run.

A replay is the stored run as ``GET /v1/predictions/{id}`` returns it (outputs as stored),
with the original ``id``, ``created_at``, ``latency_ms`` and ``warnings``; the response carries
``Idempotent-Replayed: true``.
"""

from __future__ import annotations

import hashlib
from dataclasses import replace

from pydantic import BaseModel
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.core.db import rollback
from app.core.errors import Conflict
from app.predictions import service
from app.predictions.models import PredictionRun, PredictionWindow
from app.predictions.queries import stored_window_results
from app.predictions.schemas import WindowResult
from app.predictions.storage import model_ref

__all__ = ["predict_once", "request_fingerprint", "scoped_key"]


def scoped_key(key: str, api_key_id: int | None) -> str:
    """The stored form of a client's key: per API key (``0``: authentication disabled)."""
    return f"{api_key_id or 0}:{key}"


def request_fingerprint(body: BaseModel | bytes) -> str:
    """sha256 of the request body: a JSON body as parsed (field order and number spelling do
    not matter), an Arrow body as sent (its bytes)."""
    raw = body if isinstance(body, bytes) else body.model_dump_json().encode()
    return hashlib.sha256(raw).hexdigest()


def _stored(session: Session, key: str) -> PredictionRun | None:
    return session.scalar(select(PredictionRun).where(PredictionRun.idempotency_key == key))


def _replay(session: Session, run: PredictionRun, fingerprint: str) -> service.PredictionOutcome:
    if run.request_sha256 != fingerprint:
        raise Conflict(
            f"the Idempotency-Key was already used for a different request (run {run.id}): "
            "send a new key with each new request, and the same key only to retry one"
        )
    rows = session.scalars(
        select(PredictionWindow)
        .where(PredictionWindow.run_id == run.id)
        .order_by(PredictionWindow.position)
    ).all()
    stored = stored_window_results(run, rows, inputs=False)
    results = [WindowResult.model_validate({k: v for k, v in w.items() if k != "inputs"})
               for w in stored]  # fmt: skip
    return service.PredictionOutcome(
        run=run, model=model_ref(run), results=results, warnings=list(run.warnings or []),
        replayed=True,
    )  # fmt: skip


def predict_once(
    call: service.PredictionCall,
    means: service.ServiceMeans,
    *,
    session: Session,
    key: str | None,
    body: BaseModel | bytes,
) -> service.PredictionOutcome:
    """:func:`app.predictions.service.predict` of ``call``, once per ``key``: without a key, a
    plain prediction; with one, the run stored under it when there is one, else a new run
    stored under it (in the request's own transaction: the unique key decides a race).

    Raises:
        Conflict: ``key`` was used for a request with another body (409).
        and whatever :func:`~app.predictions.service.predict` raises.
    """
    if key is None:
        return service.predict(call, means, session=session)
    scoped = scoped_key(key, call.api_key_id)
    fingerprint = request_fingerprint(body)
    earlier = _stored(session, scoped)
    if earlier is not None:
        return _replay(session, earlier, fingerprint)
    try:
        return service.predict(
            replace(call, idempotency=(scoped, fingerprint)),
            replace(means, defer_store=False),  # its own transaction: the key decides a race
            session=session,
        )
    except IntegrityError:  # a concurrent try with the same key stored its run first
        rollback(session)
        winner = _stored(session, scoped)
        if winner is None:
            raise
        return _replay(session, winner, fingerprint)

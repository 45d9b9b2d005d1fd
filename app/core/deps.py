"""FastAPI dependencies, as ``Annotated`` aliases so route signatures read like prose.

* ``SessionDep`` — a SQLAlchemy session for the request. Routes that write commit explicitly
  (``app.core.db.commit``) *before* returning, so a stored row always goes with its response;
  anything left uncommitted is rolled back when the request ends.
* ``SettingsDep``, ``StateDep``, ``MetricsDep``, ``ModelCacheDep``.
* ``PrincipalDep`` — the authenticated caller (any scope); ``PredictKeyDep`` — scope predict or
  admin; ``AdminKeyDep`` — scope admin.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, Request
from sqlalchemy.orm import Session

from app.core.auth import Principal, authorize, resolve_principal
from app.core.db import rollback
from app.core.metrics import Metrics
from app.core.settings import Settings
from app.core.state import AppState
from app.registry.runtime import ModelCache

__all__ = [
    "AdminKeyDep",
    "MetricsDep",
    "ModelCacheDep",
    "PredictKeyDep",
    "PrincipalDep",
    "SessionDep",
    "SettingsDep",
    "StateDep",
    "get_state",
]


def get_state(request: Request) -> AppState:
    """The :class:`AppState` of the app serving ``request``."""
    state: AppState = request.app.state.hpinn
    return state


StateDep = Annotated[AppState, Depends(get_state)]


def _settings(state: StateDep) -> Settings:
    return state.settings


def _metrics(state: StateDep) -> Metrics:
    return state.metrics


def _model_cache(state: StateDep) -> ModelCache:
    return state.model_cache


def _session(state: StateDep) -> Iterator[Session]:
    session = state.session_factory()
    try:
        yield session
    finally:
        if session.in_transaction():
            rollback(session)
        session.close()


SettingsDep = Annotated[Settings, Depends(_settings)]
MetricsDep = Annotated[Metrics, Depends(_metrics)]
ModelCacheDep = Annotated[ModelCache, Depends(_model_cache)]
SessionDep = Annotated[Session, Depends(_session)]


def _principal(request: Request, session: SessionDep, settings: SettingsDep) -> Principal:
    state: AppState = request.app.state.hpinn
    principal = resolve_principal(
        session=session, conn=request, auth_enabled=settings.auth_enabled, cache=state.serving
    )
    request.state.principal = principal
    return principal


PrincipalDep = Annotated[Principal, Depends(_principal)]


def _predict_key(principal: PrincipalDep) -> Principal:
    return authorize(principal, "predict")


def _admin_key(principal: PrincipalDep) -> Principal:
    return authorize(principal, "admin")


PredictKeyDep = Annotated[Principal, Depends(_predict_key)]
AdminKeyDep = Annotated[Principal, Depends(_admin_key)]

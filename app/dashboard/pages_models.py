"""Dashboard pages of the model registry: models, versions, aliases and the audit log;
admin: promote and roll back an alias behind a confirmation."""

from __future__ import annotations

from collections.abc import Callable
from typing import Annotated, Any

from fastapi import APIRouter, Form, Request
from fastapi.responses import HTMLResponse, Response
from sqlalchemy.orm import Session

from app.core.db import commit
from app.core.deps import SessionDep, StateDep
from app.core.errors import InvalidInput, ServiceError
from app.dashboard import service
from app.dashboard.web import (
    AdminDep,
    BrowserDep,
    CsrfField,
    SignerDep,
    UserDep,
    redirect,
    render,
    require_csrf,
)
from app.registry import service as registry
from app.registry.models import ModelAlias

__all__ = ["router"]

router = APIRouter(include_in_schema=False)


# --- models -------------------------------------------------------------------------------


@router.get("/dashboard/models", response_class=HTMLResponse)
def models(
    request: Request,
    session: SessionDep,
    state: StateDep,
    browser: BrowserDep,
    signer: SignerDep,
    _user: UserDep,
) -> HTMLResponse:
    listed = registry.list_models(session=session)
    rollback_to = {
        (m.name, a.alias): service.previous_version(session=session, model_id=m.id, alias=a.alias)
        for m in listed
        for a in m.aliases
    }
    return render(
        request,
        "models.html",
        browser=browser,
        signer=signer,
        state=state,
        models=listed,
        rollback_to=rollback_to,
        audit=service.audit_log(session=session),
    )


@router.get("/dashboard/models/confirm", response_class=HTMLResponse)
def confirm_alias(
    request: Request,
    session: SessionDep,
    state: StateDep,
    browser: BrowserDep,
    signer: SignerDep,
    _admin: AdminDep,
    action: str,
    name: str,
    alias: str,
    version: str | None = None,
) -> Response:
    model = registry.get_model(session=session, name=name)
    current = next((a.version.version for a in model.aliases if a.alias == alias), None)
    if action == "rollback":
        target = service.previous_version(session=session, model_id=model.id, alias=alias)
        if target is None:
            return redirect("/dashboard/models", error=f"{name}:{alias} has nothing to undo")
    elif action == "promote":
        if not version:
            raise InvalidInput("version", "choose the version to move the alias to")
        target = registry.get_version(session=session, name=name, version=version).version
    else:
        raise InvalidInput("action", "action must be promote or rollback")
    return render(
        request,
        "confirm.html",
        browser=browser,
        signer=signer,
        state=state,
        action=action,
        name=name,
        alias=alias,
        current=current,
        target=target,
    )


def _change_alias(
    session: Session, state: Any, alias: str, change: Callable[[], ModelAlias]
) -> tuple[str | None, str | None]:
    """Move ``alias`` by ``change`` (a registry call returning the alias row), warm its new
    target and commit: ``(target version, None)``, or ``(None, error detail)`` rolled back."""
    try:
        row = change()
        target = row.version.version
        registry.warm_alias_target(
            state.model_cache, state.settings.data_dir, row.version, alias=alias
        )
        commit(session)
    except ServiceError as exc:
        session.rollback()
        return None, exc.detail
    return target, None


@router.post("/dashboard/models/promote")
def promote(
    session: SessionDep,
    state: StateDep,
    browser: BrowserDep,
    signer: SignerDep,
    admin: AdminDep,
    name: Annotated[str, Form()],
    alias: Annotated[str, Form()],
    version: Annotated[str, Form()],
    csrf_token: CsrfField = None,
) -> Response:
    require_csrf(signer, browser, csrf_token)
    _, error = _change_alias(
        session,
        state,
        alias,
        lambda: registry.move_alias(
            session=session, name=name, alias=alias, version=version, key_id=admin.key_id
        ),
    )
    if error is not None:
        return redirect("/dashboard/models", error=error)
    return redirect("/dashboard/models", flash=f"{name}:{alias} now points at version {version}")


@router.post("/dashboard/models/rollback")
def rollback(
    session: SessionDep,
    state: StateDep,
    browser: BrowserDep,
    signer: SignerDep,
    admin: AdminDep,
    name: Annotated[str, Form()],
    alias: Annotated[str, Form()],
    csrf_token: CsrfField = None,
) -> Response:
    require_csrf(signer, browser, csrf_token)
    target, error = _change_alias(
        session,
        state,
        alias,
        lambda: registry.rollback_alias(
            session=session, name=name, alias=alias, key_id=admin.key_id
        ),
    )
    if error is not None:
        return redirect("/dashboard/models", error=error)
    return redirect("/dashboard/models", flash=f"{name}:{alias} rolled back to version {target}")

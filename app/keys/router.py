"""Key management over HTTP (admin scope): create, list, revoke."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, status

from app.core.db import commit
from app.core.deps import AdminKeyDep, SessionDep
from app.keys import service
from app.keys.models import ApiKey
from app.keys.schemas import KeyCreate, KeyCreated, KeyOut

__all__ = ["router"]

router = APIRouter(prefix="/v1/keys", tags=["keys"])
KeyId = Annotated[int, Path(ge=1, le=2**31 - 1, description="id of the key")]


def key_out(key: ApiKey) -> KeyOut:
    return KeyOut(
        id=key.id,
        name=key.name,
        scope=key.scope,
        prefix=key.prefix,
        created_at=key.created_at,
        revoked_at=key.revoked_at,
    )


@router.post("", response_model=KeyCreated, status_code=status.HTTP_201_CREATED)
def create_key(body: KeyCreate, session: SessionDep, _key: AdminKeyDep) -> KeyCreated:
    created = service.create_key(session=session, scope=body.scope, name=body.name)
    out = KeyCreated(**key_out(created.key).model_dump(), key=created.plaintext)
    commit(session)
    return out


@router.get("", response_model=list[KeyOut])
def list_keys(session: SessionDep, _key: AdminKeyDep) -> list[KeyOut]:
    return [key_out(k) for k in service.list_keys(session=session)]


@router.delete("/{key_id}", response_model=KeyOut, summary="Revoke a key")
def revoke_key(key_id: KeyId, session: SessionDep, _key: AdminKeyDep) -> KeyOut:
    key = service.revoke_key(session=session, key_id=key_id)
    out = key_out(key)
    commit(session)
    return out

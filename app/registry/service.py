"""Registry service functions (keyword-only, taking the session; the caller commits).

Storage: a version's files live in ``<data_dir>/models/<name>/<version>/`` (``manifest.json``
and ``model.safetensors`` only). :func:`register_version` copies a checkpoint there through a
temporary directory, re-verifies the copy's sha256 and only then adds the row; if the
transaction later rolls back (``app.core.db.commit``/``session_scope``), an
``on_rollback`` callback removes the files again, so files and rows are stored together or not
at all.

Versions are immutable: registering ``(name, version)`` twice is a Conflict. Aliases
(``production``, ``staging``, ...) are movable; each move is recorded, and
:func:`rollback_alias` moves an alias back to where its last move took it from.
"""

from __future__ import annotations

import re
import shutil
import uuid
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, selectinload

from app.core.db import on_rollback, utcnow
from app.core.errors import Conflict, FieldError, InvalidInput, NotFound
from app.registry.models import AliasEvent, ModelAlias, ModelVersion, RegisteredModel
from hpinn.checkpoint import MANIFEST_FILE, WEIGHTS_FILE, CheckpointError, verify

__all__ = [
    "ModelSelection",
    "find_version_by_sha",
    "get_model",
    "get_version",
    "list_models",
    "list_versions",
    "move_alias",
    "register_version",
    "resolve_version",
    "rollback_alias",
    "version_dir",
]

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,99}$")
_ALIAS = re.compile(r"^[a-z][a-z0-9_-]{0,63}$")


@dataclass(frozen=True)
class ModelSelection:
    """Which model serves a request: ``name`` plus ``version`` or ``alias`` (not both)."""

    name: str
    version: str | None = None
    alias: str | None = None


def _check_name(value: str, field: str) -> str:
    if not _NAME.match(value) or value in {".", ".."}:
        raise InvalidInput(
            field,
            f"{field} {value!r} is not allowed: use 1-100 letters, digits, '.', '_' or '-', "
            "starting with a letter or digit",
        )
    return value


def _check_alias(value: str, field: str = "alias") -> str:
    if not _ALIAS.match(value):
        raise InvalidInput(
            field,
            f"alias {value!r} is not allowed: use 1-64 lower-case letters, digits, '_' or '-', "
            "starting with a letter",
        )
    return value


def version_dir(data_dir: Path, name: str, version: str) -> Path:
    """Where the files of ``name``/``version`` are stored."""
    return data_dir / "models" / name / version


def get_model(*, session: Session, name: str) -> RegisteredModel:
    """The model called ``name``; NotFound names the field ``model.name``."""
    model = session.scalars(
        select(RegisteredModel).where(RegisteredModel.name == name)
    ).one_or_none()
    if model is None:
        raise NotFound(
            f"no model named {name!r}", errors=[FieldError("model.name", "unknown model")]
        )
    return model


def list_models(*, session: Session) -> Sequence[RegisteredModel]:
    """Every model with its aliases, by name."""
    stmt = (
        select(RegisteredModel)
        .options(
            selectinload(RegisteredModel.aliases).selectinload(ModelAlias.version),
            selectinload(RegisteredModel.versions),
        )
        .order_by(RegisteredModel.name)
    )
    return session.scalars(stmt).all()


def list_versions(*, session: Session, name: str) -> Sequence[ModelVersion]:
    """The versions of model ``name``, oldest first."""
    model = get_model(session=session, name=name)
    stmt = select(ModelVersion).where(ModelVersion.model_id == model.id).order_by(ModelVersion.id)
    return session.scalars(stmt).all()


def get_version(*, session: Session, name: str, version: str) -> ModelVersion:
    """Version ``version`` of model ``name``; NotFound names ``model.version``."""
    model = get_model(session=session, name=name)
    row = session.scalars(
        select(ModelVersion).where(
            ModelVersion.model_id == model.id, ModelVersion.version == version
        )
    ).one_or_none()
    if row is None:
        raise NotFound(
            f"model {name!r} has no version {version!r}",
            errors=[FieldError("model.version", "unknown version")],
        )
    return row


def _alias_row(*, session: Session, model: RegisteredModel, alias: str) -> ModelAlias | None:
    return session.scalars(
        select(ModelAlias).where(ModelAlias.model_id == model.id, ModelAlias.alias == alias)
    ).one_or_none()


def resolve_version(*, session: Session, selection: ModelSelection) -> ModelVersion:
    """The version a selection names, following an alias. NotFound names the field at fault
    (``model.name``, ``model.version`` or ``model.alias``)."""
    if selection.version is not None and selection.alias is not None:
        raise InvalidInput("model", "give model.version or model.alias, not both")
    if selection.version is not None:
        return get_version(session=session, name=selection.name, version=selection.version)
    alias = selection.alias or "production"
    model = get_model(session=session, name=selection.name)
    row = _alias_row(session=session, model=model, alias=alias)
    if row is None:
        raise NotFound(
            f"model {selection.name!r} has no alias {alias!r}",
            errors=[FieldError("model.alias", "unknown alias")],
        )
    return row.version


def find_version_by_sha(*, session: Session, name: str, sha256: str) -> ModelVersion | None:
    """A version of ``name`` whose weights hash to ``sha256``, if registered."""
    return session.scalars(
        select(ModelVersion)
        .join(RegisteredModel)
        .where(RegisteredModel.name == name, ModelVersion.sha256 == sha256)
        .order_by(ModelVersion.id)
    ).first()


def _copy_checkpoint(source: Path, target: Path) -> int:
    """Copy the two checkpoint files into ``target`` via a temporary sibling; returns bytes."""
    staging = target.parent.parent / ".incoming" / uuid.uuid4().hex
    staging.mkdir(parents=True)
    try:
        size = 0
        for filename in (MANIFEST_FILE, WEIGHTS_FILE):
            shutil.copyfile(source / filename, staging / filename)
            size += (staging / filename).stat().st_size
        verify(staging)  # the copy, not only the source, must match its manifest
        target.parent.mkdir(parents=True, exist_ok=True)
        if target.exists():  # left by a transaction that never committed (no row refers to it)
            shutil.rmtree(target)
        staging.rename(target)
        return size
    finally:
        if staging.exists():
            shutil.rmtree(staging, ignore_errors=True)


def register_version(
    *,
    session: Session,
    data_dir: Path,
    checkpoint_dir: Path,
    model_name: str | None = None,
    version: str | None = None,
    source: str,
    aliases: Sequence[str] = (),
    key_id: int | None = None,
) -> ModelVersion:
    """Verify ``checkpoint_dir``, copy it into the registry and record a new version.

    Args:
        session: the caller's session; the caller commits (files are removed on rollback).
        data_dir: the service's data directory (``Settings.data_dir``); files go to
            ``<data_dir>/models/<name>/<version>/``.
        checkpoint_dir: a checkpoint directory (``manifest.json`` + ``model.safetensors``).
        model_name: registry name; default: the manifest's ``name``.
        version: version label; default: the manifest's ``version``.
        source: provenance, e.g. ``"upload"``, ``"default"``, ``"training-job:<id>"``.
        aliases: aliases to point at the new version (e.g. ``["staging"]``).
        key_id: API key that asked for it (recorded with alias moves).

    Raises:
        InvalidInput: the checkpoint is invalid or its sha256 does not match (field
            ``checkpoint``), or a name/version/alias is malformed.
        Conflict: ``name``/``version`` is already registered.
    """
    try:
        manifest = verify(checkpoint_dir)
    except CheckpointError as exc:
        raise InvalidInput("checkpoint", str(exc)) from exc
    name = _check_name(model_name or manifest.name, "name")
    label = _check_name(version or manifest.version, "version")
    checked_aliases = [_check_alias(a) for a in aliases]

    model = session.scalars(
        select(RegisteredModel).where(RegisteredModel.name == name)
    ).one_or_none()
    if model is None:
        model = RegisteredModel(name=name)
        session.add(model)
        session.flush()
    existing = session.scalars(
        select(ModelVersion).where(ModelVersion.model_id == model.id, ModelVersion.version == label)
    ).one_or_none()
    if existing is not None:
        raise Conflict(
            f"model {name!r} already has version {label!r} (sha256 {existing.sha256}); versions "
            "are immutable: register under a new version",
            errors=[FieldError("version", "already registered")],
        )

    target = version_dir(data_dir, name, label)
    size = _copy_checkpoint(Path(checkpoint_dir), target)
    on_rollback(session, lambda: shutil.rmtree(target, ignore_errors=True))
    row = ModelVersion(
        model_id=model.id,
        version=label,
        kind=manifest.kind,
        sha256=manifest.weights_sha256,
        manifest=manifest.model_dump(mode="json"),
        storage_path=target.relative_to(data_dir).as_posix(),
        size_bytes=size,
        source=source,
    )
    session.add(row)
    try:
        session.flush()
    except IntegrityError as exc:  # a concurrent registration of the same version won
        raise Conflict(f"model {name!r} version {label!r} was registered concurrently") from exc
    for alias in checked_aliases:
        move_alias(session=session, name=name, alias=alias, version=label, key_id=key_id)
    return row


def move_alias(
    *, session: Session, name: str, alias: str, version: str, key_id: int | None = None
) -> ModelAlias:
    """Point ``alias`` of model ``name`` at ``version`` (creating the alias if needed).

    The next prediction that names the alias is served by the new version (hot reload: the
    model cache loads it on first use; no restart)."""
    _check_alias(alias)
    target = get_version(session=session, name=name, version=version)
    model = target.model
    row = _alias_row(session=session, model=model, alias=alias)
    previous = None if row is None else row.version_id
    if row is None:
        row = ModelAlias(model_id=model.id, alias=alias, version_id=target.id)
        session.add(row)
    else:
        row.version_id = target.id
        row.updated_at = utcnow()
    if previous != target.id:
        session.add(
            AliasEvent(
                model_id=model.id,
                alias=alias,
                from_version_id=previous,
                to_version_id=target.id,
                key_id=key_id,
            )
        )
    session.flush()
    session.refresh(row)
    return row


def rollback_alias(
    *, session: Session, name: str, alias: str, key_id: int | None = None
) -> ModelAlias:
    """Move ``alias`` back to the version it pointed at before its last move.

    Raises:
        NotFound: unknown model or alias.
        Conflict: the alias has never been moved (nothing to roll back to).
    """
    model = get_model(session=session, name=name)
    row = _alias_row(session=session, model=model, alias=alias)
    if row is None:
        raise NotFound(
            f"model {name!r} has no alias {alias!r}",
            errors=[FieldError("alias", "unknown alias")],
        )
    last = session.scalars(
        select(AliasEvent)
        .where(AliasEvent.model_id == model.id, AliasEvent.alias == alias)
        .order_by(AliasEvent.id.desc())
    ).first()
    if last is None or last.from_version_id is None:
        raise Conflict(f"alias {alias!r} of {name!r} has no earlier version to roll back to")
    earlier = session.get(ModelVersion, last.from_version_id)
    assert earlier is not None  # foreign key
    return move_alias(
        session=session, name=name, alias=alias, version=earlier.version, key_id=key_id
    )

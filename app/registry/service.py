"""Registry service functions (keyword-only, taking the session; the caller commits).

One module (over 400 lines): registration, aliases (promote, roll back, audit) and resolution
share the version rows and their invariants (one alias target, digests that match the files).

Storage: a version's files live in ``<data_dir>/models/<name>/<version>/<token>/``
(``manifest.json`` and ``model.safetensors`` only; ``token`` is unique to the registration,
the row's ``storage_path`` names the directory). :func:`register_version` first builds the
model and runs it on a synthetic window (an unusable checkpoint is refused), copies the files
into a staging directory of its own, re-verifies the copy's sha256, adds the row (the unique
constraint on (model, version) decides between concurrent registrations: the loser gets a
Conflict and removes only its own staging) and then publishes the staging directory with one
rename. If the transaction later rolls back (``app.core.db.commit``/``session_scope``), an
``on_rollback`` callback removes this registration's directory again, so files and rows are
stored together or not at all.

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

import numpy as np
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, selectinload

from app.artifacts import store as artifacts
from app.core.db import on_rollback, rollback, utcnow
from app.core.errors import Conflict, FieldError, InvalidInput, NotFound, ServiceUnavailable
from app.registry.models import AliasEvent, ModelAlias, ModelVersion, RegisteredModel
from app.registry.runtime import ModelCache
from hpinn.checkpoint import MANIFEST_FILE, WEIGHTS_FILE, CheckpointError, verify
from hpinn.inference import Predictor, WindowInput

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


def _stage_checkpoint(source: Path, staging: Path) -> int:
    """Copy the two checkpoint files into the new directory ``staging`` and verify the copy
    (not only the source) against its manifest; returns the bytes copied."""
    staging.mkdir(parents=True)
    size = 0
    for filename in (MANIFEST_FILE, WEIGHTS_FILE):
        shutil.copyfile(source / filename, staging / filename)
        size += (staging / filename).stat().st_size
    try:
        verify(staging)
    except CheckpointError as exc:
        raise InvalidInput("checkpoint", f"the stored copy does not verify: {exc}") from exc
    return size


def _remove_tree(path: Path, stop: Path) -> None:
    """Remove ``path`` and then its parents up to (not including) ``stop`` while empty."""
    shutil.rmtree(path, ignore_errors=True)
    parent = path.parent
    while parent != stop and stop in parent.parents:
        try:
            parent.rmdir()
        except OSError:
            return
        parent = parent.parent


def _smoke_test(checkpoint_dir: Path) -> None:
    """Build the checkpoint's model and run it on a synthetic window of its shovel; refuse
    (422, field ``checkpoint``) a model that cannot be built, loaded or run, or whose outputs
    are not finite (degenerate normalisation), so that no unusable version is registered."""
    try:
        predictor = Predictor.from_checkpoint(checkpoint_dir)
    except CheckpointError as exc:
        raise InvalidInput("checkpoint", f"the model cannot be built: {exc}") from exc
    except Exception as exc:  # build_model / load_state_dict of arbitrary uploaded content
        raise InvalidInput(
            "checkpoint", f"the model cannot be built ({type(exc).__name__}: {exc})"
        ) from exc
    length = float(predictor.manifest.shovel.get("handle_length", 1.0))
    steps = 40
    t = np.linspace(0.0, 1.0, steps)
    window = WindowInput(
        psi=0.3 + 0.5 * t,
        r=length * (0.6 + 0.2 * t),
        depth=np.maximum(0.0, np.sin(np.pi * t)) * 0.1 * length,
        dt=0.1,
    )
    try:
        (out,) = predictor.predict([window])
    except Exception as exc:  # any failure of an uploaded model's forward pass
        raise InvalidInput(
            "checkpoint",
            f"the model fails on a synthetic window ({type(exc).__name__}: {exc})",
        ) from exc
    for name, value in out.to_dict().items():
        if value is not None and not np.all(np.isfinite(value)):
            raise InvalidInput(
                "checkpoint",
                f"the model's {name} on a synthetic window is not finite: check the "
                "normalisation (zero or non-finite scales) and the weights",
            )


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
    smoke_test: bool = True,
) -> ModelVersion:
    """Verify ``checkpoint_dir``, build and run its model, copy it into the registry and
    record a new version.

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
        smoke_test: build the model and run it on a synthetic window first (422 when it
            cannot be built or run, or its outputs are not finite).

    Raises:
        InvalidInput: the checkpoint is invalid, its sha256 does not match, or its model
            cannot be built or run (field ``checkpoint``), or a name/version/alias is
            malformed.
        Conflict: ``name``/``version`` is already registered.
    """
    try:
        manifest = verify(checkpoint_dir)
    except CheckpointError as exc:
        raise InvalidInput("checkpoint", str(exc)) from exc
    name = _check_name(model_name or manifest.name, "name")
    label = _check_name(version or manifest.version, "version")
    checked_aliases = [_check_alias(a) for a in aliases]
    _check_not_registered(session=session, name=name, label=label)
    if smoke_test:
        _smoke_test(Path(checkpoint_dir))

    # Stage in a directory of this registration alone; the unique constraint on
    # (model, version) decides between concurrent registrations; the loser removes only its
    # own directory, never the winner's files.
    models_root = data_dir / "models"
    target = version_dir(data_dir, name, label) / uuid.uuid4().hex[:16]
    staging = models_root / ".incoming" / uuid.uuid4().hex
    try:
        size = _stage_checkpoint(Path(checkpoint_dir), staging)
        model = _get_or_create_model(session=session, name=name)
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
            rollback(session)
            raise Conflict(
                f"model {name!r} version {label!r} was registered concurrently; versions are "
                "immutable: register under a new version",
                errors=[FieldError("version", "already registered")],
            ) from exc
        target.parent.mkdir(parents=True, exist_ok=True)
        staging.rename(target)  # publish: atomic on one file system
        artifacts.publish(session, data_dir, target)  # HPINN_ARTIFACTS_URL=db: in the DB too
    finally:
        if staging.exists():
            shutil.rmtree(staging, ignore_errors=True)
    on_rollback(session, lambda: _remove_tree(target, models_root))
    for alias in checked_aliases:
        move_alias(session=session, name=name, alias=alias, version=label, key_id=key_id)
    return row


def _check_not_registered(*, session: Session, name: str, label: str) -> None:
    existing = session.scalars(
        select(ModelVersion)
        .join(RegisteredModel)
        .where(RegisteredModel.name == name, ModelVersion.version == label)
    ).one_or_none()
    if existing is not None:
        raise Conflict(
            f"model {name!r} already has version {label!r} (sha256 {existing.sha256}); versions "
            "are immutable: register under a new version",
            errors=[FieldError("version", "already registered")],
        )


def _get_or_create_model(*, session: Session, name: str) -> RegisteredModel:
    """The model row ``name``, created if absent (a concurrent creation is tolerated: the
    insert runs in a savepoint and the other transaction's row is read instead)."""
    stmt = select(RegisteredModel).where(RegisteredModel.name == name)
    model = session.scalars(stmt).one_or_none()
    if model is not None:
        return model
    try:
        with session.begin_nested():
            model = RegisteredModel(name=name)
            session.add(model)
    except IntegrityError:
        model = session.scalars(stmt).one()
    return model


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


def warm_alias_target(
    cache: ModelCache, data_dir: Path, target: ModelVersion, *, alias: str
) -> None:
    """Load and warm an alias's new target BEFORE the move is committed, so that the next
    request on the alias (and ``/readyz``) finds it ready.

    Raises:
        Conflict: the target cannot be loaded; the caller must not commit, so the alias stays
            where it was (the session rolls back).
    """
    try:
        cache.for_version(target, data_dir).warm()
    except ServiceUnavailable as exc:
        raise Conflict(
            f"alias {alias!r} stays where it was: version {target.version!r} cannot be "
            f"loaded ({exc.detail})",
            errors=[FieldError("version", "cannot be loaded")],
        ) from exc

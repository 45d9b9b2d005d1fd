"""Registry routes: list models and versions, upload a checkpoint, move and roll back aliases.

Reads need scope predict; uploads and alias moves need admin. Uploads (multipart) are either
two files, ``manifest`` (manifest.json) and ``weights`` (model.safetensors), or one
``archive`` (.zip, .tar, .tar.gz holding both, at its root or in one top folder); optional
form fields ``name`` (registry name, default the manifest's), ``version`` (default the
manifest's) and ``aliases`` (comma-separated). The sha256 of the weights must match the
manifest, or nothing is stored (422, field ``checkpoint``).
"""

from __future__ import annotations

import os
import shutil
import tarfile
import tempfile
import zipfile
from pathlib import Path, PurePosixPath
from typing import Annotated

from fastapi import APIRouter, Form, UploadFile, status

from app.core.db import commit
from app.core.deps import AdminKeyDep, ModelCacheDep, PredictKeyDep, SessionDep, SettingsDep
from app.core.errors import (
    FieldError,
    InvalidInput,
    PayloadTooLarge,
)
from app.core.settings import Settings
from app.registry import service
from app.registry.models import ModelAlias, ModelVersion, RegisteredModel
from app.registry.runtime import ModelCache
from app.registry.schemas import AliasMove, AliasOut, ModelOut, VersionOut
from hpinn.checkpoint import MANIFEST_FILE, WEIGHTS_FILE

__all__ = ["router"]

router = APIRouter(prefix="/v1/models", tags=["registry"])
_CHUNK = 1024 * 1024


def version_out(row: ModelVersion) -> VersionOut:
    aliases = sorted(a.alias for a in row.model.aliases if a.version_id == row.id)
    return VersionOut(
        name=row.model.name,
        version=row.version,
        kind=row.kind,
        sha256=row.sha256,
        size_bytes=row.size_bytes,
        source=row.source,
        created_at=row.created_at,
        aliases=aliases,
        metrics=dict(row.manifest.get("metrics", {})),
        data_fingerprint=row.manifest.get("data_fingerprint"),
    )


def _model_out(model: RegisteredModel) -> ModelOut:
    return ModelOut(
        name=model.name,
        created_at=model.created_at,
        versions=len(model.versions),
        latest_version=model.versions[-1].version if model.versions else None,
        aliases={a.alias: a.version.version for a in model.aliases},
    )


def _alias_out(row: ModelAlias) -> AliasOut:
    return AliasOut(
        name=row.model.name,
        alias=row.alias,
        version=row.version.version,
        sha256=row.version.sha256,
        updated_at=row.updated_at,
    )


@router.get("", response_model=list[ModelOut], summary="List registered models")
def list_models(session: SessionDep, _key: PredictKeyDep) -> list[ModelOut]:
    return [_model_out(m) for m in service.list_models(session=session)]


@router.get("/{name}/versions", response_model=list[VersionOut], summary="List a model's versions")
def list_versions(name: str, session: SessionDep, _key: PredictKeyDep) -> list[VersionOut]:
    return [version_out(v) for v in service.list_versions(session=session, name=name)]


@router.get("/{name}/versions/{version}", response_model=VersionOut, summary="One version")
def get_version(name: str, version: str, session: SessionDep, _key: PredictKeyDep) -> VersionOut:
    return version_out(service.get_version(session=session, name=name, version=version))


def _save(upload: UploadFile, target: Path, limit: int) -> None:
    written = 0
    with target.open("wb") as out:
        while chunk := upload.file.read(_CHUNK):
            written += len(chunk)
            if written > limit:
                raise PayloadTooLarge(f"upload {upload.filename!r} exceeds {limit} bytes")
            out.write(chunk)


def _extract(archive: Path, into: Path, limit: int) -> Path:
    """Extract manifest.json and model.safetensors from a zip/tar (no other member, no path
    outside ``into``, at most ``limit`` bytes unpacked); returns the checkpoint directory."""
    wanted = {MANIFEST_FILE, WEIGHTS_FILE}
    found: dict[str, Path] = {}

    def accept(member: str, size: int) -> str | None:
        parts = PurePosixPath(member).parts
        if not parts or parts[-1] not in wanted or len(parts) > 2 or ".." in parts:
            return None
        if size > limit:
            raise PayloadTooLarge(f"archive member {member!r} unpacks to more than {limit} bytes")
        return parts[-1]

    try:
        if zipfile.is_zipfile(archive):
            with zipfile.ZipFile(archive) as zf:
                for info in zf.infolist():
                    name = accept(info.filename, info.file_size)
                    if name is None or info.is_dir():
                        continue
                    with zf.open(info) as src, (into / name).open("wb") as dst:
                        shutil.copyfileobj(src, dst)
                    found[name] = into / name
        elif tarfile.is_tarfile(archive):
            with tarfile.open(archive) as tf:
                for member in tf.getmembers():
                    name = accept(member.name, member.size)
                    if name is None or not member.isfile():
                        continue
                    member_file = tf.extractfile(member)
                    if member_file is None:
                        continue
                    with member_file, (into / name).open("wb") as dst:
                        shutil.copyfileobj(member_file, dst)
                    found[name] = into / name
        else:
            raise InvalidInput("archive", "archive must be a .zip, .tar or .tar.gz file")
    except (zipfile.BadZipFile, tarfile.TarError, EOFError, OSError) as exc:
        raise InvalidInput("archive", f"cannot read the archive: {exc}") from exc
    missing = wanted - set(found)
    if missing:
        raise InvalidInput(
            "archive", f"archive lacks {', '.join(sorted(missing))} (at its root or one folder)"
        )
    return into


@router.post(
    "",
    response_model=VersionOut,
    status_code=status.HTTP_201_CREATED,
    summary="Upload a checkpoint as a new version",
)
def upload_version(
    session: SessionDep,
    settings: SettingsDep,
    key: AdminKeyDep,
    manifest: UploadFile | None = None,
    weights: UploadFile | None = None,
    archive: UploadFile | None = None,
    name: Annotated[str | None, Form()] = None,
    version: Annotated[str | None, Form()] = None,
    aliases: Annotated[str | None, Form(description="comma-separated aliases")] = None,
) -> VersionOut:
    incoming = settings.models_dir / ".incoming"
    incoming.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix="upload-", dir=incoming))
    try:
        if archive is not None:
            if manifest is not None or weights is not None:
                raise InvalidInput("archive", "send either archive or manifest + weights")
            _save(archive, tmp / "archive", settings.max_upload_bytes)
            unpacked = tmp / "checkpoint"
            unpacked.mkdir()
            checkpoint = _extract(tmp / "archive", unpacked, settings.max_upload_bytes)
        else:
            if manifest is None:
                raise InvalidInput("manifest", "upload manifest.json as field 'manifest'")
            if weights is None:
                raise InvalidInput("weights", "upload model.safetensors as field 'weights'")
            checkpoint = tmp
            _save(manifest, tmp / MANIFEST_FILE, settings.max_upload_bytes)
            _save(weights, tmp / WEIGHTS_FILE, settings.max_upload_bytes)
        alias_list = [a.strip() for a in (aliases or "").split(",") if a.strip()]
        try:
            row = service.register_version(
                session=session,
                data_dir=settings.data_dir,
                checkpoint_dir=checkpoint,
                model_name=name,
                version=version,
                source="upload",
                aliases=alias_list,
                key_id=key.key_id,
            )
        except InvalidInput as exc:
            raise _without_server_paths(exc, checkpoint) from exc
        out = version_out(row)
        commit(session)
        return out
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _without_server_paths(exc: InvalidInput, checkpoint: Path) -> InvalidInput:
    """The error with the server's temporary upload paths cut out of its messages: the caller
    reads ``model.safetensors does not match manifest.json: ...``."""

    def clean(text: str) -> str:
        return text.replace(f"{checkpoint}{os.sep}", "").replace(str(checkpoint), "upload")

    errors = [FieldError(e.field, clean(e.message)) for e in exc.errors]
    return InvalidInput(exc.field, clean(exc.detail), errors=errors)


@router.put(
    "/{name}/aliases/{alias}",
    response_model=AliasOut,
    summary="Point an alias at a version (takes effect on the next request)",
)
def move_alias(
    name: str,
    alias: str,
    body: AliasMove,
    session: SessionDep,
    settings: SettingsDep,
    cache: ModelCacheDep,
    key: AdminKeyDep,
) -> AliasOut:
    row = service.move_alias(
        session=session, name=name, alias=alias, version=body.version, key_id=key.key_id
    )
    out = _alias_out(row)
    _warm(cache, settings, row.version, alias=alias)
    commit(session)
    return out


def _warm(cache: ModelCache, settings: Settings, target: ModelVersion, *, alias: str) -> None:
    service.warm_alias_target(cache, settings.data_dir, target, alias=alias)


@router.post(
    "/{name}/aliases/{alias}:rollback",
    response_model=AliasOut,
    summary="Move an alias back to the version it pointed at before its last move",
)
def rollback_alias(
    name: str,
    alias: str,
    session: SessionDep,
    settings: SettingsDep,
    cache: ModelCacheDep,
    key: AdminKeyDep,
) -> AliasOut:
    row = service.rollback_alias(session=session, name=name, alias=alias, key_id=key.key_id)
    out = _alias_out(row)
    _warm(cache, settings, row.version, alias=alias)
    commit(session)
    return out


@router.get("/{name}/aliases", response_model=list[AliasOut], summary="A model's aliases")
def list_aliases(name: str, session: SessionDep, _key: PredictKeyDep) -> list[AliasOut]:
    model = service.get_model(session=session, name=name)
    return [_alias_out(a) for a in model.aliases]

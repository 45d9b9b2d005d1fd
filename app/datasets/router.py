"""Routes ``/v1/datasets``: upload (admin), list and get (predict or admin).

``POST /v1/datasets`` takes ``multipart/form-data`` with these parts:

* ``file`` (required): the dataset, ``.parquet``/``.pq`` (metadata inside, key ``hpinn``) or
  ``.csv``;
* ``meta`` (CSV only): the sidecar ``<file>.meta.json`` as a second file, **or**
* ``metadata`` (CSV only): the same JSON as a text field;
* ``name`` (optional): display name.

It answers 201 with the new dataset (and ``Location``), or 200 with the stored one when a
dataset of the same fingerprint exists; 422 naming the column and row when hpinn.data rejects
the file; 413 when the body exceeds ``max_upload_bytes`` (counted while it streams in).
The form is read only after the API key is checked.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Query, Request, Response
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import FormData, UploadFile
from starlette.exceptions import HTTPException

from app.core.db import commit
from app.core.deps import AdminKeyDep, PredictKeyDep, SessionDep, SettingsDep
from app.core.errors import InvalidInput
from app.datasets import service
from app.datasets.schemas import DatasetOut, DatasetPageOut

__all__ = ["router"]

router = APIRouter(prefix="/v1", tags=["datasets"])

_FORM_PARTS = {"file", "meta", "metadata", "name"}
_MAX_FIELD_BYTES = 4 * 1024 * 1024

_UPLOAD_BODY: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["file"],
                    "properties": {
                        "file": {
                            "type": "string",
                            "format": "binary",
                            "description": "Dataset file: .parquet/.pq (metadata inside) or "
                            ".csv (conventions §4).",
                        },
                        "meta": {
                            "type": "string",
                            "format": "binary",
                            "description": "CSV only: the sidecar <file>.meta.json.",
                        },
                        "metadata": {
                            "type": "string",
                            "description": "CSV only: the sidecar's JSON as text (instead of "
                            "'meta').",
                        },
                        "name": {"type": "string", "description": "Display name."},
                    },
                }
            }
        },
    }
}


@router.post(
    "/datasets",
    status_code=201,
    response_model=DatasetOut,
    summary="Upload a dataset (Parquet, or CSV with its metadata)",
    responses={
        200: {"model": DatasetOut, "description": "Identical content already stored."},
        201: {"description": "Stored.", "headers": {"Location": {"schema": {"type": "string"}}}},
        413: {"description": "Upload larger than max_upload_bytes."},
        422: {"description": "Invalid file: the problem's detail names the column and row."},
    },
    openapi_extra=_UPLOAD_BODY,
)
async def upload_dataset(
    request: Request,
    response: Response,
    session: SessionDep,
    settings: SettingsDep,
    principal: AdminKeyDep,
) -> DatasetOut:
    content_type = request.headers.get("content-type", "")
    if not content_type.startswith("multipart/form-data"):
        raise HTTPException(
            415, detail="send the dataset as multipart/form-data with a 'file' part"
        )
    form = await request.form(max_files=2, max_fields=4, max_part_size=_MAX_FIELD_BYTES)
    try:
        parts = _parts(form)
        outcome = await run_in_threadpool(
            _store,
            session=session,
            data_dir=settings.data_dir,
            max_bytes=settings.max_upload_bytes,
            parts=parts,
            created_by=principal.name,
        )
    finally:
        await form.close()
    if outcome.created:
        response.headers["Location"] = f"/v1/datasets/{outcome.dataset.id}"
    else:
        response.status_code = 200
    return DatasetOut.of(outcome.dataset)


@router.get("/datasets", response_model=DatasetPageOut, summary="List datasets, newest first")
def list_datasets(
    session: SessionDep,
    _principal: PredictKeyDep,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    offset: Annotated[int, Query(ge=0, le=2**31 - 1)] = 0,
) -> DatasetPageOut:
    page = service.list_datasets(session=session, limit=limit, offset=offset)
    return DatasetPageOut(
        items=[DatasetOut.of(d) for d in page.items], total=page.total, limit=limit, offset=offset
    )


@router.get("/datasets/{dataset_id}", response_model=DatasetOut, summary="Get one dataset")
def get_dataset(dataset_id: str, session: SessionDep, _principal: PredictKeyDep) -> DatasetOut:
    return DatasetOut.of(service.get_dataset(session=session, dataset_id=dataset_id))


@dataclass(frozen=True)
class _Parts:
    """The recognised parts of the upload form."""

    file: UploadFile
    meta: UploadFile | None
    metadata: str | None
    name: str | None


def _parts(form: FormData) -> _Parts:
    unknown = sorted(set(form.keys()) - _FORM_PARTS)
    if unknown:
        raise InvalidInput(
            unknown[0],
            f"unknown form part(s) {', '.join(map(repr, unknown))}; the upload takes "
            "'file', 'meta' (CSV sidecar file), 'metadata' (CSV sidecar JSON) and 'name'",
        )
    for key in _FORM_PARTS:
        if len(form.getlist(key)) > 1:
            raise InvalidInput(key, f"form part {key!r} was sent more than once")
    file = form.get("file")
    if not isinstance(file, UploadFile):
        raise InvalidInput(
            "file", "the multipart form needs a file part 'file' with the dataset (.parquet/.csv)"
        )
    meta = form.get("meta")
    if meta is not None and not isinstance(meta, UploadFile):
        raise InvalidInput(
            "meta", "'meta' must be a file part (the sidecar); send JSON text as 'metadata'"
        )
    metadata = form.get("metadata")
    if metadata is not None and not isinstance(metadata, str):
        raise InvalidInput("metadata", "'metadata' must be a text field with the sidecar JSON")
    name = form.get("name")
    if name is not None and not isinstance(name, str):
        raise InvalidInput("name", "'name' must be a text field")
    if name is not None and not 1 <= len(name) <= 255:
        raise InvalidInput("name", "'name' must have 1 to 255 characters")
    return _Parts(file=file, meta=meta, metadata=metadata, name=name)


def _store(
    *,
    session: Session,
    data_dir: Path,
    max_bytes: int,
    parts: _Parts,
    created_by: str,
) -> service.StoreOutcome:
    """Blocking part of the upload (copy, validate, store, commit), run in the thread pool."""
    outcome = service.store_dataset(
        session=session,
        data_dir=data_dir,
        max_bytes=max_bytes,
        file=service.UploadPart(parts.file.filename or "upload", parts.file.file),
        meta_file=(
            None
            if parts.meta is None
            else service.UploadPart(parts.meta.filename or "meta.json", parts.meta.file)
        ),
        metadata=parts.metadata,
        name=parts.name,
        created_by=created_by,
    )
    if outcome.created:
        commit(session)
    return outcome

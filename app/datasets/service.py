"""Dataset service: validate an uploaded file with hpinn.data and store it with its row.

Storage: ``<data_dir>/datasets/<id>/data.parquet``, or ``data.csv`` plus its sidecar
``data.csv.meta.json`` (conventions §4). An upload is first assembled in
``<data_dir>/datasets/.staging/<random>/`` and validated there by ``hpinn.data.load_dataset``;
only a valid dataset is renamed into its final directory (same file system: atomic), its row
added, and an ``on_rollback`` callback registered that removes the directory again if the
transaction does not commit. So a failed upload leaves neither a row nor a file behind.

Identity: the dataset's fingerprint is hpinn.data's sha256 of the canonical content (table and
metadata), not of the file's bytes. Uploading the same content again (even in the other
format) returns the stored dataset instead of a second copy (the route answers 200 instead of
201).
"""

from __future__ import annotations

import shutil
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.artifacts import store as artifacts
from app.core.db import on_rollback, rollback, utcnow
from app.core.errors import InvalidInput, NotFound, PayloadTooLarge
from app.datasets.models import Dataset
from hpinn.data import DatasetError, load_dataset

__all__ = [
    "DatasetPage",
    "StoreOutcome",
    "UploadPart",
    "dataset_file",
    "get_dataset",
    "list_datasets",
    "store_dataset",
]

_FORMATS = {".parquet": "parquet", ".pq": "parquet", ".csv": "csv"}
_COPY_CHUNK = 1024 * 1024


@dataclass(frozen=True)
class UploadPart:
    """One uploaded file: the client's file name and a readable binary stream."""

    filename: str
    stream: BinaryIO


@dataclass(frozen=True)
class StoreOutcome:
    """Result of :func:`store_dataset`: ``created`` is False when an identical dataset (same
    fingerprint) was already stored and is returned instead."""

    dataset: Dataset
    created: bool


@dataclass(frozen=True)
class DatasetPage:
    """One page of :func:`list_datasets`."""

    items: list[Dataset]
    total: int


def dataset_file(data_dir: Path, dataset: Dataset) -> Path:
    """Absolute path of the stored data file of ``dataset``."""
    return data_dir / dataset.path


def get_dataset(*, session: Session, dataset_id: str) -> Dataset:
    """The dataset ``dataset_id``; raises NotFound naming it."""
    dataset = session.get(Dataset, dataset_id)
    if dataset is None:
        raise NotFound(f"no dataset {dataset_id!r}")
    return dataset


def list_datasets(*, session: Session, limit: int = 50, offset: int = 0) -> DatasetPage:
    """Datasets, newest first."""
    total = session.scalar(select(func.count()).select_from(Dataset)) or 0
    rows = session.scalars(
        select(Dataset).order_by(Dataset.created_at.desc(), Dataset.id).limit(limit).offset(offset)
    ).all()
    return DatasetPage(items=list(rows), total=int(total))


def store_dataset(
    *,
    session: Session,
    data_dir: Path,
    max_bytes: int,
    file: UploadPart,
    meta_file: UploadPart | None = None,
    metadata: str | None = None,
    name: str | None = None,
    created_by: str | None = None,
) -> StoreOutcome:
    """Validate and store an uploaded dataset (the caller commits).

    Args:
        session: the caller's session.
        data_dir: the service's data directory.
        max_bytes: the upload limit (``Settings.max_upload_bytes``) for the files together.
        file: the data file; its name must end in ``.parquet`` (or ``.pq``) or ``.csv``.
        meta_file: CSV only: the sidecar ``<file>.meta.json`` (conventions §4).
        metadata: CSV only: the sidecar's JSON given as a form field instead of a file.
        name: display name; default: the uploaded file name.
        created_by: who uploaded it (API key name).

    Raises:
        InvalidInput: unsupported file type (field ``file``); CSV without metadata or with both
            forms of it, or Parquet with a sidecar (field ``meta``/``metadata``); a file that
            hpinn.data rejects (field ``file``, the message names the column and row).
        PayloadTooLarge: the files exceed ``max_bytes``.
    """
    suffix = Path(file.filename).suffix.lower()
    fmt = _FORMATS.get(suffix)
    if fmt is None:
        raise InvalidInput(
            "file",
            f"file {file.filename!r}: unsupported type {suffix or '(no extension)'!r}; upload a "
            "'.parquet' or '.csv' file (conventions §4)",
        )
    if fmt == "csv" and meta_file is not None and metadata is not None:
        raise InvalidInput(
            "metadata",
            "give the CSV metadata either as the 'meta' file or as the 'metadata' "
            "form field, not both",
        )
    if fmt == "csv" and meta_file is None and metadata is None:
        raise InvalidInput(
            "meta",
            f"CSV file {file.filename!r} needs its metadata: send the sidecar "
            f"'{file.filename}.meta.json' as the multipart file 'meta', or its JSON as the form "
            "field 'metadata'",
        )
    if fmt == "parquet" and (meta_file is not None or metadata is not None):
        raise InvalidInput(
            "meta" if meta_file is not None else "metadata",
            "a Parquet file carries its metadata inside (key 'hpinn'); send no sidecar with it",
        )

    datasets_root = data_dir / "datasets"
    staging = datasets_root / ".staging" / uuid.uuid4().hex
    staging.mkdir(parents=True)
    try:
        data_name = f"data.{fmt}"
        budget = _Budget(max_bytes)
        size = _copy(file.stream, staging / data_name, budget)
        renames = {str(staging / data_name): file.filename}
        if fmt == "csv":
            sidecar = staging / f"{data_name}.meta.json"
            if meta_file is not None:
                size += _copy(meta_file.stream, sidecar, budget)
                renames[str(sidecar)] = meta_file.filename
            else:
                assert metadata is not None
                encoded = metadata.encode("utf-8")
                budget.take(len(encoded))
                sidecar.write_bytes(encoded)
                size += len(encoded)
                renames[str(sidecar)] = "metadata"
        try:
            loaded = load_dataset(staging / data_name)
        except DatasetError as exc:
            raise InvalidInput("file", _client_message(str(exc), renames)) from exc

        existing = _by_fingerprint(session, loaded.fingerprint)
        if existing is not None:
            return StoreOutcome(dataset=existing, created=False)

        dataset_id = str(uuid.uuid4())
        final = datasets_root / dataset_id
        staging.rename(final)
        on_rollback(session, _remover(final))
        artifacts.publish(session, data_dir, final)  # HPINN_ARTIFACTS_URL=db: in the DB too
        meta = loaded.meta
        row = Dataset(
            id=dataset_id,
            name=(name or file.filename)[:255],
            format=fmt,
            fingerprint=loaded.fingerprint,
            path=(final / data_name).relative_to(data_dir).as_posix(),
            size_bytes=size,
            n_cycles=loaded.n_cycles,
            n_samples=loaded.n_samples,
            dt=meta.dt,
            columns=[c for c in loaded.columns if c not in loaded.computed_columns],
            shovel_name=meta.shovel.name,
            material_name=meta.material.name,
            meta=meta.to_dict(),
            created_at=utcnow(),
            created_by=created_by[:200] if created_by else None,
        )
        session.add(row)
        try:
            session.flush()
        except IntegrityError:  # the same content was stored concurrently: return that one
            rollback(session)
            winner = _by_fingerprint(session, loaded.fingerprint)
            if winner is None:
                raise
            return StoreOutcome(dataset=winner, created=False)
        return StoreOutcome(dataset=row, created=True)
    finally:
        if staging.exists():
            shutil.rmtree(staging, ignore_errors=True)


class _Budget:
    """Bytes still allowed for one upload."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.used = 0

    def take(self, n: int) -> None:
        self.used += n
        if self.used > self.limit:
            raise PayloadTooLarge(f"the upload exceeds the limit of {self.limit} bytes")


def _copy(source: BinaryIO, target: Path, budget: _Budget) -> int:
    written = 0
    with target.open("wb") as out:
        while chunk := source.read(_COPY_CHUNK):
            budget.take(len(chunk))
            out.write(chunk)
            written += len(chunk)
    return written


def _client_message(message: str, renames: dict[str, str]) -> str:
    """hpinn.data's message with the server's staging paths replaced by the uploaded names."""
    for path in sorted(renames, key=len, reverse=True):
        message = message.replace(path, renames[path])
    return message


def _by_fingerprint(session: Session, fingerprint: str) -> Dataset | None:
    return session.scalars(select(Dataset).where(Dataset.fingerprint == fingerprint)).first()


def _remover(path: Path) -> Callable[[], None]:
    def remove() -> None:
        shutil.rmtree(path, ignore_errors=True)

    return remove

"""The artifact store: directories of the data directory mirrored in the database.

``HPINN_ARTIFACTS_URL`` chooses where model versions, datasets and resumable training state
live beyond the process that wrote them:

* empty (the default): the data directory alone, as before; every function here is a no-op;
* ``db``: the service database. A directory written under the data directory (a registered
  version ``models/<name>/<version>/<token>``, a dataset ``datasets/<id>``, a job's training
  state ``jobs/<id>/state``) is *published*: each file is stored once as a content-addressed
  blob (sha256), in chunks of :data:`CHUNK_BYTES`, and the directory's relative path is mapped
  to a *tree* blob listing its files. Another process with its own data directory
  *materialises* the same relative path on first use: each file is streamed chunk by chunk to a
  temporary file, its sha256 checked, then the directory is moved into place. The process's
  data directory is thus its local cache, and replicas and workers share nothing but
  ``HPINN_DATABASE_URL``.

The mode travels with the session factory (:func:`configure`: ``Session.info``), so that the
functions that write files (``register_version``, ``store_dataset``, the training child) need
no new argument: :func:`publish` runs in the caller's transaction, so a row and its files
commit (or roll back) together.

Memory: writing reads a file twice (once for its sha256, once to insert the chunks, checked
again), reading holds one chunk; neither ever holds a whole file.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import uuid
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path, PurePosixPath
from typing import BinaryIO, Literal

from sqlalchemy import delete, insert, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from app.artifacts.models import ArtifactBlob, ArtifactChunk, ArtifactRef
from app.core.db import session_scope, utcnow
from app.core.errors import ServiceUnavailable

__all__ = [
    "CHUNK_BYTES",
    "ArtifactCorruptError",
    "ArtifactMode",
    "ArtifactsUnsupportedError",
    "TreeEntry",
    "configure",
    "drop",
    "ensure_local",
    "materialise",
    "mode_of",
    "parse_artifacts_url",
    "publish",
    "put_file",
    "put_tree",
    "read_blob",
    "sweep",
    "version_fetcher",
]

_log = logging.getLogger("hpinn.service.artifacts")

CHUNK_BYTES = 1024 * 1024
"""Bytes per stored chunk (1 MiB): one row of ``artifact_chunks``."""

_INFO_KEY = "hpinn.artifacts"
_INCOMING = ".artifacts-incoming"

ArtifactMode = Literal["local", "db"]


class ArtifactCorruptError(RuntimeError):
    """A stored blob's bytes do not hash to its name, or a chunk is missing."""


class ArtifactsUnsupportedError(ValueError):
    """``HPINN_ARTIFACTS_URL`` names a store this build does not support."""


@dataclass(frozen=True)
class TreeEntry:
    """One file of a published directory."""

    path: str
    sha256: str
    size: int


def parse_artifacts_url(url: str) -> ArtifactMode:
    """The store mode of ``HPINN_ARTIFACTS_URL`` ('' -> local, 'db' -> db).

    Raises:
        ArtifactsUnsupportedError: any other value (the message names the accepted ones).
    """
    value = url.strip()
    if value == "":
        return "local"
    if value == "db":
        return "db"
    raise ArtifactsUnsupportedError(
        f"unsupported artifact store {value!r}: use '' (the data directory) or 'db' (the "
        "service database; replicas and workers then share only HPINN_DATABASE_URL); s3:// "
        "is not available in this build"
    )


def configure(factory: sessionmaker[Session], artifacts_url: str) -> ArtifactMode:
    """Make the sessions of ``factory`` carry the store mode of ``artifacts_url``."""
    mode = parse_artifacts_url(artifacts_url)
    info = dict(factory.kw.get("info") or {})
    info[_INFO_KEY] = mode
    factory.configure(info=info)
    return mode


def mode_of(session: Session) -> ArtifactMode:
    """The store mode the session's factory was configured with (default local)."""
    mode = session.info.get(_INFO_KEY, "local")
    return "db" if mode == "db" else "local"


# ---------------------------------------------------------------------------------------------
# blobs


def _file_sha256(path: Path) -> tuple[str, int]:
    digest = hashlib.sha256()
    size = 0
    with path.open("rb") as fh:
        while chunk := fh.read(CHUNK_BYTES):
            digest.update(chunk)
            size += len(chunk)
    return digest.hexdigest(), size


def _chunks(fh: BinaryIO) -> Iterator[bytes]:
    while chunk := fh.read(CHUNK_BYTES):
        yield chunk


def _blob_exists(session: Session, sha256: str) -> bool:
    return session.get(ArtifactBlob, sha256) is not None


def _insert_blob(session: Session, sha256: str, size: int, chunks: Iterable[bytes]) -> None:
    """Insert blob ``sha256`` from ``chunks`` (checked against ``sha256``) unless a concurrent
    writer stored it first (the same content: content addressing makes that harmless)."""
    n_chunks = -(-size // CHUNK_BYTES) if size else 0
    nested = session.begin_nested()
    try:
        session.execute(
            insert(ArtifactBlob).values(
                sha256=sha256, size=size, n_chunks=n_chunks, created_at=utcnow()
            )
        )
        digest = hashlib.sha256()
        seq = 0
        for chunk in chunks:
            digest.update(chunk)
            session.execute(insert(ArtifactChunk).values(sha256=sha256, seq=seq, data=chunk))
            seq += 1
        if digest.hexdigest() != sha256 or seq != n_chunks:
            raise ArtifactCorruptError(f"content changed while it was stored (expected {sha256})")
        nested.commit()
    except IntegrityError:
        nested.rollback()
        if not _blob_exists(session, sha256):
            raise
    except BaseException:
        nested.rollback()
        raise


def put_file(session: Session, path: Path) -> TreeEntry:
    """Store the file ``path`` (chunked) and return its entry (``path`` = the file name)."""
    sha256, size = _file_sha256(path)
    if not _blob_exists(session, sha256):
        with path.open("rb") as fh:
            _insert_blob(session, sha256, size, _chunks(fh))
    return TreeEntry(path=path.name, sha256=sha256, size=size)


def _put_bytes(session: Session, data: bytes) -> str:
    sha256 = hashlib.sha256(data).hexdigest()
    if not _blob_exists(session, sha256):
        parts = [data[i : i + CHUNK_BYTES] for i in range(0, len(data), CHUNK_BYTES)]
        _insert_blob(session, sha256, len(data), parts)
    return sha256


def read_blob(session: Session, sha256: str, out: BinaryIO) -> int:
    """Write blob ``sha256`` to ``out`` one chunk at a time; returns its size.

    Raises:
        ArtifactCorruptError: the blob is unknown, a chunk is missing or the bytes do not hash to
            ``sha256``.
    """
    blob = session.get(ArtifactBlob, sha256)
    if blob is None:
        raise ArtifactCorruptError(f"no stored artifact {sha256}")
    digest = hashlib.sha256()
    size = 0
    for seq in range(blob.n_chunks):
        chunk = session.scalar(
            select(ArtifactChunk.data).where(
                ArtifactChunk.sha256 == sha256, ArtifactChunk.seq == seq
            )
        )
        if chunk is None:
            raise ArtifactCorruptError(f"artifact {sha256}: chunk {seq} of {blob.n_chunks} missing")
        data = bytes(chunk)
        digest.update(data)
        out.write(data)
        size += len(data)
    if digest.hexdigest() != sha256 or size != blob.size:
        raise ArtifactCorruptError(
            f"artifact {sha256}: stored bytes hash to {digest.hexdigest()} ({size} bytes, "
            f"{blob.size} recorded); the artifact store was altered"
        )
    return size


class _Buffer:
    def __init__(self) -> None:
        self.parts: list[bytes] = []

    def write(self, data: bytes) -> int:
        self.parts.append(data)
        return len(data)


def _read_tree(session: Session, tree_sha256: str) -> list[TreeEntry]:
    buffer = _Buffer()
    read_blob(session, tree_sha256, buffer)  # type: ignore[arg-type]
    entries = [TreeEntry(**item) for item in json.loads(b"".join(buffer.parts))]
    for entry in entries:
        rel = PurePosixPath(entry.path)
        if rel.is_absolute() or ".." in rel.parts or not rel.parts:
            raise ArtifactCorruptError(f"tree {tree_sha256}: unsafe path {entry.path!r}")
    return entries


# ---------------------------------------------------------------------------------------------
# directories


def put_tree(session: Session, root: Path) -> str:
    """Store every file under ``root`` and its tree; returns the tree's sha256."""
    entries: list[TreeEntry] = []
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        stored = put_file(session, path)
        rel = path.relative_to(root).as_posix()
        entries.append(TreeEntry(path=rel, sha256=stored.sha256, size=stored.size))
    listing = [{"path": e.path, "sha256": e.sha256, "size": e.size} for e in entries]
    text = json.dumps(listing, sort_keys=True, separators=(",", ":"))
    return _put_bytes(session, text.encode("utf-8"))


def _relative(data_dir: Path, path: Path) -> str:
    try:
        return Path(path).resolve().relative_to(Path(data_dir).resolve()).as_posix()
    except ValueError:
        raise ValueError(f"{path} is not under the data directory {data_dir}") from None


def publish(session: Session, data_dir: Path, path: Path) -> str | None:
    """Store directory ``path`` (under ``data_dir``) and map its relative path to it, in the
    session's transaction; returns the tree sha256, or None when the store is local."""
    if mode_of(session) != "db":
        return None
    rel = _relative(data_dir, path)
    tree = put_tree(session, path)
    ref = session.get(ArtifactRef, rel)
    if ref is None:
        session.add(ArtifactRef(path=rel, tree_sha256=tree, updated_at=utcnow()))
    else:
        ref.tree_sha256 = tree
        ref.updated_at = utcnow()
    session.flush()
    return tree


def drop(session: Session, data_dir: Path, path: Path) -> bool:
    """Forget the published directory ``path`` (its blobs go at the next :func:`sweep`)."""
    if mode_of(session) != "db":
        return False
    rel = _relative(data_dir, path)
    result = session.execute(delete(ArtifactRef).where(ArtifactRef.path == rel))
    return bool(result.rowcount)  # type: ignore[attr-defined]


def materialise(session: Session, data_dir: Path, path: Path) -> bool:
    """Fetch the published directory ``path`` into the data directory (verified file by
    file); False when the store is local or nothing is published there.

    Raises:
        ArtifactCorruptError: a stored file does not match its sha256 (nothing is left behind).
    """
    if mode_of(session) != "db":
        return False
    rel = _relative(data_dir, path)
    ref = session.get(ArtifactRef, rel)
    if ref is None:
        return False
    entries = _read_tree(session, ref.tree_sha256)
    incoming = Path(data_dir) / _INCOMING / uuid.uuid4().hex
    incoming.mkdir(parents=True, mode=0o700)
    try:
        for entry in entries:
            target = incoming / entry.path
            target.parent.mkdir(parents=True, exist_ok=True)
            with target.open("wb") as fh:
                read_blob(session, entry.sha256, fh)
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        try:
            os.rename(incoming, path)
        except OSError:
            if not Path(path).exists():  # not a concurrent fetch of the same directory
                raise
    finally:
        shutil.rmtree(incoming, ignore_errors=True)
    _log.info("fetched %s (%d files) from the artifact store", rel, len(entries))
    return True


def ensure_local(factory: sessionmaker[Session], data_dir: Path, path: Path) -> bool:
    """``path`` exists locally, fetched from the store when it did not; False when it is
    neither here nor published."""
    if Path(path).exists():
        return True
    with session_scope(factory) as session:
        return materialise(session, data_dir, path)


def version_fetcher(factory: sessionmaker[Session], data_dir: Path) -> Callable[[Path], bool]:
    """``fetch(path)`` for :meth:`app.registry.runtime.ModelCache.add_fetcher`: fetch a
    version's files; a corrupt store answers 503 (the cause in the log), like a corrupt file."""

    def fetch(path: Path) -> bool:
        try:
            return ensure_local(factory, data_dir, path)
        except ArtifactCorruptError as exc:
            _log.error("model files for %s cannot be fetched: %s", path, exc)
            raise ServiceUnavailable(
                "the stored model files of this version cannot be fetched from the artifact "
                "store (corrupt; the cause is in the service log): register the version again"
            ) from exc

    return fetch


def sweep(session: Session, *, grace: timedelta = timedelta(hours=1)) -> int:
    """Delete blobs that no published directory uses and that are older than ``grace`` (a
    publish in progress is never swept); returns how many were deleted."""
    keep: set[str] = set()
    for tree_sha in session.scalars(select(ArtifactRef.tree_sha256)).all():
        keep.add(tree_sha)
        keep.update(entry.sha256 for entry in _read_tree(session, tree_sha))
    cutoff = utcnow() - grace
    stale = [
        sha
        for sha in session.scalars(
            select(ArtifactBlob.sha256).where(ArtifactBlob.created_at < cutoff)
        ).all()
        if sha not in keep
    ]
    for start in range(0, len(stale), 500):
        batch = stale[start : start + 500]
        session.execute(delete(ArtifactChunk).where(ArtifactChunk.sha256.in_(batch)))
        session.execute(delete(ArtifactBlob).where(ArtifactBlob.sha256.in_(batch)))
    return len(stale)

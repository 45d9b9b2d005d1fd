"""ORM models of the database artifact store (``HPINN_ARTIFACTS_URL=db``).

* ``artifact_blobs``: one row per stored content, keyed by its sha256 (content-addressed: the
  same bytes are stored once);
* ``artifact_chunks``: the bytes of a blob in chunks of at most
  :data:`app.artifacts.store.CHUNK_BYTES` (``seq`` 0, 1, ...), so a file of hundreds of MB is
  written and read one chunk at a time on SQLite and PostgreSQL alike;
* ``artifact_refs``: a directory of the data directory (``path``, relative, e.g.
  ``models/<name>/<version>/<token>``) -> the sha256 of its *tree* blob, a JSON list of
  ``{"path", "sha256", "size"}`` for every file under it.
"""

from __future__ import annotations

from datetime import datetime

from sqlalchemy import BigInteger, ForeignKey, Integer, LargeBinary, String
from sqlalchemy.orm import Mapped, mapped_column

from app.core.db import Base, UTCDateTime

__all__ = ["ArtifactBlob", "ArtifactChunk", "ArtifactRef"]


class ArtifactBlob(Base):
    """A stored content of ``size`` bytes, named by its sha256."""

    __tablename__ = "artifact_blobs"

    sha256: Mapped[str] = mapped_column(String(64), primary_key=True)
    size: Mapped[int] = mapped_column(BigInteger)
    n_chunks: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime())


class ArtifactChunk(Base):
    """Chunk ``seq`` of blob ``sha256``."""

    __tablename__ = "artifact_chunks"

    sha256: Mapped[str] = mapped_column(
        String(64), ForeignKey("artifact_blobs.sha256", ondelete="CASCADE"), primary_key=True
    )
    seq: Mapped[int] = mapped_column(Integer, primary_key=True)
    data: Mapped[bytes] = mapped_column(LargeBinary)


class ArtifactRef(Base):
    """A data-directory path and the tree blob of its files."""

    __tablename__ = "artifact_refs"

    path: Mapped[str] = mapped_column(String(1024), primary_key=True)
    tree_sha256: Mapped[str] = mapped_column(
        String(64), ForeignKey("artifact_blobs.sha256", ondelete="RESTRICT")
    )
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime())

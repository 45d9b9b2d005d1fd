"""Keyset pagination on ``(created_at, id)``, newest first, shared by the list endpoints.

The cursor is the last returned row's ``created_at`` (ISO 8601) and ``id``, joined by ``|`` and
URL-safe base64 encoded without padding; it is opaque to clients.
"""

from __future__ import annotations

import base64
from datetime import datetime
from typing import Any, Protocol, TypeVar

from sqlalchemy import Select
from sqlalchemy.orm import InstrumentedAttribute, Session

from app.core.errors import InvalidInput

__all__ = ["decode_cursor", "encode_cursor", "keyset_page"]


class _Keyed(Protocol):
    @property
    def created_at(self) -> datetime: ...

    @property
    def id(self) -> str: ...


_R = TypeVar("_R", bound=_Keyed)


def encode_cursor(row: _Keyed) -> str:
    """The opaque cursor that resumes a listing after ``row``."""
    raw = f"{row.created_at.isoformat()}|{row.id}"
    return base64.urlsafe_b64encode(raw.encode()).decode().rstrip("=")


def decode_cursor(cursor: str) -> tuple[datetime, str]:
    """``(created_at, id)`` of a cursor :func:`encode_cursor` returned.

    Raises:
        InvalidInput: (field ``cursor``) the cursor is not one this service returned.
    """
    try:
        raw = base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4)).decode()
        stamp, row_id = raw.split("|", 1)
        return datetime.fromisoformat(stamp), row_id
    except (ValueError, UnicodeDecodeError) as exc:
        raise InvalidInput("cursor", "cursor is not one this service returned") from exc


def keyset_page(
    *,
    session: Session,
    stmt: Select[_R],
    created_at: InstrumentedAttribute[Any],
    id_: InstrumentedAttribute[Any],
    limit: int,
    cursor: str | None,
) -> tuple[list[_R], str | None]:
    """A page of ``stmt``'s rows, newest first, after ``cursor``, and the next page's cursor.

    Args:
        stmt: the filtered ``SELECT`` of one mapped class.
        created_at: that class's ``created_at`` column; ``id_``: its ``id`` column.
        limit: the page size.
        cursor: a cursor this function returned, or ``None`` for the first page.
    """
    if cursor is not None:
        stamp, row_id = decode_cursor(cursor)
        stmt = stmt.where((created_at < stamp) | ((created_at == stamp) & (id_ < row_id)))
    stmt = stmt.order_by(created_at.desc(), id_.desc()).limit(limit + 1)
    rows = list(session.scalars(stmt).all())
    next_cursor = encode_cursor(rows[limit - 1]) if len(rows) > limit else None
    return rows[:limit], next_cursor

"""Helpers shared by the job modules: JSON-safe values, clipped reasons, the backend test."""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import asdict, is_dataclass
from datetime import datetime
from typing import Any

from sqlalchemy.orm import Session

__all__ = ["ERROR_MAX_CHARS", "clip", "is_postgres", "jsonable"]

ERROR_MAX_CHARS = 4000
"""Longest ``error`` (reason) a job row keeps; longer ones are clipped."""


def jsonable(value: Any) -> Any:
    """``value`` as plain JSON: dataclasses, NamedTuples and mappings become objects, tensors
    and numpy values numbers or lists; NaN and ±Inf become None (JSON has no such numbers)."""
    if value is None or isinstance(value, bool | str | int):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if is_dataclass(value) and not isinstance(value, type):
        return jsonable(asdict(value))
    if isinstance(value, tuple) and hasattr(value, "_asdict"):
        return jsonable(value._asdict())
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple | set | frozenset):
        return [jsonable(v) for v in value]
    if isinstance(value, datetime):
        return value.isoformat()
    tolist = getattr(value, "tolist", None)  # torch.Tensor, numpy arrays and scalars
    if callable(tolist):
        return jsonable(tolist())
    if hasattr(value, "__fspath__"):
        return os.fspath(value)
    return str(value)


def clip(text: str | None) -> str | None:
    """``text`` cut to :data:`ERROR_MAX_CHARS`, saying so."""
    if text is None or len(text) <= ERROR_MAX_CHARS:
        return text
    return text[: ERROR_MAX_CHARS - 15] + " ... (clipped)"


def is_postgres(session: Session) -> bool:
    """True on PostgreSQL (row locks, ``SKIP LOCKED``, notifications); False on SQLite."""
    return session.get_bind().dialect.name == "postgresql"

"""The JSON text of the service's JSON columns: the engines' ``json_serializer``
(:func:`app.core.db.make_engine`).

SQLAlchemy's ``JSON`` type serialises a bound value with the engine's serializer, by default
the standard library's ``json.dumps`` (~10-40 µs for a window's ``limits`` value: a 1024-window
batch's 1024 of them were a quarter of storing its run). :func:`dumps` writes the same values
with orjson, compact, in ~1-3 µs: the text differs (no spaces; non-ASCII characters as UTF-8,
not ``\\uXXXX``; floats in orjson's shortest round-trip form, ``1e16`` for ``1e+16``), the
value read back (``json.loads``, SQLAlchemy's deserializer, on SQLite and PostgreSQL alike) is
the same. Only where orjson's text reads back as exactly the given value: anything else —
NaN or an infinity (orjson writes ``null``, ``json.dumps`` ``NaN``), a tuple, a subclass of a
JSON type, an enum, a UUID, a date-time, a dataclass, an integer beyond 64 bits, a key that is
not a string — is written by ``json.dumps`` as before (and refused by it where it was).

:class:`StoredJSON`: a value whose text was already written (by the code that built it, with
its own checks): a ``dict``, equal to the value, whose :attr:`StoredJSON.text` is stored as
it is; an engine without this serializer writes it as the ``dict`` it is.
"""

from __future__ import annotations

import json
from typing import Any

import orjson

__all__ = ["StoredJSON", "dumps"]

_PASSTHROUGH = (
    orjson.OPT_PASSTHROUGH_SUBCLASS
    | orjson.OPT_PASSTHROUGH_DATACLASS
    | orjson.OPT_PASSTHROUGH_DATETIME
)
"""orjson leaves these to ``default`` (none given: it raises), so ``json.dumps`` writes them."""


class StoredJSON(dict[str, Any]):
    """A JSON object value with its text already written (``text``: JSON that reads back as
    this ``dict``; None: not written, :func:`dumps` writes it)."""

    __slots__ = ("text",)

    def __init__(self, value: dict[str, Any], text: str | None) -> None:
        super().__init__(value)
        self.text = text


def dumps(value: Any) -> str:
    """The JSON text of a column value (module docstring): orjson's when it reads back as
    ``value``, else ``json.dumps(value)``'s."""
    if type(value) is StoredJSON and value.text is not None:
        return value.text
    try:
        out = orjson.dumps(value, option=_PASSTHROUGH)
    except TypeError:  # orjson.JSONEncodeError: a type left to json.dumps
        return json.dumps(value)
    if orjson.loads(out) != value:  # NaN or infinity (null), an enum, a UUID, a tuple
        return json.dumps(value)
    return out.decode()

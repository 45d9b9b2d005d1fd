"""The engines' JSON serializer (``app.core.json_text``): orjson's compact text where it reads
back as the value, ``json.dumps`` wherever it would not — the stored values are those the
standard library's serializer stored, on SQLite and PostgreSQL."""

from __future__ import annotations

import dataclasses
import enum
import json
import math
import uuid
from collections import OrderedDict
from datetime import UTC, datetime
from typing import Any

import numpy as np
import orjson
import pytest
from sqlalchemy import JSON, Column, Integer, MetaData, Table, insert, select

from app.core import json_text
from app.core.db import make_engine
from app.core.dbapi import execute_many
from app.core.json_text import StoredJSON

_LIMITS = {
    "exceeded": True,
    "checks": {
        "hoist_force": {"limit": 1.5e6, "peak": 1712345.678901, "exceeded": True, "first_index": 3},
        "crowd_speed": {"limit": 1.0, "peak": 0.25, "exceeded": False, "first_index": None},
    },
}

VALUES: list[Any] = [
    _LIMITS,
    {"a": [1, 2.5, -0.0, 1e16, 1e300, 5e-324, 2**63 - 1, -(2**63)], "b": None, "c": True},
    {"naïve": 'ünïcode ✓ \u2028 "quoted" \\ \n', "empty": {}, "list": []},
    ["warning one", "windows[3]: warning two"],
    "text",
    3,
    1.0,
    None,
    True,
]
"""Values orjson writes (its text is stored)."""

LEFT_TO_JSON: list[Any] = [
    {"peak": math.nan, "first_index": None},  # orjson would write null
    {"limit": math.inf, "peak": -math.inf},
    [math.nan],
    {"big": 2**70},  # beyond 64 bits
    {"tuple": (1, 2.5)},  # read back as a list: not the value
    {1: "int key", 2.5: "float key", None: "none key"},  # keys that are not strings
    OrderedDict(a=1),  # a subclass
    {"np": np.float64(2.5), "n": [np.float64(1e16)]},
    StoredJSON({"a": 1.5, "b": None}, None),  # text not written: written as the dict
]
"""Values ``json.dumps`` writes, to the same text as before."""


class _Colour(enum.Enum):
    RED = 1


@dataclasses.dataclass
class _Point:
    x: float


REFUSED: list[Any] = [
    {"when": datetime(2026, 12, 17, tzinfo=UTC)},
    {"id": uuid.UUID(int=5)},
    {"colour": _Colour.RED},
    {"point": _Point(1.0)},
    {"array": np.arange(3.0)},
]
"""Values ``json.dumps`` refuses: still refused (orjson would write some of them)."""


@pytest.mark.parametrize("value", VALUES)
def test_orjson_text_reads_back_as_the_standard_library_text(value: Any) -> None:
    text = json_text.dumps(value)
    assert json.loads(text) == json.loads(json.dumps(value)) == value
    assert text == orjson.dumps(value).decode()  # orjson's text (compact)


@pytest.mark.parametrize("value", LEFT_TO_JSON)
def test_what_orjson_would_write_otherwise_is_written_by_json_dumps(value: Any) -> None:
    assert json_text.dumps(value) == json.dumps(value)


@pytest.mark.parametrize("value", REFUSED)
def test_what_json_dumps_refuses_is_refused(value: Any) -> None:
    with pytest.raises(TypeError):
        json.dumps(value)
    with pytest.raises(TypeError):
        json_text.dumps(value)


def test_a_written_text_is_stored_as_it_is() -> None:
    value = StoredJSON({"a": 1.5}, '{"a":1.5}')
    assert json_text.dumps(value) == '{"a":1.5}'
    assert value == {"a": 1.5}
    assert json.dumps(value) == '{"a": 1.5}'  # an engine without the serializer: the dict


def test_the_engines_serialise_json_columns_with_it(backend_url: str) -> None:
    """Written by the engine (Core, and on SQLite the writer's DB-API path), read back as
    the values the standard library's text reads back as, on SQLite and PostgreSQL."""
    engine = make_engine(backend_url)
    assert engine.dialect._json_serializer is json_text.dumps  # type: ignore[attr-defined]
    table = Table(
        f"json_text_{uuid.uuid4().hex[:8]}",
        MetaData(),
        Column("id", Integer, primary_key=True),
        Column("value", JSON),
    )
    finite = [v for v in [*VALUES, *LEFT_TO_JSON] if "nan" not in repr(v).lower()]
    finite = [v for v in finite if "inf" not in repr(v) and not _has_int_keys(v)]
    stored = [*finite, StoredJSON(_LIMITS, json.dumps(_LIMITS, separators=(",", ":")))]
    try:
        table.create(engine)
        with engine.begin() as conn:
            rows = [{"id": i, "value": v} for i, v in enumerate(stored)]
            conn.execute(insert(table), rows[:3])
            execute_many(conn, insert(table), rows[3:])  # DB-API cursor on SQLite
        with engine.connect() as conn:
            got = dict(conn.execute(select(table.c.id, table.c.value)).all())
            if engine.dialect.name == "sqlite":
                raw = conn.exec_driver_sql(f"SELECT value FROM {table.name} WHERE id = 0")
                assert raw.scalar_one() == json_text.dumps(_LIMITS)  # orjson's compact text
        for i, value in enumerate(stored):
            assert got[i] == json.loads(json.dumps(value)), value
    finally:
        table.drop(engine, checkfirst=True)
        engine.dispose()


def _has_int_keys(value: Any) -> bool:
    return isinstance(value, dict) and any(not isinstance(k, str) for k in value)

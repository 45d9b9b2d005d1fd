"""Core statements executed on SQLite's DB-API cursor: the run writer's few hot writes.

A Core ``Connection.execute`` of a cached statement costs ~0.07-0.08 ms on top of SQLite's
own work (the statement's cache key, the execution context, the parameter processing, the
result object); a lone prediction request stores its run with five such writes (two inserts,
three rollup upserts). :func:`execute_many` runs the *same* statement, compiled once per
(statement, parameter names) by the connection's dialect, on the connection's DB-API cursor
in the connection's transaction, each value passed through the bind processor SQLAlchemy
would apply (its type's, e.g. a timezone-aware ``DateTime`` to SQLite's text form; what a
processor makes of None is computed once per compiled statement, so a NULL JSON or date-time
value costs no call): the same SQL, the same values, the same rows.

Used only where that is the whole of what SQLAlchemy would do: the SQLite dialect, a
statement without ``RETURNING``, rows that give every parameter of the compiled statement
(no Python-side column defaults to fill in). Anything else — PostgreSQL, a missing key — goes
through ``Connection.execute`` as before.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

from sqlalchemy import Connection
from sqlalchemy.exc import MultipleResultsFound, NoResultFound

__all__ = ["execute_many", "fetch_one"]

_Processed = tuple[tuple[int, Callable[[Any], Any], Any], ...]
"""Per column with a bind processor: its position, the processor, and what it makes of None
(computed once: a NULL JSON or date-time column costs no call)."""
_Compiled = tuple[str, tuple[str, ...], tuple[Callable[[Any], Any] | None, ...], _Processed]

_COMPILED: dict[tuple[int, str, tuple[str, ...]], tuple[Any, _Compiled | None]] = {}
"""Per (statement, dialect, parameter names): the statement (kept alive, so its id is not
reused) and its SQL, positional names and bind processors, or None where it does not apply."""


def _compile(statement: Any, connection: Connection, keys: tuple[str, ...]) -> _Compiled | None:
    compiled = statement.compile(dialect=connection.dialect, column_keys=list(keys))
    names = compiled.positiontup
    if (
        names is None
        or getattr(compiled, "returning", None)
        or compiled.binds.keys() - set(keys)  # a default or literal bind: SQLAlchemy fills it
        or set(names) - set(keys)
    ):
        return None
    # the processors Core applies: a private attribute of SQLAlchemy 2.0's compiler; a
    # release without it sends every statement through ``Connection.execute`` again
    processors = getattr(compiled, "_bind_processors", None)
    if not isinstance(processors, Mapping):
        return None
    per_name = tuple(processors.get(n) for n in names)
    processed: list[tuple[int, Callable[[Any], Any], Any]] = []
    for i, p in enumerate(per_name):
        if p is not None:
            try:
                none = p(None)
            except Exception:  # a processor that refuses None: the generic path below
                return None
            processed.append((i, p, none))
    return str(compiled), tuple(names), per_name, tuple(processed)


def _bound(
    row: Mapping[str, Any], names: tuple[str, ...], processed: _Processed
) -> tuple[Any, ...]:
    """The positional values of ``row`` for the compiled statement: each through its
    column's bind processor (None as the processor makes it, computed once)."""
    values = [row[n] for n in names]
    for i, p, none in processed:
        v = values[i]
        values[i] = none if v is None else p(v)
    return tuple(values)


def execute_many(connection: Connection, statement: Any, rows: Sequence[dict[str, Any]]) -> None:
    """Execute ``statement`` (a Core DML statement without ``RETURNING``) once per row of
    ``rows`` (dicts by parameter name, all with the same keys) in ``connection``'s
    transaction: on SQLite on its DB-API cursor (module docstring), else by
    ``connection.execute``."""
    if not rows:
        return
    if connection.dialect.name != "sqlite":
        connection.execute(statement, list(rows))
        return
    keys = tuple(rows[0])
    compiled = _compiled(statement, connection, keys)
    if compiled is None or any(tuple(row) != keys for row in rows[1:]):
        connection.execute(statement, list(rows))
        return
    sql, names, _, processed = compiled
    values = [_bound(row, names, processed) for row in rows]
    cursor = connection.connection.dbapi_connection.cursor()  # type: ignore[union-attr]
    try:
        if len(values) == 1:
            cursor.execute(sql, values[0])
        else:
            cursor.executemany(sql, values)
    finally:
        cursor.close()


def _compiled(statement: Any, connection: Connection, keys: tuple[str, ...]) -> _Compiled | None:
    cache_key = (id(statement), connection.dialect.name, keys)
    entry = _COMPILED.get(cache_key)
    if entry is None or entry[0] is not statement:
        entry = (statement, _compile(statement, connection, keys))
        _COMPILED[cache_key] = entry
    return entry[1]


def fetch_one(connection: Connection, statement: Any, params: dict[str, Any]) -> tuple[Any, ...]:
    """The one row of a ``SELECT`` (``statement``: e.g. a ``text()`` query whose result
    columns need no result processing, such as integers) in ``connection``'s transaction: on
    SQLite read on its DB-API cursor (module docstring), else ``connection.execute(...).one()``.

    Raises:
        sqlalchemy.exc.NoResultFound, MultipleResultsFound: not exactly one row (as ``one()``).
    """
    compiled = (
        _compiled(statement, connection, tuple(params))
        if connection.dialect.name == "sqlite"
        else None
    )
    if compiled is None:
        return tuple(connection.execute(statement, params).one())
    sql, names, _, processed = compiled
    values = _bound(params, names, processed)
    cursor = connection.connection.dbapi_connection.cursor()  # type: ignore[union-attr]
    try:
        rows = cursor.execute(sql, values).fetchmany(2)
    finally:
        cursor.close()
    if len(rows) != 1:
        if rows:
            raise MultipleResultsFound("Multiple rows were found when exactly one was required")
        raise NoResultFound("No row was found when one was required")
    return tuple(rows[0])

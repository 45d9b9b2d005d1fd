"""procrastinate: the task engine's schema (PostgreSQL only; nothing on SQLite)

The SQL is procrastinate's own ``schema.sql``, read from the installed package when the
migration runs (never copied here). The downgrade drops what that file creates (tables, types,
functions; triggers go with their tables), names read from the same file. A later procrastinate
release that changes its schema needs a migration of ours applying its
``procrastinate/sql/migrations/*.sql`` files (procrastinate documents them per release).

Revision ID: 0010
Revises: 0009
Create Date: 2026-12-16 20:30:00
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from importlib import resources

from alembic import op

revision: str = "0010"
down_revision: str | None = "0009"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_CREATED = re.compile(
    r"^CREATE\s+(?:OR\s+REPLACE\s+)?(TABLE|TYPE|FUNCTION|PROCEDURE)\s+(?:IF\s+NOT\s+EXISTS\s+)?"
    r"([a-z_][a-z0-9_]*)",
    re.IGNORECASE | re.MULTILINE,
)


def _schema_sql() -> str:
    return (resources.files("procrastinate.sql") / "schema.sql").read_text(encoding="utf-8")


def _execute(sql: str) -> None:
    # the raw psycopg connection, in alembic's transaction: a parameterless execute takes the
    # file as it is (several statements, '%' signs in plpgsql bodies)
    driver = op.get_bind().connection.driver_connection
    driver.execute(sql)  # type: ignore[union-attr]


def upgrade() -> None:
    if op.get_bind().dialect.name != "postgresql":
        return
    _execute(_schema_sql())


def downgrade() -> None:
    if op.get_bind().dialect.name != "postgresql":
        return
    created = _CREATED.findall(_schema_sql())
    order = {"TABLE": 0, "FUNCTION": 1, "PROCEDURE": 1, "TYPE": 2}
    statements = [
        f"DROP {kind.upper()} IF EXISTS {name} CASCADE"
        for kind, name in sorted(dict.fromkeys(created), key=lambda c: order[c[0].upper()])
    ]
    _execute(";\n".join(statements))

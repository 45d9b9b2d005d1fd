"""The scopes of an API key, importable without the database layer (the CLI lists them)."""

from __future__ import annotations

from typing import Literal, get_args

__all__ = ["SCOPES", "Scope"]

Scope = Literal["predict", "admin"]
"""``predict``: predictions and reads; ``admin``: everything."""
SCOPES: tuple[Scope, ...] = get_args(Scope)

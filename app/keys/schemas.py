"""Bodies of the key-management endpoints."""

from __future__ import annotations

from datetime import datetime
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

__all__ = ["KeyCreate", "KeyCreated", "KeyOut"]


class KeyCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    scope: Literal["predict", "admin"]
    name: str = Field(default="api key", min_length=1, max_length=200)


class KeyOut(BaseModel):
    id: int
    name: str
    scope: str
    prefix: str
    created_at: datetime
    revoked_at: datetime | None


class KeyCreated(KeyOut):
    key: str = Field(description="the key itself; shown once, never stored")

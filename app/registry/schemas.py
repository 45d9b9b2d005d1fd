"""Response and request bodies of the registry endpoints."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

__all__ = ["AliasMove", "AliasOut", "ModelOut", "VersionOut"]


class VersionOut(BaseModel):
    name: str
    version: str
    kind: str
    sha256: str
    size_bytes: int
    source: str
    created_at: datetime
    aliases: list[str]
    metrics: dict[str, Any]
    data_fingerprint: str | None


class AliasOut(BaseModel):
    name: str
    alias: str
    version: str
    sha256: str
    updated_at: datetime


class ModelOut(BaseModel):
    name: str
    created_at: datetime
    versions: int
    latest_version: str | None
    aliases: dict[str, str] = Field(description="alias -> version")


class AliasMove(BaseModel):
    """Body of PUT /v1/models/{name}/aliases/{alias}."""

    model_config = ConfigDict(extra="forbid")

    version: str = Field(min_length=1, max_length=100)

"""Response models of the datasets routes (uploads are multipart forms, see the router)."""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from app.datasets.models import Dataset

__all__ = ["DatasetOut", "DatasetPageOut"]


class DatasetOut(BaseModel):
    """A stored dataset."""

    model_config = ConfigDict(frozen=True)

    id: str = Field(description="Dataset id (UUID); pass it as dataset_id to a training job.")
    name: str = Field(description="Display name (default: the uploaded file name).")
    format: Literal["parquet", "csv"] = Field(description="Stored file format.")
    fingerprint: str = Field(
        description="sha256 of the canonical content (hpinn.data); identical content uploaded "
        "again returns this dataset."
    )
    size_bytes: int = Field(description="Bytes stored (data file plus CSV sidecar).")
    n_cycles: int = Field(description="Number of dig cycles.")
    n_samples: int = Field(description="Number of samples (rows), all cycles together.")
    dt: float | None = Field(
        description="Nominal sampling interval (s); null when the cycles' intervals differ."
    )
    columns: list[str] = Field(description="Numeric columns given in the file.")
    shovel: str = Field(description="Name of the shovel configuration in the metadata.")
    material: str = Field(description="Name of the material configuration in the metadata.")
    meta: dict[str, Any] = Field(description="The full metadata object (conventions §4).")
    created_at: datetime
    created_by: str | None = Field(description="Name of the API key that uploaded it.")

    @classmethod
    def of(cls, row: Dataset) -> DatasetOut:
        return cls(
            id=row.id,
            name=row.name,
            format="csv" if row.format == "csv" else "parquet",
            fingerprint=row.fingerprint,
            size_bytes=row.size_bytes,
            n_cycles=row.n_cycles,
            n_samples=row.n_samples,
            dt=row.dt,
            columns=list(row.columns),
            shovel=row.shovel_name,
            material=row.material_name,
            meta=dict(row.meta),
            created_at=row.created_at,
            created_by=row.created_by,
        )


class DatasetPageOut(BaseModel):
    """One page of datasets, newest first."""

    model_config = ConfigDict(frozen=True)

    items: list[DatasetOut]
    total: int = Field(description="Number of datasets in all pages.")
    limit: int
    offset: int

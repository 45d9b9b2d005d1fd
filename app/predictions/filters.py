"""The filters of the run listing and the summary (``GET /v1/predictions[/summary]``)."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from typing import Any, TypeVar

from sqlalchemy import Select, exists
from sqlalchemy.orm import aliased

from app.predictions.models import PredictionRun, PredictionWindow

__all__ = ["RunFilter", "filtered"]

_S = TypeVar("_S", bound="Select[*tuple[Any, ...]]")


@dataclass(frozen=True)
class RunFilter:
    """Filters of the listing and the summary (all optional, combined with AND)."""

    created_after: datetime | None = None
    created_before: datetime | None = None
    model_name: str | None = None
    model_version: str | None = None
    shovel_id: str | None = None
    cycle_id: str | None = None


def filtered(stmt: _S, f: RunFilter) -> _S:
    """``stmt`` (over ``prediction_runs``) restricted to the runs ``f`` selects; the tag
    filters by a correlated ``EXISTS`` over the run's windows."""
    if f.created_after is not None:
        stmt = stmt.where(PredictionRun.created_at >= f.created_after)
    if f.created_before is not None:
        stmt = stmt.where(PredictionRun.created_at < f.created_before)
    if f.model_name is not None:
        stmt = stmt.where(PredictionRun.model_name == f.model_name)
    if f.model_version is not None:
        stmt = stmt.where(PredictionRun.model_version == f.model_version)
    tagged = aliased(PredictionWindow)
    for column, value in ((tagged.shovel_id, f.shovel_id), (tagged.cycle_id, f.cycle_id)):
        if value is not None:
            stmt = stmt.where(
                exists()
                .where(tagged.run_id == PredictionRun.id, column == value)
                .correlate(PredictionRun)
            )
    return stmt

"""The stored planner calls: a page of them (``GET /v1/trajectories``) and one call with its
candidates rebuilt from the compact columns (``GET /v1/trajectories/{id}``)."""

from __future__ import annotations

import math
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.core.errors import NotFound
from app.core.pagination import keyset_page
from app.predictions.service import decode_arrays
from app.trajectories.models import TrajectoryCall
from app.trajectories.schemas import CandidateOut
from app.trajectories.service import SCALARS, SERIES, candidate_out
from hpinn.planner import CandidateScore, Violation

__all__ = ["get_call", "list_calls"]


def list_calls(
    *,
    session: Session,
    limit: int = 50,
    cursor: str | None = None,
    endpoint: str | None = None,
    model_name: str | None = None,
) -> tuple[list[TrajectoryCall], str | None]:
    """A page of stored calls, newest first (keyset pagination on ``(created_at, id)``)."""
    stmt = select(TrajectoryCall)
    if endpoint is not None:
        stmt = stmt.where(TrajectoryCall.endpoint == endpoint)
    if model_name is not None:
        stmt = stmt.where(TrajectoryCall.model_name == model_name)
    return keyset_page(
        session=session,
        stmt=stmt,
        created_at=TrajectoryCall.created_at,
        id_=TrajectoryCall.id,
        limit=limit,
        cursor=cursor,
    )


def get_call(*, session: Session, call_id: str) -> tuple[TrajectoryCall, list[CandidateOut]]:
    """A stored call and its candidates rebuilt from the compact columns.

    Raises:
        NotFound: no call ``call_id``.
    """
    call = session.get(TrajectoryCall, call_id)
    if call is None:
        raise NotFound(f"no trajectory call with id {call_id!r}")
    scalars = decode_arrays(call.scalars)
    series = decode_arrays(call.series) if call.series is not None else None
    out: list[CandidateOut] = []
    for i, cid in enumerate(call.candidate_ids):
        values = {name: float(scalars[name][i]) for name in SCALARS}
        violations = tuple(
            Violation(kind=str(v[0]), first_step=int(v[1]), value=float(v[2]), limit=float(v[3]))
            for v in call.violations[i]
        )
        per_step: dict[str, Any] = {}
        if series is not None:
            per_step = {name: series.get(f"{i}.{name}") for name in SERIES}
        e_t = values["energy_per_tonne"]
        record = CandidateScore(
            id=cid,
            feasible=bool(values["feasible"]),
            violations=violations,
            payload=values["payload"],
            fill=values["fill"],
            energy=values["energy"],
            net_energy=values["net_energy"],
            energy_per_tonne=None if math.isnan(e_t) else e_t,
            peak_hoist_force=values["peak_hoist_force"],
            peak_crowd_force=values["peak_crowd_force"],
            duration=values["duration"],
            series=per_step,
        )
        out.append(candidate_out(record, include_series=series is not None))
    return call, out

"""Request and response bodies of the trajectory planner endpoints (SI units throughout).

Frame of conventions §2: origin at the crowd-gear axis O, x toward the bank, y up (m). NaN and
±Infinity are refused (422 naming the field, e.g. ``candidates[3].psi[4]``).
"""

from __future__ import annotations

from datetime import datetime
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from app.predictions.schemas import ModelRef, ModelSelector

__all__ = [
    "CandidateIn",
    "CandidateOut",
    "EndRegion",
    "HeightmapIn",
    "OptimizeConstraints",
    "OptimizeOut",
    "OptimizeRequest",
    "PileIn",
    "ScoreOut",
    "ScoreRequest",
    "SeriesOut",
    "StartPoint",
    "StoredTrajectoryCall",
    "TraceEntry",
    "TrajectoryCallList",
    "TrajectoryCallSummary",
    "ViolationOut",
]

_STRICT = ConfigDict(extra="forbid", allow_inf_nan=False)
ObjectiveName = Literal["energy_per_tonne", "energy", "duration", "peak_hoist_force"]


class HeightmapIn(BaseModel):
    """A 3D scan: heights (y, m) on a regular grid over the ground plane; ``heights[i][j]``
    lies at X = x0 + i·dx (forward at swing 0), Z = z0 + j·dz (to the left)."""

    model_config = _STRICT

    x0: float = Field(description="X of heights[0][0] (m)")
    z0: float = Field(description="Z of heights[0][0] (m)")
    dx: float = Field(description="grid spacing along X (m, > 0)")
    dz: float = Field(description="grid spacing along Z (m, > 0)")
    heights: list[list[float]] = Field(description="heights y (m) in the frame of O")


class PileIn(BaseModel):
    """The ore-pile surface in the digging plane: a profile ``x``, ``y`` (x strictly
    increasing, linear between points, flat beyond both ends) or a ``heightmap`` sampled
    bilinearly along the digging plane at ``swing`` (rad)."""

    model_config = _STRICT

    x: list[float] | None = Field(default=None, description="profile x (m), strictly increasing")
    y: list[float] | None = Field(default=None, description="profile y (m), one per x")
    heightmap: HeightmapIn | None = None
    swing: float | None = Field(default=None, description="swing angle of the digging plane (rad)")


class CandidateIn(BaseModel):
    """A candidate trajectory: joint space ``psi``/``r`` or tip space ``tip_x``/``tip_y``."""

    model_config = _STRICT

    id: str = Field(min_length=1, max_length=100)
    dt: float = Field(gt=0, description="sampling interval (s)")
    psi: list[float] | None = Field(default=None, description="ψ (rad)")
    r: list[float] | None = Field(default=None, description="r (m)")
    tip_x: list[float] | None = Field(default=None, description="teeth x (m)")
    tip_y: list[float] | None = Field(default=None, description="teeth y (m)")


class ScoreRequest(BaseModel):
    """POST /v1/trajectories:score."""

    model_config = _STRICT

    model: ModelSelector | None = None
    pile: PileIn
    candidates: list[CandidateIn] = Field(min_length=1)
    objective: ObjectiveName = "energy_per_tonne"
    include_series: bool = False
    store_series: bool = False


class ViolationOut(BaseModel):
    kind: str
    first_step: int
    value: float
    limit: float


class SeriesOut(BaseModel):
    """Per-step series of a candidate (None where the model does not estimate a latent)."""

    depth: list[float]
    hoist_force: list[float]
    crowd_force: list[float]
    tangential_resistance: list[float] | None
    normal_resistance: list[float] | None
    loaded_mass: list[float]
    hoist_power: list[float]
    crowd_power: list[float]
    psi: list[float]
    r: list[float]
    tip_x: list[float]
    tip_y: list[float]


class CandidateOut(BaseModel):
    """One scored candidate (SI units: kg, J, J/t, N, s)."""

    id: str
    feasible: bool
    violations: list[ViolationOut]
    payload: float
    fill: float
    energy: float
    net_energy: float
    energy_per_tonne: float | None
    peak_hoist_force: float
    peak_crowd_force: float
    duration: float
    series: SeriesOut | None = None


class ScoreOut(BaseModel):
    id: str
    created_at: datetime
    model: ModelRef
    objective: ObjectiveName
    ranking: list[str]
    candidates: list[CandidateOut]
    latency_ms: float


class StartPoint(BaseModel):
    model_config = _STRICT

    x: float = Field(description="tip x at the start (m), the toe")
    y: float = Field(description="tip y at the start (m)")


class EndRegion(BaseModel):
    """Box the tip must end in (m)."""

    model_config = _STRICT

    x_min: float
    x_max: float
    y_min: float
    y_max: float


class OptimizeConstraints(BaseModel):
    """Every drive limit of the model's shovel is always enforced; these add to them."""

    model_config = _STRICT

    min_payload: float = Field(default=0.0, ge=0, description="kg")
    max_duration: float = Field(gt=0, description="s")
    min_duration: float | None = Field(default=None, gt=0, description="s; default max/2")


class OptimizeRequest(BaseModel):
    """POST /v1/trajectories:optimize."""

    model_config = _STRICT

    model: ModelSelector | None = None
    pile: PileIn
    start: StartPoint
    end: EndRegion
    constraints: OptimizeConstraints
    steps: int = Field(default=121, ge=11, le=1001, description="samples per trajectory")
    starts: int = Field(default=6, ge=1, le=32, description="optimiser starts")
    iterations: int = Field(default=60, ge=1, le=2000)
    time_budget_s: float = Field(
        default=30.0,
        gt=0,
        le=86400.0,
        description="wall-clock budget (s); above HPINN_TRAJECTORY_TIME_BUDGET_S the call is "
        "queued as a job (202) unless run_as_job is false",
    )
    run_as_job: bool | None = Field(
        default=None,
        description="true: queue as a job (202 with the job, follow GET /v1/jobs/{id}); false: "
        "run synchronously (422 when time_budget_s exceeds the setting); null (default): a job "
        "exactly when time_budget_s exceeds HPINN_TRAJECTORY_TIME_BUDGET_S",
    )
    seed: int = 0
    include_series: bool = True
    store_series: bool = False


class TraceEntry(BaseModel):
    iteration: int
    objective: float
    worst_constraint: float


class OptimizeOut(BaseModel):
    id: str
    created_at: datetime
    model: ModelRef
    candidate: CandidateOut
    feasible: bool
    trace: list[TraceEntry]
    iterations: int
    stopped_by: Literal["iterations", "time_budget"]
    latency_ms: float


class TrajectoryCallSummary(BaseModel):
    id: str
    created_at: datetime
    endpoint: Literal["score", "optimize"]
    model: ModelRef
    objective: str
    n_candidates: int
    n_feasible: int
    best_id: str | None
    latency_ms: float


class TrajectoryCallList(BaseModel):
    items: list[TrajectoryCallSummary]
    next_cursor: str | None


class StoredTrajectoryCall(TrajectoryCallSummary):
    ranking: list[str]
    candidates: list[CandidateOut]
    trace: list[TraceEntry] | None
    has_series: bool

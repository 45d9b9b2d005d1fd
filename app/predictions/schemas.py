"""Request and response bodies of the prediction endpoints (SI units throughout).

Arrays are JSON lists of numbers, one value per sample; NaN and ±Infinity are refused (422
naming e.g. ``psi[4]``). Sampling is uniform: give ``dt`` (s) or the sample times ``t`` (s).
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, Strict

__all__ = [
    "BatchPredictionOut",
    "BatchPredictionRequest",
    "ChannelResidual",
    "DriveLimitCheck",
    "DriveLimits",
    "LatentInterval",
    "MaterialOverrides",
    "ModelRef",
    "ModelSelector",
    "PredictionList",
    "PredictionOut",
    "PredictionRequest",
    "PredictionSummary",
    "Residuals",
    "RunSummary",
    "ShovelDescription",
    "StoredRun",
    "StoredWindow",
    "WindowIn",
    "WindowResult",
]

_STRICT = ConfigDict(extra="forbid", allow_inf_nan=False)
TEXT_PATTERN = r"^[^\x00-\x1f\x7f]+$"
"""Printable text: no NUL or other control character (PostgreSQL refuses NUL in text)."""
Tag = Field(default=None, min_length=1, max_length=100, pattern=TEXT_PATTERN)
Number = Annotated[float, Strict()]
"""A JSON number: strings ("0.3") and booleans are refused, not coerced."""
INT32_MAX = 2**31 - 1
"""Largest integer every database column of the service holds (PostgreSQL ``integer``)."""
MIN_SAMPLES = 3


class ModelSelector(BaseModel):
    """Which registered model serves the request. Default: the service's default model
    (``HPINN_DEFAULT_MODEL_NAME``, else the shipped checkpoint's name) at alias
    ``HPINN_DEFAULT_ALIAS`` (production). Give ``version`` or ``alias``, not both."""

    model_config = _STRICT

    name: str | None = Field(default=None, min_length=1, max_length=100, pattern=TEXT_PATTERN)
    version: str | None = Field(default=None, min_length=1, max_length=100, pattern=TEXT_PATTERN)
    alias: str | None = Field(default=None, min_length=1, max_length=64, pattern=TEXT_PATTERN)


class MaterialOverrides(BaseModel):
    """Partial material: each given field replaces the model's training material in the McKyes
    tangential resistance (file keys of conventions §2; angles in degrees)."""

    model_config = _STRICT

    density: Number | None = Field(default=None, description="γ, kg/m³")
    cohesion: Number | None = Field(default=None, description="c, Pa")
    internal_friction_deg: Number | None = Field(default=None, description="φ, degrees")
    external_friction_deg: Number | None = Field(default=None, description="δ, degrees")
    cutting_angle_deg: Number | None = Field(default=None, description="β, degrees")


class ShovelDescription(BaseModel):
    """The shovel the data comes from, in the file keys of conventions §2 (SI units), each
    optional: the service compares the given numbers with the shovel the model was trained for
    and warns where they differ (``warnings``). It predicts with the model's own shovel: a
    model describes the machine it was trained on."""

    model_config = _STRICT

    name: str | None = Field(default=None, min_length=1, max_length=100, pattern=TEXT_PATTERN)
    handle_mass: Number | None = Field(default=None, gt=0, description="m_b, kg")
    handle_length: Number | None = Field(default=None, gt=0, description="L_b, m")
    dipper_mass: Number | None = Field(default=None, gt=0, description="m_0 (empty), kg")
    dipper_length: Number | None = Field(default=None, gt=0, description="L_d, m")
    dipper_width: Number | None = Field(default=None, gt=0, description="ω, m")
    dipper_capacity: Number | None = Field(default=None, gt=0, description="m³")
    sheave_x: Number | None = Field(default=None, description="S_x relative to O, m")
    sheave_y: Number | None = Field(default=None, description="S_y relative to O, m")
    gravity: Number | None = Field(default=None, gt=0, description="g, m/s²")


ShovelField = Annotated[
    str | ShovelDescription | None,
    Field(
        description="the data's shovel: a shipped name (prototype, wk55) or its numbers "
        "(ShovelDescription); compared with the model's, differences are warnings",
    ),
]


class WindowIn(BaseModel):
    """One window: contiguous, uniformly sampled samples of one dig cycle.

    The model's history (LSTM state, loaded mass) starts empty at the window's first sample:
    a window cut from the middle of a cycle is predicted as if digging began there (see
    docs/service.md). ``start_index`` records where the window starts in its cycle.
    """

    model_config = _STRICT

    psi: list[Number] = Field(
        min_length=MIN_SAMPLES,
        description="ψ, handle angle from the downward vertical (rad); at least 3 samples "
        "with all four derivatives, 4 without",
    )
    r: list[Number] = Field(min_length=MIN_SAMPLES, description="r, handle extension (m)")
    depth: list[Number] = Field(
        min_length=MIN_SAMPLES,
        description="depth of the teeth below the pile surface (m, ≥ 0)",
    )
    psi_dot: list[Number] | None = Field(
        default=None, min_length=MIN_SAMPLES, description="ψ̇ (rad/s); differentiated if absent"
    )
    r_dot: list[Number] | None = Field(
        default=None, min_length=MIN_SAMPLES, description="ṙ (m/s); differentiated if absent"
    )
    psi_ddot: list[Number] | None = Field(
        default=None, min_length=MIN_SAMPLES, description="ψ̈ (rad/s²)"
    )
    r_ddot: list[Number] | None = Field(
        default=None, min_length=MIN_SAMPLES, description="r̈ (m/s²)"
    )
    dt: Number | None = Field(default=None, gt=0, description="sampling interval (s)")
    t: list[Number] | None = Field(
        default=None, min_length=MIN_SAMPLES, description="sample times (s), uniform"
    )
    hoist_force: list[Number] | None = Field(
        default=None, min_length=MIN_SAMPLES, description="measured hoist force (N)"
    )
    crowd_force: list[Number] | None = Field(
        default=None, min_length=MIN_SAMPLES, description="measured crowd force (N)"
    )
    shovel_id: str | None = Tag
    cycle_id: str | None = Tag
    start_index: Annotated[int, Strict()] | None = Field(
        default=None,
        ge=0,
        le=INT32_MAX,
        description="index of the first sample within its dig cycle",
    )


IntervalsField = Annotated[
    bool,
    Strict(),
    Field(
        description="also return the calibrated 90 % intervals of tangential_resistance, "
        "normal_resistance and loaded_mass (the model must be calibrated: `hpinn calibrate`); "
        "costs one extra forward pass per perturbed configuration (2 by default)",
    ),
]


class PredictionRequest(WindowIn):
    """POST /v1/predictions: one window, an optional model selector and material overrides."""

    model: ModelSelector | None = None
    material: MaterialOverrides | None = None
    shovel: ShovelField = None
    intervals: IntervalsField = False


class BatchPredictionRequest(BaseModel):
    """POST /v1/predictions:batch: up to ``HPINN_MAX_BATCH_WINDOWS`` windows, one model, one
    material, one forward pass."""

    model_config = _STRICT

    windows: list[WindowIn] = Field(min_length=1)
    model: ModelSelector | None = None
    material: MaterialOverrides | None = None
    shovel: ShovelField = None
    intervals: IntervalsField = False


class ModelRef(BaseModel):
    """The registered version that served a prediction."""

    name: str
    version: str
    sha256: str
    kind: str


class ChannelResidual(BaseModel):
    """Prediction minus measurement on one channel (N); ``r2`` None for a constant measurement."""

    rmse: float
    mae: float
    r2: float | None


class Residuals(BaseModel):
    hoist_force: ChannelResidual | None = None
    crowd_force: ChannelResidual | None = None


class DriveLimitCheck(BaseModel):
    """One limit of the shovel's drives against the window's peak absolute value."""

    limit: float
    peak: float
    exceeded: bool
    first_index: int | None = Field(description="first sample above the limit, if any")


class DriveLimits(BaseModel):
    """Drive-limit flags (present when the model's shovel config has limits). Forces are the
    predicted ones; crowd speed/acceleration are |ṙ| and |r̈|; hoist speed is the rope's
    pay-out rate |d|S − P_b|/dt|."""

    exceeded: bool
    checks: dict[str, DriveLimitCheck]


class LatentInterval(BaseModel):
    """A latent's calibrated interval, one bound per sample (hpinn.uncertainty)."""

    level: float = Field(description="nominal coverage of the interval (0.9: 90 %)")
    lower: list[float]
    upper: list[float]
    case_type: str | None = Field(
        default=None,
        description="'quiet' or 'biased': the case type whose interval this is, decided by the "
        "window's shovel's history (the window's shovel_id and measured forces, after one "
        "block of such windows to this model version in this process); null: the "
        "per-window interval",
    )
    case_z: float | None = Field(
        default=None, description="the shovel's case statistic Z that chose case_type"
    )


class WindowResult(BaseModel):
    """Predicted loads of one window, one value per sample (None where the model does not
    estimate a quantity)."""

    index: int
    steps: int
    dt: float
    shovel_id: str | None
    cycle_id: str | None
    start_index: int | None
    hoist_force: list[float]
    crowd_force: list[float]
    tangential_resistance: list[float] | None
    normal_resistance: list[float] | None
    kinetic_energy: list[float] | None
    potential_energy: list[float] | None
    loaded_mass: list[float] | None
    residuals: Residuals | None
    drive_limits: DriveLimits | None
    warnings: list[str] = Field(
        default_factory=list,
        description="guard messages (hpinn.guards): the request's shovel or material differs "
        "from the model's; measured motor forces that the model explains far worse than its "
        "validation data (latents not to be trusted)",
    )
    tangential_resistance_interval: LatentInterval | None = Field(
        default=None, description="calibrated interval of F_t (N), when asked (intervals)"
    )
    normal_resistance_interval: LatentInterval | None = Field(
        default=None, description="calibrated interval of F_n (N), when asked (intervals)"
    )
    loaded_mass_interval: LatentInterval | None = Field(
        default=None, description="calibrated interval of m_t (kg), when asked (intervals)"
    )


class PredictionOut(WindowResult):
    """Response of POST /v1/predictions."""

    id: str
    created_at: datetime
    model: ModelRef
    latency_ms: float
    model_ms: float


class BatchPredictionOut(BaseModel):
    """Response of POST /v1/predictions:batch (windows in request order)."""

    id: str
    created_at: datetime
    model: ModelRef
    latency_ms: float
    model_ms: float
    windows: list[WindowResult]
    warnings: list[str] = Field(
        default_factory=list,
        description="the run's configuration warnings (shovel, material: they apply to every "
        "window), then each window's own warnings prefixed windows[i]",
    )


class StoredWindow(WindowResult):
    """A stored window: its result plus the inputs it was computed from (``inputs`` holds the
    arrays used, derivatives included, and measured forces when given)."""

    inputs: dict[str, list[float]] | None


class StoredRun(BaseModel):
    """GET /v1/predictions/{id}."""

    id: str
    created_at: datetime
    endpoint: Literal["single", "batch"]
    model: ModelRef
    api_key_id: int | None
    latency_ms: float
    model_ms: float
    n_windows: int
    n_steps: int
    material: dict[str, Any] | None
    limit_exceeded: bool | None
    warnings: list[str] = Field(
        default_factory=list, description="the run's configuration warnings (shovel, material)"
    )
    window_offset: int
    windows: list[StoredWindow]


class RunSummary(BaseModel):
    id: str
    created_at: datetime
    endpoint: Literal["single", "batch"]
    model: ModelRef
    latency_ms: float
    n_windows: int
    n_steps: int
    limit_exceeded: bool | None


class PredictionList(BaseModel):
    """A page of runs, newest first; pass ``next_cursor`` as ``cursor`` for the next page."""

    items: list[RunSummary]
    next_cursor: str | None


class LatencyStats(BaseModel):
    p50: float | None
    p90: float | None
    p99: float | None
    mean: float | None


class ResidualStats(BaseModel):
    windows: int
    rmse_mean: float | None
    mae_mean: float | None
    r2_mean: float | None


class VersionSummary(BaseModel):
    model_name: str
    model_version: str
    runs: int
    windows: int
    limit_exceeded_windows: int
    latency_ms: LatencyStats
    residuals: dict[str, ResidualStats]


class PredictionSummary(BaseModel):
    """GET /v1/predictions/summary: counts, latency percentiles (ms, per run) and residual
    statistics (means over windows with measured forces), overall and by model version."""

    runs: int
    windows: int
    latency_ms: LatencyStats
    by_model_version: list[VersionSummary]


__all__ += ["INT32_MAX", "TEXT_PATTERN", "LatencyStats", "ResidualStats", "VersionSummary"]

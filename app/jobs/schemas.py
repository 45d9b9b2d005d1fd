"""Request and response models of the training-job routes.

:class:`HyperParameters` mirrors ``hpinn.train.TrainConfig`` field for field (same names,
defaults read from the dataclass, the same bounds), except the fields the service sets itself:
``model_kind`` (a top-level request field), ``name`` (the request's ``model_name``),
``version`` (``job-<id>``) and ``threads`` (the runtime's, 1 by default). Unknown fields are
rejected. ``model`` holds the kind's own model config (e.g. HPINNConfig's sizes and loss
weights), checked by that config class; ``tests/app/test_jobs.py`` fails when TrainConfig and
this model drift apart.
"""

from __future__ import annotations

import dataclasses
from datetime import datetime
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from app.core.errors import InvalidInput
from app.jobs.models import JobKind, JobStatus, TrainingJob
from app.trajectories.schemas import OptimizeOut
from hpinn.names import TRAINABLE_KINDS, Identify, LrSchedule, Selection, TestSplit, TrainableKind
from hpinn.train import TrainConfig

__all__ = [
    "SERVICE_SET_FIELDS",
    "HyperParameters",
    "JobEpochOut",
    "JobLinks",
    "JobProgressOut",
    "JobResultOut",
    "ModelKind",
    "OptimizeIterationOut",
    "OptimizeProgressOut",
    "TrainingJobCreate",
    "TrainingJobOut",
    "TrainingJobPageOut",
    "build_train_config",
    "validate_hyperparameters",
]

ModelKind = TrainableKind  # the kinds hpinn.train fits, defined once in hpinn.names

SERVICE_SET_FIELDS = frozenset({"model_kind", "name", "version", "threads"})
"""TrainConfig fields a request cannot set (see the module docstring)."""

_DEFAULTS: dict[str, Any] = {
    f.name: f.default for f in dataclasses.fields(TrainConfig) if f.name not in SERVICE_SET_FIELDS
}

_NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,99}$"
_ALIAS_PATTERN = r"^[a-z][a-z0-9_-]{0,63}$"


class HyperParameters(BaseModel):
    """Training hyper-parameters (``hpinn.train.TrainConfig``; defaults are TrainConfig's)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    model: dict[str, Any] | None = Field(
        default=_DEFAULTS["model"],
        description="The model kind's own config (HPINNConfig, LSTMConfig, AnalyticalConfig) "
        "as an object; missing keys take that kind's defaults, unknown keys are rejected.",
    )
    epochs: int = Field(default=_DEFAULTS["epochs"], ge=1, description="Most training epochs.")
    batch_size: int = Field(
        default=_DEFAULTS["batch_size"], ge=1, description="Cycles per optimiser step."
    )
    learning_rate: float = Field(
        default=_DEFAULTS["learning_rate"], gt=0, allow_inf_nan=False, description="Adam step."
    )
    lr_schedule: LrSchedule = Field(
        default=_DEFAULTS["lr_schedule"], description="Learning-rate schedule."
    )
    min_lr_fraction: float = Field(
        default=_DEFAULTS["min_lr_fraction"],
        gt=0,
        le=1,
        description="Final learning-rate fraction of the cosine and step schedules.",
    )
    lr_step_epochs: int = Field(
        default=_DEFAULTS["lr_step_epochs"],
        ge=1,
        description="The 'step' schedule: the last epochs at min_lr_fraction of the rate "
        "(must be < epochs).",
    )
    weight_decay: float = Field(
        default=_DEFAULTS["weight_decay"], ge=0, allow_inf_nan=False, description="Adam L2 decay."
    )
    grad_clip: float | None = Field(
        default=_DEFAULTS["grad_clip"],
        gt=0,
        allow_inf_nan=False,
        description="Clip the global gradient norm (null: no clipping).",
    )
    weight_average_epochs: float = Field(
        default=_DEFAULTS["weight_average_epochs"],
        ge=0,
        allow_inf_nan=False,
        description="Validate, early-stop on and save an exponential moving average of the "
        "weights with this time constant in epochs (0: off).",
    )
    seed: int = Field(default=_DEFAULTS["seed"], description="Seed of weights and shuffles.")
    selection: Selection = Field(
        default=_DEFAULTS["selection"],
        description="What the validation score compares with the measured motor forces: "
        "'motor' (the predicted forces) or 'sensed' (the model's learned sensor lag of them; "
        "the same without a learned lag).",
    )
    selection_smoothing: float = Field(
        default=_DEFAULTS["selection_smoothing"],
        ge=0,
        allow_inf_nan=False,
        description="Window (s) of a moving average of each cycle's force error before the "
        "validation score (0: off).",
    )
    min_epochs: int = Field(
        default=_DEFAULTS["min_epochs"], ge=0, description="Never stop early before this epoch."
    )
    patience: int = Field(
        default=_DEFAULTS["patience"], ge=1, description="Epochs without improvement to stop."
    )
    min_delta: float = Field(
        default=_DEFAULTS["min_delta"],
        ge=0,
        lt=1,
        description="Relative improvement of the validation score that counts as better.",
    )
    validation_fraction: float = Field(
        default=_DEFAULTS["validation_fraction"],
        gt=0,
        lt=1,
        description="Fraction of training cycles held out for early stopping.",
    )
    max_train_cycles: int | None = Field(
        default=_DEFAULTS["max_train_cycles"],
        ge=2,
        description="Use at most this many training cycles (null: all).",
    )
    test_fraction: float = Field(
        default=_DEFAULTS["test_fraction"],
        gt=0,
        lt=1,
        description="Test fraction drawn when the dataset records no split.",
    )
    test_split: TestSplit = Field(
        default=_DEFAULTS["test_split"],
        description="Test cycles: 'auto' (recorded split, else test_fraction drawn with the "
        "seed and listed in the manifest's training.split), 'recorded' (error without one) "
        "or 'none' (train on every cycle, no test metrics).",
    )
    identify: Identify | bool = Field(
        default=_DEFAULTS["identify"],
        description="Train on the configuration identified from the training cycles' motor "
        "forces: false (the file's), true or 'shovel' (masses and sheave from the samples out "
        "of the pile), 'shovel+material' (then γ, c and φ from the samples in the pile); the "
        "checkpoint records the believed and the identified values.",
    )
    identification: dict[str, Any] | None = Field(
        default=_DEFAULTS["identification"],
        description="Settings of that identification (hpinn.physics.identify."
        'IdentificationConfig fields, e.g. {"drive_friction": true, "sensor_lag": 0.2}); '
        "null: its defaults (the rigid body alone). Only with identify.",
    )


class TrainingJobCreate(BaseModel):
    """Body of ``POST /v1/training-jobs``."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    dataset_id: str = Field(description="Id of an uploaded dataset (POST /v1/datasets).")
    model_kind: ModelKind = Field(description="Model to train.")
    hyperparameters: HyperParameters = Field(default_factory=HyperParameters)
    model_name: str | None = Field(
        default=None,
        pattern=_NAME_PATTERN,
        description="Registry name of the trained model (default: '<shovel>-<kind>').",
    )
    promote_to: str | None = Field(
        default=None,
        pattern=_ALIAS_PATTERN,
        description="Alias (e.g. 'staging', 'production') to move to the new version when the "
        "job succeeds; null: register only, move no alias.",
    )


class JobEpochOut(BaseModel):
    """One epoch of a job's progress history."""

    model_config = ConfigDict(frozen=True, extra="allow")

    epoch: int = Field(description="The epoch (1-based).")
    loss: dict[str, float | None] = Field(
        default_factory=dict, description="Mean training loss terms of that epoch."
    )
    validation: dict[str, float | None] = Field(
        default_factory=dict, description="Validation figures (score, R², loss terms)."
    )
    learning_rate: float | None = Field(default=None, description="Learning rate of the epoch.")
    elapsed_s: float | None = Field(
        default=None, description="Wall time since the run started (s), earlier attempts included."
    )


class JobProgressOut(BaseModel):
    """The latest progress record of a job (one per epoch), with the per-epoch history."""

    model_config = ConfigDict(frozen=True, extra="allow")

    epoch: int | None = Field(default=None, description="Last finished epoch (1-based).")
    epochs: int | None = Field(default=None, description="Most epochs of the run.")
    loss: dict[str, float | None] = Field(
        default_factory=dict, description="Mean training loss terms of that epoch."
    )
    validation: dict[str, float | None] = Field(
        default_factory=dict, description="Validation figures (score, R², loss terms)."
    )
    history: list[JobEpochOut] = Field(
        default_factory=list,
        description="Every epoch's entry so far, oldest first, earlier attempts of a resumed or "
        "retried job included; the latest 2000 epochs at most. Empty for jobs recorded before "
        "the history was kept.",
    )


class OptimizeIterationOut(BaseModel):
    """One iteration of an optimize job (the optimiser's trace entry)."""

    model_config = ConfigDict(frozen=True, extra="allow")

    iteration: int = Field(description="The iteration (0-based, as the trace).")
    objective: float | None = Field(
        default=None, description="The best start's energy per tonne (J/t)."
    )
    worst_constraint: float | None = Field(
        default=None,
        description="Its largest relative excess over a limit (<= 0: every constraint holds).",
    )


class OptimizeProgressOut(BaseModel):
    """The latest progress record of an optimize job, with every iteration so far."""

    model_config = ConfigDict(frozen=True, extra="allow")

    iteration: int | None = Field(default=None, description="Last finished iteration (0-based).")
    iterations: int | None = Field(default=None, description="Most iterations of the run.")
    objective: float | None = Field(default=None, description="Energy per tonne (J/t) then.")
    worst_constraint: float | None = Field(default=None, description="Worst constraint then.")
    elapsed_s: float | None = Field(default=None, description="Wall time of the run so far (s).")
    history: list[OptimizeIterationOut] = Field(
        default_factory=list, description="Every iteration so far, oldest first."
    )


class JobLinks(BaseModel):
    """Where to follow and cancel a job."""

    model_config = ConfigDict(frozen=True)

    self: str = Field(description="GET: the job (status, progress, result).")
    cancel: str = Field(description="POST: cancel the job.")

    @classmethod
    def of(cls, job_id: str) -> JobLinks:
        return cls(self=f"/v1/jobs/{job_id}", cancel=f"/v1/jobs/{job_id}/cancel")


class JobResultOut(BaseModel):
    """The model version a succeeded job registered."""

    model_config = ConfigDict(frozen=True)

    model_name: str
    model_version: str
    sha256: str


class TrainingJobOut(BaseModel):
    """A job: a training job, or an optimize job (``kind``)."""

    model_config = ConfigDict(frozen=True)

    id: str
    kind: JobKind = Field(
        description="train (fit a model) or optimize (a trajectory optimisation)."
    )
    status: JobStatus
    links: JobLinks
    dataset_id: str | None = Field(description="The training data (null for an optimize job).")
    model_kind: str
    hyperparameters: dict[str, Any]
    model_name: str | None
    promote_to: str | None
    cancel_requested: bool
    attempts: int = Field(description="Times the job was started (at most 2: requeued once).")
    progress: JobProgressOut | OptimizeProgressOut | None = Field(
        description="train: per epoch (JobProgressOut); optimize: per iteration "
        "(OptimizeProgressOut)."
    )
    error: str | None = Field(description="Why the job failed, was cancelled or requeued.")
    result: JobResultOut | None = Field(
        description="train: the registered model version; optimize: the model version it used."
    )
    optimize_result: OptimizeOut | None = Field(
        default=None,
        description="optimize, once succeeded: the body POST /v1/trajectories:optimize returns "
        "(the optimised scored candidate and the trace; its id is the stored trajectory call).",
    )
    created_at: datetime
    created_by: str | None
    started_at: datetime | None
    finished_at: datetime | None
    heartbeat_at: datetime | None
    owner: str | None = Field(description="host:pid of the process running it.")

    @classmethod
    def of(cls, job: TrainingJob) -> TrainingJobOut:
        result = None
        if job.result_model_name and job.result_model_version and job.result_sha256:
            result = JobResultOut(
                model_name=job.result_model_name,
                model_version=job.result_model_version,
                sha256=job.result_sha256,
            )
        owner = f"{job.owner_host}:{job.owner_pid}" if job.owner_host else None
        kind = JobKind(job.kind or JobKind.TRAIN.value)
        progress: JobProgressOut | OptimizeProgressOut | None = None
        if job.progress is not None:
            progress = (
                OptimizeProgressOut(**job.progress)
                if kind is JobKind.OPTIMIZE
                else JobProgressOut(**job.progress)
            )
        optimize_result = None
        if kind is JobKind.OPTIMIZE and job.result is not None:
            optimize_result = OptimizeOut.model_validate(job.result)
        return cls(
            id=job.id,
            kind=kind,
            status=JobStatus(job.status),
            links=JobLinks.of(job.id),
            dataset_id=job.dataset_id,
            model_kind=job.model_kind,
            hyperparameters=dict(job.hyperparameters),
            model_name=job.model_name,
            promote_to=job.promote_to,
            cancel_requested=job.cancel_requested,
            attempts=job.attempts,
            progress=progress,
            error=job.error,
            result=result,
            optimize_result=optimize_result,
            created_at=job.created_at,
            created_by=job.created_by,
            started_at=job.started_at,
            finished_at=job.finished_at,
            heartbeat_at=job.heartbeat_at,
            owner=owner,
        )


class TrainingJobPageOut(BaseModel):
    """One page of jobs, newest first."""

    model_config = ConfigDict(frozen=True)

    items: list[TrainingJobOut]
    total: int
    limit: int
    offset: int


def build_train_config(
    *,
    model_kind: str,
    hyperparameters: dict[str, Any],
    model_name: str | None,
    version: str,
    threads: int | None,
) -> TrainConfig:
    """The ``TrainConfig`` of a job (also used at submission to reject bad values early).

    Raises:
        InvalidInput: a value TrainConfig or the model's config class rejects (field
            ``hyperparameters`` or ``hyperparameters.model``).
    """
    # torch-heavy: imported when needed
    from hpinn.models import MODEL_CONFIGS

    params = HyperParameters.model_validate(hyperparameters).model_dump()
    model_dict = params.pop("model")
    if params["identification"] is not None:
        params["identification"] = _identification(params["identification"])
    model_config = None
    if model_dict is not None:
        config_cls = MODEL_CONFIGS.get(model_kind) if model_kind in TRAINABLE_KINDS else None
        if config_cls is None:
            raise InvalidInput(
                "model_kind",
                f"unknown model kind {model_kind!r}; use {', '.join(TRAINABLE_KINDS)}",
            )
        try:
            model_config = config_cls.from_dict(model_dict)
        except (TypeError, ValueError) as exc:
            raise InvalidInput("hyperparameters.model", str(exc)) from exc
    try:
        return TrainConfig(
            model_kind=model_kind,
            model=model_config,
            name=model_name,
            version=version,
            threads=threads,
            **params,
        )
    except (TypeError, ValueError) as exc:
        raise InvalidInput("hyperparameters", str(exc)) from exc


def _identification(settings: dict[str, Any]) -> Any:
    """``hyperparameters.identification`` as an ``IdentificationConfig`` (lists become tuples).

    Raises:
        InvalidInput: an unknown key or a value the config rejects.
    """
    from hpinn.physics.identify import IdentificationConfig  # torch-heavy

    names = {f.name for f in dataclasses.fields(IdentificationConfig)}
    unknown = sorted(set(settings) - names)
    if unknown:
        raise InvalidInput("hyperparameters.identification",
                           f"unknown key(s) {unknown}; valid keys: {sorted(names)}")  # fmt: skip
    values: dict[str, Any] = {
        k: tuple(v) if isinstance(v, list) else v for k, v in settings.items()
    }
    try:
        return IdentificationConfig(**values)
    except (TypeError, ValueError) as exc:
        raise InvalidInput("hyperparameters.identification", str(exc)) from exc


def validate_hyperparameters(request: TrainingJobCreate) -> dict[str, Any]:
    """Check the request's hyper-parameters by building its TrainConfig; return them as the
    JSON object stored with the job (defaults filled in)."""
    build_train_config(
        model_kind=request.model_kind,
        hyperparameters=request.hyperparameters.model_dump(),
        model_name=request.model_name,
        version="job-validation",
        threads=None,
    )
    return request.hyperparameters.model_dump(mode="json")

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
from app.jobs.models import JobStatus, TrainingJob
from hpinn.names import TRAINABLE_KINDS, LrSchedule, TestSplit, TrainableKind
from hpinn.train import TrainConfig

__all__ = [
    "SERVICE_SET_FIELDS",
    "HyperParameters",
    "JobEpochOut",
    "JobProgressOut",
    "JobResultOut",
    "ModelKind",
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
        description="Final learning-rate fraction of the cosine schedule.",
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
    seed: int = Field(default=_DEFAULTS["seed"], description="Seed of weights and shuffles.")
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


class JobResultOut(BaseModel):
    """The model version a succeeded job registered."""

    model_config = ConfigDict(frozen=True)

    model_name: str
    model_version: str
    sha256: str


class TrainingJobOut(BaseModel):
    """A training job."""

    model_config = ConfigDict(frozen=True)

    id: str
    status: JobStatus
    dataset_id: str
    model_kind: str
    hyperparameters: dict[str, Any]
    model_name: str | None
    promote_to: str | None
    cancel_requested: bool
    attempts: int = Field(description="Times the job was started (at most 2: requeued once).")
    progress: JobProgressOut | None
    error: str | None = Field(description="Why the job failed, was cancelled or requeued.")
    result: JobResultOut | None = Field(description="The registered model version.")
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
        return cls(
            id=job.id,
            status=JobStatus(job.status),
            dataset_id=job.dataset_id,
            model_kind=job.model_kind,
            hyperparameters=dict(job.hyperparameters),
            model_name=job.model_name,
            promote_to=job.promote_to,
            cancel_requested=job.cancel_requested,
            attempts=job.attempts,
            progress=None if job.progress is None else JobProgressOut(**job.progress),
            error=job.error,
            result=result,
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

"""Training configuration (frozen) and the records the training loop hands out."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

from hpinn.names import (
    IDENTIFY_MODES,
    LR_SCHEDULES,
    SELECTIONS,
    TEST_SPLITS,
    TRAINABLE_KINDS,
    Identify,
    LrSchedule,
    Selection,
    TestSplit,
)

if TYPE_CHECKING:  # torch only where an identification runs (`hpinn --help` imports none)
    from hpinn.physics.identify import IdentificationConfig

__all__ = [
    "ModelConfig",
    "Progress",
    "TrainConfig",
    "TrainResult",
]


@runtime_checkable
class ModelConfig(Protocol):
    """A model's frozen config dataclass (``hpinn.models``): what goes in the manifest."""

    def to_dict(self) -> dict[str, Any]: ...


@dataclass(frozen=True)
class TrainConfig:
    """Hyper-parameters of one training run (`hpinn.train.fit`).

    Attributes:
        model_kind: ``"hpinn"``, ``"lstm"`` or ``"analytical"`` (fitted in closed form: its
            k of F_n = k F_t by least squares; no epochs).
        model: the model's own config dataclass (e.g. ``hpinn.models.HPINNConfig``: sizes,
            loss weights α and η, regulariser λ); None takes that kind's defaults.
        epochs: most passes over the training cycles (200: the HPINN's validation score
            stops improving well before on the WK-55 sets; early stopping ends sooner).
        batch_size: cycles per optimiser step (32: 25 steps per epoch on 800 cycles).
        learning_rate: Adam's step size (1e-3, as the paper §4.3).
        lr_schedule: ``"constant"`` (the paper), ``"cosine"`` (decay to
            ``min_lr_fraction`` × learning_rate over ``epochs``) or ``"step"`` (learning_rate,
            then ``min_lr_fraction`` × learning_rate for the last ``lr_step_epochs`` of
            ``epochs``: the fast fit first, the epoch-to-epoch jitter of the latents taken
            out at the end); stateless, so resumable.
        min_lr_fraction: the final learning-rate fraction of the cosine and step schedules.
        lr_step_epochs: the number of last epochs the ``"step"`` schedule runs at the low
            rate (10; must be < ``epochs``; unused by the other schedules).
        weight_decay: Adam's L2 weight decay (0: the model's own regulariser λΣw² is the
            paper's Ω; this is an alternative knob).
        grad_clip: clip the global gradient norm to this (None: no clipping); 1.0 keeps the
            first steps of the LSTM stable when the forces are far from their mean.
        weight_average_epochs: τ > 0 validates, early-stops on and saves an exponential
            moving average of the weights with a time constant of τ epochs instead of the last
            step's weights (`hpinn.train._averaging`: the mini-batch gradient noise of heavily
            noisy targets averaged out of the checkpoint); 0 (the default): off.
        seed: seeds torch (weights) and every shuffle; the same seed and data give the same
            checkpoint.
        selection: what the validation score (early stopping and the saved checkpoint)
            compares with the measured motor forces: ``"motor"`` (the default, as before:
            the predicted motor forces) or ``"sensed"`` (what the model's force sensors read:
            its learned first-order lag of the predicted forces, `hpinn.models._drives`,
            `hpinn.train.validation.sensed_forces`). The same for a model without a learned
            sensor lag. With one, ``"motor"`` scores the un-lagged prediction against lagged
            measurements, so it favours the epochs whose learned τ is too small (a model
            that lags through its networks instead of its sensor); ``"sensed"`` compares
            like with like (docs/model.md, "Model selection").
        selection_smoothing: a window (s) over which the validation score first averages
            the force error of each cycle (a centred moving average of prediction −
            measurement, `hpinn.train.validation.moving_average`; 0: off, the default, as
            before). The measurement noise is independent per sample (conventions §4) while
            the forces and a model's error are smooth over a second, so the average divides
            the noise's share of the score by about the window's sample count and leaves the
            model's error (on the field scenario at ±10 % noise the plain score rose by 0.3 %
            over epochs in which the clean hoist error fell by 18 %; docs/results.md,
            "Field-like scenario", fourth round).
        min_epochs: early stopping never stops a run before this many epochs (0: the
            default, as before); the best-scoring epoch is still the checkpoint.
        patience: stop after this many epochs without a better validation score.
        min_delta: relative improvement of the validation score that counts as better
            (1e-4: a score must drop by 0.01 % to reset the patience counter).
        validation_fraction: fraction of the training cycles held out for early stopping
            (carved from the training cycles, never from the test split; at least 1 cycle).
        max_train_cycles: use at most this many training cycles (a seeded random subset;
            for the sample-efficiency curve); None uses all.
        test_fraction: fraction of test cycles drawn (with ``seed``) only when the dataset
            has no recorded split and ``test_split`` is ``"auto"``.
        test_split: where the test cycles come from: ``"auto"`` (default: the dataset's
            recorded split; a file without one loses ``test_fraction`` of its cycles, drawn
            with ``seed``, to a test set that the run names in `TrainResult.test_cycles`,
            the manifest and the CLI output), ``"recorded"`` (the recorded split; an error
            when the file has none) or ``"none"`` (no test set: every cycle is a training
            cycle, validation still carved from them; no test metrics).
        identify: train on the shovel identified from the training cycles' samples out of the
            pile (`hpinn.physics.identify.identify_shovel`: handle and dipper masses and the
            sheave) instead of the file's; the checkpoint's ``shovel`` is then the identified
            one and ``training.identification`` records the believed one and the fit.
            ``"shovel"`` is the same as True; ``"shovel+material"`` then also identifies the
            material's γ, c and φ from the training cycles' samples in the pile with that
            shovel (`hpinn.physics.identify_material.identify_material`) and trains on it:
            the checkpoint's ``material`` is the identified one and
            ``training.identification`` adds ``believed_material`` and ``material`` (the fit).
        identification: the settings of that identification of the shovel
            (`hpinn.physics.identify.IdentificationConfig`; None: its defaults, the rigid body
            alone). ``IdentificationConfig(drive_friction=True, sensor_lag=τ)`` adds the
            drives' friction columns and a given first-order sensor lag τ (s) to the
            regression: on data whose drives carry friction (the ``field`` scenario) the
            rigid-body regression alone is physically inconsistent (docs/model.md,
            "Identifiability of the rigid body"). Only with ``identify``; recorded in the
            manifest's ``training.hyperparameters`` and, with the fitted friction, in
            ``training.identification``.
        threads: ``torch.set_num_threads`` for the run (None: leave torch's setting).
        name: model name in the manifest (default ``<shovel>-<kind>``).
        version: version label in the manifest.
    """

    model_kind: str = "hpinn"
    model: ModelConfig | None = None
    epochs: int = 200
    batch_size: int = 32
    learning_rate: float = 1e-3
    lr_schedule: LrSchedule = "constant"
    min_lr_fraction: float = 0.05
    lr_step_epochs: int = 10
    weight_decay: float = 0.0
    grad_clip: float | None = 1.0
    weight_average_epochs: float = 0.0
    seed: int = 0
    selection: Selection = "motor"
    selection_smoothing: float = 0.0
    min_epochs: int = 0
    patience: int = 20
    min_delta: float = 1e-4
    validation_fraction: float = 0.1
    max_train_cycles: int | None = None
    test_fraction: float = 0.2
    test_split: TestSplit = "auto"
    identify: bool | Identify = False
    identification: IdentificationConfig | None = None
    threads: int | None = None
    name: str | None = None
    version: str = "1"

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> ValueError:
            return ValueError(f"TrainConfig.{name} {why}, got {getattr(self, name)!r}")

        if self.model_kind not in TRAINABLE_KINDS:
            raise bad("model_kind", f"must be one of {', '.join(TRAINABLE_KINDS)}")
        if self.model is not None and not isinstance(self.model, ModelConfig):
            raise bad("model", "must be a model config dataclass with to_dict()")
        for name in ("epochs", "batch_size", "patience"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise bad(name, "must be an integer >= 1")
        if not (math.isfinite(self.learning_rate) and self.learning_rate > 0):
            raise bad("learning_rate", "must be a positive number")
        if self.lr_schedule not in LR_SCHEDULES:
            raise bad("lr_schedule", f"must be one of {', '.join(LR_SCHEDULES)}")
        if not 0 < self.min_lr_fraction <= 1:
            raise bad("min_lr_fraction", "must be in (0, 1]")
        if not isinstance(self.lr_step_epochs, int) or self.lr_step_epochs < 1:
            raise bad("lr_step_epochs", "must be an integer >= 1")
        if self.lr_schedule == "step" and self.lr_step_epochs >= self.epochs:
            raise bad("lr_step_epochs", f"must be < epochs ({self.epochs}) with lr_schedule "
                      "'step' (else no epoch runs at the full rate)")  # fmt: skip
        if not (math.isfinite(self.weight_decay) and self.weight_decay >= 0):
            raise bad("weight_decay", "must be >= 0")
        if not (math.isfinite(self.weight_average_epochs) and self.weight_average_epochs >= 0):
            raise bad("weight_average_epochs", "must be >= 0 (0: off)")
        if self.selection not in SELECTIONS:
            raise bad("selection", f"must be one of {', '.join(SELECTIONS)}")
        if not (math.isfinite(self.selection_smoothing) and self.selection_smoothing >= 0):
            raise bad("selection_smoothing", "must be >= 0 s (0: off)")
        if not isinstance(self.min_epochs, int) or self.min_epochs < 0:
            raise bad("min_epochs", "must be an integer >= 0")
        if self.grad_clip is not None and not self.grad_clip > 0:
            raise bad("grad_clip", "must be > 0 or None")
        if not 0 <= self.min_delta < 1:
            raise bad("min_delta", "must be in [0, 1)")
        if not 0 < self.validation_fraction < 1:
            raise bad("validation_fraction", "must be in (0, 1)")
        if not 0 < self.test_fraction < 1:
            raise bad("test_fraction", "must be in (0, 1)")
        if self.test_split not in TEST_SPLITS:
            raise bad("test_split", f"must be one of {', '.join(TEST_SPLITS)}")
        if self.max_train_cycles is not None and self.max_train_cycles < 2:
            raise bad("max_train_cycles", "must be >= 2 (one for validation) or None")
        if self.threads is not None and self.threads < 1:
            raise bad("threads", "must be >= 1 or None")
        if not isinstance(self.identify, bool) and self.identify not in IDENTIFY_MODES:
            raise bad("identify", f"must be a bool or one of {', '.join(IDENTIFY_MODES)}")
        if self.identification is not None:
            from hpinn.physics.identify import IdentificationConfig

            if not isinstance(self.identification, IdentificationConfig):
                raise bad("identification", "must be an IdentificationConfig or None")
            if self.identify_mode is None:
                raise bad("identification", "applies only with identify (set identify=True)")

    @property
    def identify_mode(self) -> Identify | None:
        """What `identify` asks for: None, ``"shovel"`` or ``"shovel+material"``."""
        if isinstance(self.identify, bool):
            return "shovel" if self.identify else None
        return self.identify

    def model_dict(self) -> dict[str, Any]:
        """The model config as a dict ({} = the kind's defaults)."""
        return {} if self.model is None else dict(self.model.to_dict())

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (for the manifest's ``training`` and the resume state)."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            out[f.name] = getattr(self, f.name)
        # options at their defaults (off) are left out: manifests and resume states as before
        for name, off in (("weight_average_epochs", 0), ("selection", "motor"),
                          ("selection_smoothing", 0), ("min_epochs", 0)):  # fmt: skip
            if out[name] == off:
                del out[name]
        if self.identification is None:  # the default settings: as before
            del out["identification"]
        else:
            out["identification"] = {
                k: list(v) if isinstance(v, tuple) else v
                for k, v in dataclasses.asdict(self.identification).items()
            }
        out["model"] = self.model_dict()
        return out


@dataclass(frozen=True)
class Progress:
    """One epoch's report, handed to ``fit(progress=...)``.

    Attributes:
        epoch: the epoch just finished (1-based).
        epochs: the most epochs of the run.
        loss: mean training loss terms of the epoch (name -> value; see ``LossTerms``).
        validation: validation figures: ``score`` (the early-stopping criterion, lower is
            better), ``hoist_r2``, ``crowd_r2``, and the validation loss terms ``loss_*``.
        elapsed_s: wall time since the run started (s), including earlier resumed parts.
        epoch_s: wall time of this epoch (s).
        best_epoch: the epoch of the best validation score so far.
        improved: whether this epoch set the best score (and rewrote the checkpoint).
        learning_rate: the learning rate used in this epoch.
    """

    epoch: int
    epochs: int
    loss: dict[str, float]
    validation: dict[str, float]
    elapsed_s: float
    epoch_s: float
    best_epoch: int
    improved: bool
    learning_rate: float


@dataclass(frozen=True)
class TrainResult:
    """What `fit` returns.

    Attributes:
        checkpoint_path: the best-on-validation checkpoint directory (``<out>/checkpoint``).
        metrics: the manifest's metrics: ``validation`` and, when the data has a test split,
            ``test`` (an ``EvaluationReport`` dict).
        epochs_run: epochs completed (0 for the analytical kind).
        best_epoch: epoch of the saved weights.
        stopped_early: patience ran out before ``epochs``.
        cancelled: a callback cancelled the run (``should_stop()`` returned True); the state
            of the last finished epoch is saved for ``resume``.
        elapsed_s: total training wall time (s).
        history: one dict per epoch (loss terms, validation figures, times).
        test_cycles: the ids of the cycles held out as the test set (never trained on).
        test_split_source: ``"recorded"`` (the file's split), ``"drawn"`` (``test_fraction``
            of the cycles drawn with the seed: the file had no split) or ``"none"``.
        still_improving: the run stopped at the epoch cap while its validation score had
            improved within the last ``patience`` epochs: more epochs would probably help.
    """

    checkpoint_path: Path
    metrics: dict[str, Any]
    epochs_run: int
    best_epoch: int
    stopped_early: bool
    cancelled: bool
    elapsed_s: float
    history: list[dict[str, Any]] = field(default_factory=list)
    test_cycles: tuple[str, ...] = ()
    test_split_source: str = "recorded"
    still_improving: bool = False

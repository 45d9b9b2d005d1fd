"""Training: `fit` a model kind on a dataset, early-stopped, resumable, cancellable.

* `TrainConfig` – frozen hyper-parameters; `Progress` – per-epoch report; `TrainResult`.
* `fit(config, dataset, out_dir, *, progress=None, should_stop=None, resume=False,
  callbacks=())`.
* `split_cycles` – the (train, validation, test) cycles a run uses.
* `Callback`, `CallbackList`, `LoopState` and the callbacks `EarlyStopping`, `BestCheckpoint`,
  `ResumeState`, `ProgressReporter`, `Cancellation` (`hpinn.train.callbacks`).
* `TRAINABLE_KINDS` – the kinds `fit` trains (from `hpinn.names`).

Modules: ``config`` (records), ``loop`` (`fit`), ``callbacks``, ``validation`` (the
validation figures and score), ``_model`` (model factory, loss), ``_state`` (resume files).
"""

from hpinn.names import TRAINABLE_KINDS
from hpinn.train.callbacks import (
    BestCheckpoint,
    Callback,
    CallbackList,
    Cancellation,
    EarlyStopping,
    LoopState,
    ProgressReporter,
    ResumeState,
)
from hpinn.train.config import ModelConfig, Progress, TrainConfig, TrainResult
from hpinn.train.loop import (
    CHECKPOINT_DIR,
    IdentificationWarning,
    ModelFactory,
    fit,
    split_cycles,
)

__all__ = [
    "CHECKPOINT_DIR",
    "TRAINABLE_KINDS",
    "BestCheckpoint",
    "Callback",
    "CallbackList",
    "Cancellation",
    "EarlyStopping",
    "IdentificationWarning",
    "LoopState",
    "ModelConfig",
    "ModelFactory",
    "Progress",
    "ProgressReporter",
    "ResumeState",
    "TrainConfig",
    "TrainResult",
    "fit",
    "split_cycles",
]

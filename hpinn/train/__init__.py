"""Training: `fit` a model kind on a dataset, early-stopped, resumable, cancellable.

* `TrainConfig` – frozen hyper-parameters; `Progress` – per-epoch report; `TrainResult`.
* `fit(config, dataset, out_dir, *, progress=None, should_stop=None, resume=False)`.
* `split_cycles` – the (train, validation, test) cycles a run uses.
* `TRAINABLE_KINDS` – the kinds `fit` trains (from `hpinn.names`).
"""

from hpinn.names import TRAINABLE_KINDS
from hpinn.train.config import ModelConfig, Progress, TrainConfig, TrainResult
from hpinn.train.loop import CHECKPOINT_DIR, ModelFactory, fit, split_cycles

__all__ = [
    "CHECKPOINT_DIR",
    "TRAINABLE_KINDS",
    "ModelConfig",
    "ModelFactory",
    "Progress",
    "TrainConfig",
    "TrainResult",
    "fit",
    "split_cycles",
]

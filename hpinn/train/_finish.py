"""The end of a run: the manifest's ``training`` record, and the test evaluation of the best
weights (`finalise`), rewritten into the checkpoint."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol

import torch

from hpinn.checkpoint import read_manifest, save_checkpoint
from hpinn.evaluate.report import evaluate_model
from hpinn.train._model import ModelFactory
from hpinn.train.config import TrainConfig
from hpinn.types import SequenceBatch

__all__ = ["finalise", "still_improving", "training_info"]


class _Data(Protocol):
    @property
    def meta(self) -> Any: ...

    def to_batch(
        self, cycle_ids: Any = None, dtype: torch.dtype = torch.float32
    ) -> SequenceBatch: ...


def training_info(
    config: TrainConfig, run_info: dict[str, Any], epoch: int, elapsed: float
) -> dict[str, Any]:
    out: dict[str, Any] = {
        "hyperparameters": config.to_dict(),
        "seed": config.seed,
        "best_epoch": epoch,
        "elapsed_s": elapsed,
        "cycles": run_info["cycles"],
        "split": run_info["split"],
        "torch_version": torch.__version__,
        "threads": torch.get_num_threads(),
    }
    if "identification" in run_info:  # TrainConfig.identify: believed and identified shovel
        # (and material)
        out["identification"] = run_info["identification"]
    return out


def still_improving(
    config: TrainConfig, stopped_early: bool, epochs_run: int, best_epoch: int
) -> bool:
    """At the epoch cap with an improvement within the last ``patience`` epochs."""
    return (
        epochs_run > 0 and not stopped_early and epochs_run == config.epochs
        and epochs_run - best_epoch < config.patience
    )  # fmt: skip


def finalise(
    ckpt: Path,
    dataset: _Data,
    test_ids: tuple[str, ...],
    config: TrainConfig,
    run_info: dict[str, Any],
    best_epoch: int,
    elapsed: float,
    fac: ModelFactory,
    stopped_early: bool,
    epochs_run: int,
    *,
    shovel: Any = None,
    material: Any = None,
) -> dict[str, Any]:
    """Reload the best weights, evaluate them on the test cycles, rewrite the manifest.

    ``shovel``: the shovel the model was trained with (the identified one under
    ``TrainConfig.identify``); None: the dataset's. ``material`` likewise (the identified one
    under ``identify="shovel+material"``)."""
    from safetensors.torch import load_file

    manifest = read_manifest(ckpt)
    meta = dataset.meta
    model = fac.build(
        manifest.kind, dict(manifest.architecture), meta.shovel if shovel is None else shovel,
        meta.material if material is None else material,
        dict(manifest.normalisation),
    )  # fmt: skip
    model.load_state_dict(load_file(str(ckpt / "model.safetensors")), strict=True)
    model.eval()
    metrics: dict[str, Any] = dict(manifest.metrics)
    if test_ids:
        report = evaluate_model(model, dataset.to_batch(test_ids), info={"split": "test"})
        metrics["test"] = report.to_dict()
    training = training_info(config, run_info, best_epoch, elapsed)
    training.update({"epochs_run": epochs_run, "stopped_early": stopped_early,
                     "still_improving": still_improving(config, stopped_early, epochs_run,
                                                         best_epoch)})  # fmt: skip
    save_checkpoint(
        model,
        ckpt,
        kind=manifest.kind,
        name=manifest.name,
        version=manifest.version,
        architecture=manifest.architecture,
        normalisation=manifest.normalisation,
        shovel=manifest.shovel,
        material=manifest.material,
        data_fingerprint=manifest.data_fingerprint,
        metrics=metrics,
        training=training,
    )
    return metrics

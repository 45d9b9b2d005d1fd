"""The training loop: seeded, early-stopped on a validation split, resumable, cancellable.

`fit(config, dataset, out_dir)` trains one model on the training cycles of ``dataset`` and
writes, under ``out_dir``::

    <out_dir>/checkpoint/    the best-on-validation model (hpinn.checkpoint format), with
                             validation and test metrics in its manifest
    <out_dir>/state/         resume state after the last finished epoch (safetensors + JSON)
    <out_dir>/history.json   one record per epoch (loss terms, validation figures, times)

Cycles. The test cycles follow ``TrainConfig.test_split``: by default the dataset's recorded
split; a file without one loses ``test_fraction`` of its cycles (drawn with the seed) to the
test set, and the run says so (`TrainResult.test_cycles`, ``training.split`` in the manifest);
``"none"`` keeps every cycle for training. They are used once, at the end, for the manifest's
test metrics: never for early stopping. From the training cycles, a seeded random
subset of ``max_train_cycles`` is taken (all by default), then ``validation_fraction`` of
those (at least one cycle) is held out for early stopping.

Optimisation. Adam (learning rate 1e-3 as the paper §4.3) on ``model.loss(batch).total``,
mini-batches of ``batch_size`` cycles reshuffled every epoch with a generator seeded by
``seed`` and the epoch number (so a resumed run draws the same batches as an uninterrupted
one), optional global-norm gradient clipping and a stateless cosine schedule.

Early stopping. After every epoch the model predicts the validation cycles; the *score* is the
mean over hoist and crowd of RMSE / σ (σ the standard deviation of that force over the
training cycles): lower is better, and it is what the checkpoint is selected on. It measures
what the user needs (force prediction) the same way for every kind, whatever its loss.

Cancellation. ``should_stop()`` is polled before every mini-batch; when it returns True the
loop saves the state (so ``resume=True`` continues later) and returns with ``cancelled``.

The ``analytical`` kind has no gradient training: ``model.fit(train_batch)`` fits its k in
closed form, then it is validated, tested and saved like the others.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol, cast

import numpy as np
import torch
from torch import nn

from hpinn.checkpoint import save_checkpoint
from hpinn.evaluate.metrics import channel_metrics
from hpinn.evaluate.report import evaluate_model, predict_batch
from hpinn.physics.config import MaterialConfig, ShovelConfig
from hpinn.train._state import STATE_DIR, load_training_state, save_training_state
from hpinn.train.config import Progress, TrainConfig, TrainResult
from hpinn.types import LoadPrediction, SequenceBatch

__all__ = ["CHECKPOINT_DIR", "ModelFactory", "fit", "split_cycles", "test_split_source"]

CHECKPOINT_DIR = "checkpoint"
_HISTORY = "history.json"


class _Data(Protocol):
    """What `fit` needs of a dataset (``hpinn.data.Dataset``)."""

    @property
    def fingerprint(self) -> str: ...

    @property
    def cycle_ids(self) -> tuple[str, ...]: ...

    @property
    def meta(self) -> Any: ...

    def to_batch(
        self, cycle_ids: Any = None, dtype: torch.dtype = torch.float32
    ) -> SequenceBatch: ...


class _Terms(Protocol):
    """What a model's ``loss(batch)`` returns (``hpinn.models.LossTerms``)."""

    @property
    def total(self) -> torch.Tensor: ...

    def as_dict(self) -> dict[str, float]: ...


def _loss(model: nn.Module, batch: SequenceBatch, *, prepared: bool = False) -> _Terms:
    """The model's loss on ``batch``; ``prepared``: the batch is already the model's view
    (:func:`_prepared_view`), so the model's own ``prepared`` is skipped for this call."""
    fn = cast(Callable[[SequenceBatch], _Terms], model.loss)
    if not prepared:
        return fn(batch)
    setattr(model, "prepared", _already_prepared)  # noqa: B010 (shadows the method)
    try:
        return fn(batch)
    finally:
        del model.prepared


def _already_prepared(batch: SequenceBatch) -> SequenceBatch:
    return batch


def _prepared_view(model: nn.Module, batch: SequenceBatch) -> SequenceBatch | None:
    """The model's view of the whole training ``batch`` (held padding, denoised motion:
    ``model.prepared``), computed once per dataset, or None for a model without a motion
    denoiser (``motion_smoothing`` 0: nothing worth caching).

    The fusion of a cycle depends on that cycle alone (its own Δt, length and noise
    estimate), so ``prepared(batch).select(rows)`` equals ``prepared(batch.select(rows))``:
    the minibatches of every epoch are cut from this one view instead of fusing the motion
    of every minibatch again.
    """
    prepare = getattr(model, "prepared", None)
    if not callable(prepare) or float(getattr(model, "motion_smoothing", 0.0)) <= 0:
        return None
    with torch.no_grad():
        return cast(SequenceBatch, prepare(batch))


class ModelFactory(Protocol):
    """Builds the model of a run; the default uses ``hpinn.models``.

    ``normalisation(batch, shovel, material)`` returns the statistics dict of the training
    batch; ``build(kind, config, shovel, material, normalisation)`` the model. The manifest
    records ``architecture(model)`` so that ``hpinn.models.build_model`` rebuilds it.
    """

    def normalisation(
        self, batch: SequenceBatch, shovel: ShovelConfig, material: MaterialConfig
    ) -> dict[str, Any]: ...

    def build(
        self,
        kind: str,
        config: dict[str, Any],
        shovel: ShovelConfig,
        material: MaterialConfig,
        normalisation: dict[str, Any],
    ) -> nn.Module: ...

    def architecture(self, model: nn.Module) -> dict[str, Any]: ...


class _DefaultFactory:
    def normalisation(
        self, batch: SequenceBatch, shovel: ShovelConfig, material: MaterialConfig
    ) -> dict[str, Any]:
        from hpinn.models import Normalisation

        result: dict[str, Any] = Normalisation.from_batch(batch, shovel, material).to_dict()
        return result

    def build(
        self,
        kind: str,
        config: dict[str, Any],
        shovel: ShovelConfig,
        material: MaterialConfig,
        normalisation: dict[str, Any],
    ) -> nn.Module:
        from hpinn.models import build_model

        model: nn.Module = build_model(kind, config, shovel, material, normalisation)
        return model

    def architecture(self, model: nn.Module) -> dict[str, Any]:
        from hpinn.models import LoadModel, model_config_dict

        if not isinstance(model, LoadModel):
            raise TypeError(f"expected an hpinn.models.LoadModel, got {type(model).__name__}")
        result: dict[str, Any] = model_config_dict(model)
        return result


def test_split_source(dataset: _Data, config: TrainConfig) -> str:
    """Where a run's test cycles come from: ``"recorded"``, ``"drawn"`` or ``"none"``.

    Raises:
        ValueError: ``test_split="recorded"`` on a file without a recorded split.
    """
    if config.test_split == "none":
        return "none"
    if dataset.meta.split is not None:
        return "recorded"
    if config.test_split == "recorded":
        raise ValueError(
            "test_split='recorded' but the dataset has no recorded train/test split; use "
            "'auto' (draws test_fraction of the cycles) or 'none' (no test set)"
        )
    return "drawn"


def split_cycles(
    dataset: _Data, config: TrainConfig
) -> tuple[tuple[str, ...], tuple[str, ...], tuple[str, ...]]:
    """(train, validation, test) cycle ids of a run, as `fit` uses them (see module doc)."""
    split = dataset.meta.split
    source = test_split_source(dataset, config)
    if source == "none":
        train_pool, test = tuple(dataset.cycle_ids), ()
    elif split is not None:
        train_pool, test = tuple(split.train), tuple(split.test)
    else:
        ids = list(dataset.cycle_ids)
        perm = np.random.default_rng(config.seed).permutation(len(ids))
        n_test = max(1, round(config.test_fraction * len(ids))) if len(ids) > 2 else 0
        test = tuple(ids[i] for i in sorted(perm[:n_test]))
        train_pool = tuple(ids[i] for i in sorted(perm[n_test:]))
    rng = np.random.default_rng([config.seed, 1])
    order = [train_pool[i] for i in rng.permutation(len(train_pool))]
    if config.max_train_cycles is not None:
        order = order[: config.max_train_cycles]
    if len(order) < 2:
        raise ValueError(
            f"{len(order)} training cycle(s): training needs at least 2 (one is held out for "
            "validation); give the dataset more cycles or raise max_train_cycles"
        )
    n_val = min(len(order) - 1, max(1, round(config.validation_fraction * len(order))))
    return tuple(order[n_val:]), tuple(order[:n_val]), test


def _force_sigma(batch: SequenceBatch) -> torch.Tensor:
    assert batch.motor_forces is not None
    real = batch.motor_forces[batch.mask].double()  # (N, 2)
    sigma = real.std(dim=0, unbiased=False)
    return torch.where(sigma > 0, sigma, torch.ones_like(sigma))


def _validate(model: nn.Module, batch: SequenceBatch, sigma: torch.Tensor) -> dict[str, float]:
    """Validation figures: the score (mean RMSE/σ of hoist and crowd), R², loss terms."""
    model.eval()
    pred = predict_batch(model, batch)
    assert batch.motor_forces is not None
    report = _motor_figures(pred, batch)
    err = (pred.motor_forces.double() - batch.motor_forces.double())[batch.mask]  # (N, 2)
    nrmse = (err.square().mean(dim=0).sqrt() / sigma).mean()
    out = {"score": float(nrmse)}
    out.update(report)
    if callable(getattr(model, "loss", None)) and getattr(model, "requires_training", True):
        with torch.enable_grad():
            terms = _loss(model, batch)
        for name, value in terms.as_dict().items():
            out[f"loss_{name}"] = value
    return out


def _motor_figures(pred: LoadPrediction, batch: SequenceBatch) -> dict[str, float]:
    assert batch.motor_forces is not None
    out: dict[str, float] = {}
    for j, name in enumerate(("hoist", "crowd")):
        m = channel_metrics(pred.motor_forces[..., j], batch.motor_forces[..., j], batch.mask)
        out[f"{name}_r2"] = math.nan if m.r2 is None else m.r2
        out[f"{name}_rmse"] = m.rmse
    return out


def _lr(config: TrainConfig, epoch: int) -> float:
    """Learning rate of the 1-based ``epoch``."""
    if config.lr_schedule == "constant":
        return config.learning_rate
    frac = config.min_lr_fraction + (1 - config.min_lr_fraction) * 0.5 * (
        1 + math.cos(math.pi * (epoch - 1) / max(1, config.epochs - 1))
    )
    return config.learning_rate * frac


def _clean(d: dict[str, float]) -> dict[str, float | None]:
    return {k: (None if not math.isfinite(v) else v) for k, v in d.items()}


def fit(
    config: TrainConfig,
    dataset: _Data,
    out_dir: str | Path,
    *,
    progress: Callable[[Progress], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    resume: bool = False,
    factory: ModelFactory | None = None,
) -> TrainResult:
    """Train ``config.model_kind`` on ``dataset``; write the best checkpoint under ``out_dir``.

    Args:
        config: the run's hyper-parameters.
        dataset: a ``hpinn.data.Dataset`` with motor-force columns.
        out_dir: run directory (created); see the module docstring for its layout.
        progress: called with a `Progress` after every epoch.
        should_stop: polled before every mini-batch; True cancels (state saved).
        resume: continue from ``out_dir/state`` when present (the config, data fingerprint
            and cycles must match the interrupted run's); otherwise start afresh.
        factory: how to build the model (tests inject small models); default ``hpinn.models``.

    Returns:
        `TrainResult`.

    Raises:
        ValueError: the data has no motor forces, too few cycles, or ``resume`` finds a
            state written for another config or dataset.
    """
    start_wall = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    fac: ModelFactory = factory if factory is not None else _DefaultFactory()
    if config.threads is not None:
        torch.set_num_threads(config.threads)
    meta = dataset.meta
    shovel: ShovelConfig = meta.shovel
    material: MaterialConfig = meta.material
    train_ids, val_ids, test_ids = split_cycles(dataset, config)
    train_batch = dataset.to_batch(train_ids)
    val_batch = dataset.to_batch(val_ids)
    if train_batch.motor_forces is None:
        raise ValueError(
            "the dataset has no hoist_force/crowd_force columns: training needs the measured "
            "motor forces"
        )
    sigma = _force_sigma(train_batch)

    torch.manual_seed(config.seed)
    normalisation = fac.normalisation(train_batch, shovel, material)
    model = fac.build(config.model_kind, config.model_dict(), shovel, material, normalisation)
    trains_by_gradient = bool(getattr(model, "requires_training", True))

    run_info: dict[str, Any] = {
        "config": config.to_dict(),
        "data_fingerprint": dataset.fingerprint,
        "cycles": {"train": len(train_ids), "validation": len(val_ids), "test": len(test_ids)},
        "split": {"source": test_split_source(dataset, config), "test": list(test_ids)},
    }
    history: list[dict[str, Any]] = []
    best_score = math.inf
    best_epoch = 0
    bad_epochs = 0
    first_epoch = 1
    elapsed_before = 0.0
    stopped_early = cancelled = False

    def save_best(val: dict[str, float], epoch: int) -> None:
        save_checkpoint(
            model,
            out / CHECKPOINT_DIR,
            kind=config.model_kind,
            name=config.name or f"{shovel.name}-{config.model_kind}",
            version=config.version,
            architecture=fac.architecture(model),
            normalisation=normalisation,
            shovel=shovel,
            material=material,
            data_fingerprint=dataset.fingerprint,
            metrics={"validation": _clean(val)},
            training=_training_info(config, run_info, epoch, elapsed_before + _now()),
        )

    def _now() -> float:
        return time.perf_counter() - start_wall

    optimizer: torch.optim.Optimizer | None = None
    if not trains_by_gradient:
        fit_fn = getattr(model, "fit", None)
        if not callable(fit_fn):
            raise ValueError(f"model kind {config.model_kind!r} has neither gradients nor fit()")
        fit_fn(train_batch)
        val = _validate(model, val_batch, sigma)
        best_score, best_epoch = val["score"], 0
        history.append({"epoch": 0, "loss": {}, "validation": _clean(val), "epoch_s": _now()})
        save_best(val, 0)
        epochs_run = 0
    else:
        optimizer = torch.optim.Adam(
            model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay
        )
        if resume:
            loop = load_training_state(out, model, optimizer)
            if loop is not None:
                if loop["run"] != json.loads(json.dumps(run_info)):
                    raise ValueError(
                        f"{out / STATE_DIR} was written for another config, dataset or split; "
                        "resume with the same arguments, or train into a new --out directory"
                    )
                first_epoch = int(loop["epoch"]) + 1
                best_score = float(loop["best_score"])
                best_epoch = int(loop["best_epoch"])
                bad_epochs = int(loop["bad_epochs"])
                elapsed_before = float(loop["elapsed_s"])
                history = list(loop["history"])
                stopped_early = bool(loop.get("stopped_early", False))
        n = train_batch.batch_size
        epochs_run = first_epoch - 1
        train_view = _prepared_view(model, train_batch)  # the motion fusion once per dataset
        for epoch in range(first_epoch, config.epochs + 1):
            if stopped_early:
                break
            t0 = time.perf_counter()
            lr = _lr(config, epoch)
            for group in optimizer.param_groups:
                group["lr"] = lr
            model.train()
            gen = torch.Generator().manual_seed(config.seed * 1_000_003 + epoch)
            perm = torch.randperm(n, generator=gen)
            sums: dict[str, float] = {}
            steps = 0
            for start in range(0, n, config.batch_size):
                if should_stop is not None and should_stop():
                    cancelled = True
                    break
                rows = perm[start : start + config.batch_size]
                mb = (train_view if train_view is not None else train_batch).select(rows)
                optimizer.zero_grad(set_to_none=True)
                terms = _loss(model, mb, prepared=train_view is not None)
                if not torch.isfinite(terms.total):
                    raise FloatingPointError(
                        f"epoch {epoch}: the training loss is {float(terms.total)} "
                        f"({terms.as_dict()}); lower learning_rate or enable grad_clip"
                    )
                terms.total.backward()  # type: ignore[no-untyped-call]
                if config.grad_clip is not None:
                    nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
                optimizer.step()
                for key, value in terms.as_dict().items():
                    sums[key] = sums.get(key, 0.0) + value
                steps += 1
            if cancelled:
                break
            loss_means = {k: v / max(1, steps) for k, v in sums.items()}
            val = _validate(model, val_batch, sigma)
            improved = val["score"] < best_score * (1 - config.min_delta)
            if improved:
                best_score, best_epoch, bad_epochs = val["score"], epoch, 0
                save_best(val, epoch)
            else:
                bad_epochs += 1
            epoch_s = time.perf_counter() - t0
            epochs_run = epoch
            history.append(
                {
                    "epoch": epoch,
                    "loss": loss_means,
                    "validation": _clean(val),
                    "epoch_s": epoch_s,
                    "learning_rate": lr,
                }
            )
            stopped_early = bad_epochs >= config.patience and epoch < config.epochs
            save_training_state(
                out,
                model,
                optimizer,
                {
                    "run": run_info,
                    "epoch": epoch,
                    "best_score": best_score,
                    "best_epoch": best_epoch,
                    "bad_epochs": bad_epochs,
                    "elapsed_s": elapsed_before + _now(),
                    "history": history,
                    "stopped_early": stopped_early,
                },
            )
            if progress is not None:
                progress(
                    Progress(
                        epoch=epoch,
                        epochs=config.epochs,
                        loss=loss_means,
                        validation=val,
                        elapsed_s=elapsed_before + _now(),
                        epoch_s=epoch_s,
                        best_epoch=best_epoch,
                        improved=improved,
                        learning_rate=lr,
                    )
                )
        # On cancellation the partial epoch is dropped: the state on disk is the one saved
        # after the last finished epoch, from which ``resume=True`` continues exactly.

    (out / _HISTORY).write_text(json.dumps(history, indent=1) + "\n", encoding="utf-8")
    ckpt = out / CHECKPOINT_DIR
    metrics: dict[str, Any] = {}
    if (ckpt / "manifest.json").is_file() and not cancelled:
        metrics = _finalise(ckpt, dataset, test_ids, config, run_info, best_epoch,
                            elapsed_before + _now(), fac, stopped_early, epochs_run)  # fmt: skip
    elif (ckpt / "manifest.json").is_file():
        from hpinn.checkpoint import read_manifest

        metrics = dict(read_manifest(ckpt).metrics)
    still_improving = (
        trains_by_gradient and not cancelled
        and _still_improving(config, stopped_early, epochs_run, best_epoch)
    )  # fmt: skip
    return TrainResult(
        test_cycles=test_ids,
        test_split_source=run_info["split"]["source"],
        still_improving=still_improving,
        checkpoint_path=ckpt,
        metrics=metrics,
        epochs_run=epochs_run,
        best_epoch=best_epoch,
        stopped_early=stopped_early,
        cancelled=cancelled,
        elapsed_s=elapsed_before + _now(),
        history=history,
    )


def _training_info(
    config: TrainConfig, run_info: dict[str, Any], epoch: int, elapsed: float
) -> dict[str, Any]:
    return {
        "hyperparameters": config.to_dict(),
        "seed": config.seed,
        "best_epoch": epoch,
        "elapsed_s": elapsed,
        "cycles": run_info["cycles"],
        "split": run_info["split"],
        "torch_version": torch.__version__,
        "threads": torch.get_num_threads(),
    }


def _still_improving(
    config: TrainConfig, stopped_early: bool, epochs_run: int, best_epoch: int
) -> bool:
    """At the epoch cap with an improvement within the last ``patience`` epochs."""
    return (
        epochs_run > 0 and not stopped_early and epochs_run == config.epochs
        and epochs_run - best_epoch < config.patience
    )  # fmt: skip


def _finalise(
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
) -> dict[str, Any]:
    """Reload the best weights, evaluate them on the test cycles, rewrite the manifest."""
    from safetensors.torch import load_file

    from hpinn.checkpoint import read_manifest

    manifest = read_manifest(ckpt)
    meta = dataset.meta
    model = fac.build(
        manifest.kind, dict(manifest.architecture), meta.shovel, meta.material,
        dict(manifest.normalisation),
    )  # fmt: skip
    model.load_state_dict(load_file(str(ckpt / "model.safetensors")), strict=True)
    model.eval()
    metrics: dict[str, Any] = dict(manifest.metrics)
    if test_ids:
        report = evaluate_model(model, dataset.to_batch(test_ids), info={"split": "test"})
        metrics["test"] = report.to_dict()
    training = _training_info(config, run_info, best_epoch, elapsed)
    training.update({"epochs_run": epochs_run, "stopped_early": stopped_early,
                     "still_improving": _still_improving(config, stopped_early, epochs_run,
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

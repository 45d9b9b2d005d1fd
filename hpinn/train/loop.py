"""The training loop: seeded, early-stopped on a validation split, resumable, cancellable.

`fit(config, dataset, out_dir)` trains one model on the training cycles of ``dataset`` and
writes, under ``out_dir``::

    <out_dir>/checkpoint/    the best-on-validation model (hpinn.checkpoint format), with
                             validation and test metrics in its manifest
    <out_dir>/state/         resume state after the last finished epoch (safetensors + JSON)
    <out_dir>/history.json   one record per epoch (loss terms, validation figures, times)

Cycles (`split_cycles`, i.e. `hpinn.data.split.run_split`). The test cycles follow
``TrainConfig.test_split``: by default the dataset's recorded split; a file without one loses
``test_fraction`` of its cycles (drawn with the seed) to the test set, and the run says so
(`TrainResult.test_cycles`, ``training.split`` in the manifest); ``"none"`` keeps every cycle
for training. They are used once, at the end, for the manifest's test metrics: never for
early stopping. From the training cycles, a seeded random subset of ``max_train_cycles`` is
taken (all by default), then ``validation_fraction`` of those (at least one cycle) is held
out for early stopping.

Optimisation. Adam (learning rate 1e-3 as the paper §4.3) on ``model.loss(batch).total``,
mini-batches of ``batch_size`` cycles reshuffled every epoch with a generator seeded by
``seed`` and the epoch number (so a resumed run draws the same batches as an uninterrupted
one), optional global-norm gradient clipping and a stateless cosine schedule. A run sets the
process's C allocator to keep freed memory for reuse (`hpinn.runtime`: glibc's malloc
would otherwise fault in the large per-step buffers anew each step; process-wide, no value
changes).

Weight averaging (``weight_average_epochs`` > 0, `hpinn.train._averaging`): an exponential
moving average of the weights follows every optimiser step; validation, early stopping and the
saved checkpoint use the averaged weights, the optimiser the trained ones (both in the resume
state).

Early stopping. After every epoch the model predicts the validation cycles and gets a score
(`hpinn.train.validation`: mean RMSE / σ of hoist and crowd, lower is better); the checkpoint
is the best-scoring epoch's and the run stops after ``patience`` epochs without a better one.

Callbacks (`hpinn.train.callbacks`). Early stopping, the best checkpoint and the resume state
are callbacks that `fit` runs after every epoch, before the caller's ``callbacks``; the
``progress`` function gets a `Progress` per epoch, and ``should_stop()`` is polled before every
mini-batch: when it returns True the partial epoch is dropped, the state of the last finished
epoch stays on disk (so ``resume=True`` continues later) and `fit` returns with ``cancelled``.

The ``analytical`` kind has no gradient training: ``model.fit(train_batch)`` fits its k in
closed form, then it is validated, tested and saved like the others.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, nullcontext
from pathlib import Path
from typing import Any, Protocol

import torch
from torch import nn

from hpinn.checkpoint import read_manifest, save_checkpoint
from hpinn.data.split import SplitSource, run_split
from hpinn.data.split import test_split_source as _source_of
from hpinn.physics.config import MaterialConfig, ShovelConfig
from hpinn.runtime import keep_freed_memory
from hpinn.train._averaging import WeightAverage
from hpinn.train._finish import finalise, still_improving, training_info
from hpinn.train._model import DefaultFactory, ModelFactory, model_loss
from hpinn.train._model import prepared_view as _prepared_view
from hpinn.train._state import STATE_DIR, load_averaged, load_training_state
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
from hpinn.train.config import Progress, TrainConfig, TrainResult
from hpinn.train.validation import finite_or_none, force_sigma, validation_figures
from hpinn.types import SequenceBatch

__all__ = [
    "CHECKPOINT_DIR",
    "IdentificationWarning",
    "ModelFactory",
    "fit",
    "split_cycles",
    "test_split_source",
]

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


def test_split_source(dataset: _Data, config: TrainConfig) -> SplitSource:
    """Where a run's test cycles come from: ``"recorded"``, ``"drawn"`` or ``"none"``.

    Raises:
        ValueError: ``test_split="recorded"`` on a file without a recorded split.
    """
    return _source_of(dataset.meta.split, config.test_split)


def split_cycles(
    dataset: _Data, config: TrainConfig
) -> tuple[tuple[str, ...], tuple[str, ...], tuple[str, ...]]:
    """(train, validation, test) cycle ids of a run, as `fit` uses them (see module doc)."""
    return run_split(
        dataset.cycle_ids,
        dataset.meta.split,
        test_split=config.test_split,
        test_fraction=config.test_fraction,
        validation_fraction=config.validation_fraction,
        max_train_cycles=config.max_train_cycles,
        seed=config.seed,
    )


def _lr(config: TrainConfig, epoch: int) -> float:
    """Learning rate of the 1-based ``epoch``."""
    if config.lr_schedule == "constant":
        return config.learning_rate
    if config.lr_schedule == "step":  # the last lr_step_epochs at the low rate
        low = epoch > config.epochs - config.lr_step_epochs
        return config.learning_rate * (config.min_lr_fraction if low else 1.0)
    frac = config.min_lr_fraction + (1 - config.min_lr_fraction) * 0.5 * (
        1 + math.cos(math.pi * (epoch - 1) / max(1, config.epochs - 1))
    )
    return config.learning_rate * frac


def fit(
    config: TrainConfig,
    dataset: _Data,
    out_dir: str | Path,
    *,
    progress: Callable[[Progress], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    resume: bool = False,
    factory: ModelFactory | None = None,
    callbacks: Sequence[Callback] = (),
) -> TrainResult:
    """Train ``config.model_kind`` on ``dataset``; write the best checkpoint under ``out_dir``.

    Args:
        config: the run's hyper-parameters.
        dataset: a ``hpinn.data.Dataset`` with motor-force columns.
        out_dir: run directory (created); see the module docstring for its layout.
        progress: called with a `Progress` after every epoch (a `ProgressReporter`).
        should_stop: polled before every mini-batch; True cancels (a `Cancellation`).
        resume: continue from ``out_dir/state`` when present (the config, data fingerprint
            and cycles must match the interrupted run's); otherwise start afresh.
        factory: how to build the model (tests inject small models); default ``hpinn.models``.
        callbacks: more `hpinn.train.callbacks.Callback`s, called after fit's own (early
            stopping, best checkpoint, resume state) and before ``progress``/``should_stop``.
            A closed-form kind (``analytical``) runs no epoch and calls none of them.

    Returns:
        `TrainResult`.

    Raises:
        ValueError: the data has no motor forces, too few cycles, or ``resume`` finds a
            state written for another config or dataset.
    """
    started = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    fac: ModelFactory = factory if factory is not None else DefaultFactory()
    if config.threads is not None:
        torch.set_num_threads(config.threads)
    meta = dataset.meta
    shovel: ShovelConfig = meta.shovel
    material: MaterialConfig = meta.material
    train_ids, val_ids, test_ids = split_cycles(dataset, config)
    identification = None
    material_identification = None
    mode = config.identify_mode
    if mode is not None:
        identification = _identify(dataset, train_ids, shovel, config)
        shovel = identification.shovel
    if mode == "shovel+material":
        material_identification = _identify_material(dataset, train_ids, shovel, material)
        material = material_identification.material
    train_batch = dataset.to_batch(train_ids)
    val_batch = dataset.to_batch(val_ids)
    if train_batch.motor_forces is None:
        raise ValueError(
            "the dataset has no hoist_force/crowd_force columns: training needs the measured "
            "motor forces"
        )
    sigma = force_sigma(train_batch)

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
    if identification is not None:
        run_info["identification"] = identification.to_dict()
    if material_identification is not None:
        run_info["identification"]["believed_material"] = material_identification.believed.to_dict()
        run_info["identification"]["material"] = material_identification.to_dict()
    optimizer: torch.optim.Optimizer | None = None
    if trains_by_gradient:
        optimizer = torch.optim.Adam(
            model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay
        )
    state = LoopState(config, model, optimizer, out, run_info, started=started)
    if trains_by_gradient and config.weight_average_epochs > 0:
        steps = math.ceil(train_batch.batch_size / config.batch_size)
        state.averaging = WeightAverage(model, config.weight_average_epochs, steps)

    def save_best(s: LoopState) -> None:
        with _averaged(s):
            _save(s)

    def _save(s: LoopState) -> None:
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
            metrics={"validation": finite_or_none(s.validation)},
            training=training_info(config, run_info, s.epoch, s.elapsed()),
        )

    if not trains_by_gradient:
        _fit_closed_form(state, train_batch, val_batch, sigma, save_best)
    else:
        assert optimizer is not None
        if resume:
            _restore(state, load_training_state(out, model, optimizer))
        run = CallbackList(
            [
                EarlyStopping(config.patience, config.min_delta, config.min_epochs),
                BestCheckpoint(save_best),
                ResumeState(),
                *callbacks,
                *([ProgressReporter(progress)] if progress is not None else []),
                *([Cancellation(should_stop)] if should_stop is not None else []),
            ]
        )
        _train(state, run, train_batch, val_batch, sigma)

    (out / _HISTORY).write_text(json.dumps(state.history, indent=1) + "\n", encoding="utf-8")
    ckpt = out / CHECKPOINT_DIR
    epochs_run = state.epoch
    metrics: dict[str, Any] = {}
    if (ckpt / "manifest.json").is_file() and not state.cancelled:
        metrics = finalise(ckpt, dataset, test_ids, config, run_info, state.best_epoch,
                            state.elapsed(), fac, state.stopped_early, epochs_run,
                            shovel=shovel, material=material)  # fmt: skip
    elif (ckpt / "manifest.json").is_file():
        metrics = dict(read_manifest(ckpt).metrics)
    improving = (
        trains_by_gradient and not state.cancelled
        and still_improving(config, state.stopped_early, epochs_run, state.best_epoch)
    )  # fmt: skip
    return TrainResult(
        test_cycles=test_ids,
        test_split_source=run_info["split"]["source"],
        still_improving=improving,
        checkpoint_path=ckpt,
        metrics=metrics,
        epochs_run=epochs_run,
        best_epoch=state.best_epoch,
        stopped_early=state.stopped_early,
        cancelled=state.cancelled,
        elapsed_s=state.elapsed(),
        history=state.history,
    )


def _identify(dataset: _Data, train_ids: tuple[str, ...], believed: ShovelConfig,
              config: TrainConfig) -> Any:  # fmt: skip
    """`TrainConfig.identify`: the shovel identified from the training cycles (never the test
    cycles) with the settings `TrainConfig.identification` (friction, sensor lag), with a
    warning naming every number the data does not pin down."""
    import warnings

    from hpinn.physics.identify import IdentificationError, identify_shovel

    try:
        result = identify_shovel(dataset.to_batch(train_ids, dtype=torch.float64), believed,
                                 config.identification)  # fmt: skip
    except IdentificationError as exc:
        raise ValueError(f"TrainConfig.identify: {exc}; or train without identify") from exc
    if result.problems:
        warnings.warn(
            "identification: " + "; ".join(result.problems) + " (those numbers keep the "
            "file's values)",
            IdentificationWarning,
            stacklevel=3,
        )
    return result


def _identify_material(dataset: _Data, train_ids: tuple[str, ...], shovel: ShovelConfig,
                       believed: MaterialConfig) -> Any:  # fmt: skip
    """`TrainConfig.identify="shovel+material"`: the material identified from the training
    cycles' samples in the pile with the identified ``shovel``; a warning names every number
    the data does not pin down (those keep the file's values)."""
    import warnings

    from hpinn.physics.identify import IdentificationError
    from hpinn.physics.identify_material import identify_material

    try:
        result = identify_material(dataset.to_batch(train_ids, dtype=torch.float64), shovel,
                                   believed)  # fmt: skip
    except IdentificationError as exc:
        raise ValueError(f"TrainConfig.identify: {exc}; or identify the shovel only") from exc
    loose = [p for p in result.problems if not p.startswith(("external_friction", "cutting"))]
    if loose:
        warnings.warn(
            "material identification: " + "; ".join(loose) + " (those numbers keep the "
            "file's values)",
            IdentificationWarning,
            stacklevel=3,
        )
    return result


class IdentificationWarning(UserWarning):
    """`fit(identify=True)`: a number of the shovel is not identified by the data."""


def _fit_closed_form(
    state: LoopState,
    train_batch: SequenceBatch,
    val_batch: SequenceBatch,
    sigma: torch.Tensor,
    save_best: Callable[[LoopState], None],
) -> None:
    """A kind without gradient training: ``model.fit(train_batch)``, validated as epoch 0."""
    fit_fn = getattr(state.model, "fit", None)
    if not callable(fit_fn):
        raise ValueError(f"model kind {state.config.model_kind!r} has neither gradients nor fit()")
    fit_fn(train_batch)
    state.validation = validation_figures(state.model, val_batch, sigma,
                                          sensed=state.config.selection == "sensed",
                                          smoothing=state.config.selection_smoothing)  # fmt: skip
    state.best_score, state.best_epoch = state.validation["score"], 0
    state.history.append({"epoch": 0, "loss": {}, "validation": finite_or_none(state.validation),
                          "epoch_s": state.elapsed()})  # fmt: skip
    save_best(state)


@contextmanager
def _averaged(state: LoopState) -> Iterator[None]:
    """The model holding its averaged weights inside the block, when the run averages."""
    with state.averaging.applied(state.model) if state.averaging is not None else nullcontext():
        yield


def _restore(state: LoopState, loop: dict[str, Any] | None) -> None:
    """Continue from a saved resume state (model and optimiser already restored)."""
    if loop is None:
        return
    if loop["run"] != json.loads(json.dumps(state.run_info)):
        raise ValueError(
            f"{state.out_dir / STATE_DIR} was written for another config, dataset or split; "
            "resume with the same arguments, or train into a new --out directory"
        )
    state.epoch = int(loop["epoch"])
    state.best_score = float(loop["best_score"])
    state.best_epoch = int(loop["best_epoch"])
    state.bad_epochs = int(loop["bad_epochs"])
    state.elapsed_before = float(loop["elapsed_s"])
    state.history = list(loop["history"])
    state.stopped_early = bool(loop.get("stopped_early", False))
    if state.averaging is not None:
        tensors = load_averaged(state.out_dir)
        if tensors is None:
            raise ValueError(f"{state.out_dir / STATE_DIR} holds no averaged weights")
        state.averaging.restore(tensors, int(loop["averaged_updates"]))


def _train(
    state: LoopState,
    callbacks: Callback,
    train_batch: SequenceBatch,
    val_batch: SequenceBatch,
    sigma: torch.Tensor,
) -> None:
    """The epochs of a gradient-trained kind, from ``state.epoch + 1``; ``state.epoch`` ends
    as the last finished epoch (a cancelled epoch is dropped)."""
    config, model, optimizer = state.config, state.model, state.optimizer
    assert optimizer is not None
    keep_freed_memory()  # the step's large buffers reused, not faulted in anew (hpinn.runtime)
    n = train_batch.batch_size
    train_view = _prepared_view(model, train_batch)  # the motion fusion once per dataset
    val_view = _prepared_view(model, val_batch)  # and once for the validation cycles
    source = train_view if train_view is not None else train_batch
    callbacks.on_train_begin(state)
    for epoch in range(state.epoch + 1, config.epochs + 1):
        if state.stopped_early:
            break
        t0 = time.perf_counter()
        lr = _lr(config, epoch)
        for group in optimizer.param_groups:
            group["lr"] = lr
        state.learning_rate = lr
        state.epoch = epoch
        callbacks.on_epoch_begin(state)
        model.train()
        gen = torch.Generator().manual_seed(config.seed * 1_000_003 + epoch)
        perm = torch.randperm(n, generator=gen)
        sums: dict[str, float] = {}
        steps = 0
        for start in range(0, n, config.batch_size):
            callbacks.on_batch_begin(state)
            if state.cancelled:
                break
            mb = source.select(perm[start : start + config.batch_size])
            optimizer.zero_grad(set_to_none=True)
            terms = model_loss(model, mb, prepared=train_view is not None)
            if not torch.isfinite(terms.total):
                raise FloatingPointError(
                    f"epoch {epoch}: the training loss is {float(terms.total)} "
                    f"({terms.as_dict()}); lower learning_rate or enable grad_clip"
                )
            terms.total.backward()  # type: ignore[no-untyped-call]
            if config.grad_clip is not None:
                nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
            optimizer.step()
            if state.averaging is not None:
                state.averaging.update(model)
            for key, value in terms.as_dict().items():
                sums[key] = sums.get(key, 0.0) + value
            steps += 1
            callbacks.on_batch_end(state)
        if state.cancelled:
            # The partial epoch is dropped: the state on disk is the one saved after the
            # last finished epoch, from which ``resume=True`` continues exactly.
            state.epoch = epoch - 1
            break
        state.loss = {k: v / max(1, steps) for k, v in sums.items()}
        with _averaged(state):
            state.validation = validation_figures(model, val_batch, sigma, view=val_view,
                                                  sensed=config.selection == "sensed",
                                                  smoothing=config.selection_smoothing)  # fmt: skip
        state.epoch_s = time.perf_counter() - t0
        state.history.append(
            {
                "epoch": epoch,
                "loss": state.loss,
                "validation": finite_or_none(state.validation),
                "epoch_s": state.epoch_s,
                "learning_rate": lr,
            }
        )
        callbacks.on_epoch_end(state)
    callbacks.on_train_end(state)

"""Callbacks of the training loop: early stopping, best checkpoint, resume state, progress, cancel.

In the manner of deepxde's ``callbacks.py`` (and Keras'): a `Callback` has one method per
moment of `hpinn.train.fit` — ``on_train_begin``, ``on_epoch_begin``, ``on_batch_begin``,
``on_batch_end``, ``on_epoch_end``, ``on_train_end`` — each given the run's shared
`LoopState`; a `CallbackList` calls its callbacks in order. `fit` always runs its own
callbacks first, in this order, then the caller's (``fit(callbacks=[...])``)::

    EarlyStopping(patience, min_delta)   the validation score: best so far, patience counter
    BestCheckpoint(save)                 rewrites <out>/checkpoint when the score improved
    ResumeState()                        <out>/state after every finished epoch (resume=True)

so that a caller's ``on_epoch_end`` sees this epoch's verdict (``state.improved``,
``state.best_epoch``, ``state.stopped_early``) and the files already written (the job runner
publishes them). `ProgressReporter` turns ``on_epoch_end`` into a `Progress` record for a
function (``fit(progress=...)``); `Cancellation` polls a ``should_stop()`` before every
mini-batch (``fit(should_stop=...)``) and cancels the run: the partial epoch is dropped and
the state on disk is the one after the last finished epoch, from which ``resume=True``
continues exactly.

A callback stops a run in one of two ways: ``state.cancelled = True`` in ``on_batch_begin``
(at once, before that mini-batch) or ``state.stopped_early = True`` in ``on_epoch_end``
(after that epoch).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from hpinn.train._averaging import WeightAverage
from hpinn.train._state import save_training_state
from hpinn.train.config import Progress, TrainConfig

__all__ = [
    "BestCheckpoint",
    "Callback",
    "CallbackList",
    "Cancellation",
    "EarlyStopping",
    "LoopState",
    "ProgressReporter",
    "ResumeState",
]


@dataclass
class LoopState:
    """What the loop and its callbacks share during one run (mutable).

    Attributes:
        config: the run's `TrainConfig`.
        model: the model being trained.
        optimizer: its optimiser (None for a closed-form kind).
        out_dir: the run directory.
        run_info: the run's identity (config, data fingerprint, cycles, split), kept in the
            resume state and the manifest.
        epoch: the epoch running, or just finished (1-based; 0 before the first).
        learning_rate: the learning rate of ``epoch``.
        loss: mean training loss terms of the finished epoch.
        validation: validation figures of the finished epoch (``score``, R², RMSE, ``loss_*``).
        epoch_s: wall time of the finished epoch (s).
        best_score: best validation score so far (lower is better).
        best_epoch: the epoch that set it.
        bad_epochs: epochs since the last improvement.
        improved: whether the finished epoch set the best score.
        stopped_early: no improvement for ``patience`` epochs: no further epoch runs.
        cancelled: the run was cancelled (its partial epoch is dropped).
        history: one record per finished epoch (what ``history.json`` holds).
        elapsed_before: wall time of earlier, resumed parts of the run (s).
        started: ``time.perf_counter()`` when this part started.
        averaging: the moving average of the weights (`TrainConfig.weight_average_epochs`),
            None when off; validation and the checkpoint then use its weights.
    """

    config: TrainConfig
    model: nn.Module
    optimizer: torch.optim.Optimizer | None
    out_dir: Path
    run_info: dict[str, Any]
    epoch: int = 0
    learning_rate: float = math.nan
    loss: dict[str, float] = field(default_factory=dict)
    validation: dict[str, float] = field(default_factory=dict)
    epoch_s: float = 0.0
    best_score: float = math.inf
    best_epoch: int = 0
    bad_epochs: int = 0
    improved: bool = False
    stopped_early: bool = False
    cancelled: bool = False
    history: list[dict[str, Any]] = field(default_factory=list)
    elapsed_before: float = 0.0
    started: float = field(default_factory=time.perf_counter)
    averaging: WeightAverage | None = None

    def elapsed(self) -> float:
        """Wall time of the whole run so far (s), earlier resumed parts included."""
        return self.elapsed_before + (time.perf_counter() - self.started)


class Callback:
    """Base class: override the moments of the loop a callback needs (each a no-op here)."""

    def on_train_begin(self, state: LoopState) -> None:
        """Before the first epoch (after a resume has restored ``state``)."""

    def on_epoch_begin(self, state: LoopState) -> None:
        """Before the mini-batches of ``state.epoch``."""

    def on_batch_begin(self, state: LoopState) -> None:
        """Before each mini-batch; set ``state.cancelled`` to cancel the run here."""

    def on_batch_end(self, state: LoopState) -> None:
        """After each optimiser step."""

    def on_epoch_end(self, state: LoopState) -> None:
        """After ``state.epoch`` is trained and validated (``state.validation`` set)."""

    def on_train_end(self, state: LoopState) -> None:
        """After the last epoch, on cancellation too (before the test evaluation)."""


class CallbackList(Callback):
    """Several callbacks called in order."""

    def __init__(self, callbacks: Iterable[Callback] = ()) -> None:
        self.callbacks: list[Callback] = list(callbacks)

    def on_train_begin(self, state: LoopState) -> None:
        for c in self.callbacks:
            c.on_train_begin(state)

    def on_epoch_begin(self, state: LoopState) -> None:
        for c in self.callbacks:
            c.on_epoch_begin(state)

    def on_batch_begin(self, state: LoopState) -> None:
        for c in self.callbacks:
            c.on_batch_begin(state)

    def on_batch_end(self, state: LoopState) -> None:
        for c in self.callbacks:
            c.on_batch_end(state)

    def on_epoch_end(self, state: LoopState) -> None:
        for c in self.callbacks:
            c.on_epoch_end(state)

    def on_train_end(self, state: LoopState) -> None:
        for c in self.callbacks:
            c.on_train_end(state)


class EarlyStopping(Callback):
    """Tracks the best validation score and stops after ``patience`` epochs without one.

    An epoch *improves* when its ``score`` is below ``best_score · (1 − min_delta)``; it
    then becomes ``state.best_score`` / ``best_epoch`` and the patience counter
    ``bad_epochs`` restarts. The run stops early (``state.stopped_early``) when
    ``bad_epochs`` reaches ``patience`` before the last epoch of the run, and not before
    epoch ``min_epochs`` (`TrainConfig.min_epochs`; 0: no such floor).
    """

    def __init__(self, patience: int, min_delta: float, min_epochs: int = 0) -> None:
        self.patience = patience
        self.min_delta = min_delta
        self.min_epochs = min_epochs

    def on_epoch_end(self, state: LoopState) -> None:
        score = state.validation["score"]
        state.improved = score < state.best_score * (1 - self.min_delta)
        if state.improved:
            state.best_score, state.best_epoch, state.bad_epochs = score, state.epoch, 0
        else:
            state.bad_epochs += 1
        state.stopped_early = (
            state.bad_epochs >= self.patience
            and self.min_epochs <= state.epoch < state.config.epochs
        )


class BestCheckpoint(Callback):
    """Saves the model when the epoch improved the validation score (``state.improved``).

    Args:
        save: writes the checkpoint of the model as it is now (``save(state)``).
    """

    def __init__(self, save: Callable[[LoopState], None]) -> None:
        self.save = save

    def on_epoch_end(self, state: LoopState) -> None:
        if state.improved:
            self.save(state)


class ResumeState(Callback):
    """Writes ``<out>/state`` (weights, optimiser, counters, history) after every epoch."""

    def on_epoch_end(self, state: LoopState) -> None:
        averaging = state.averaging
        loop: dict[str, Any] = {
            "run": state.run_info,
            "epoch": state.epoch,
            "best_score": state.best_score,
            "best_epoch": state.best_epoch,
            "bad_epochs": state.bad_epochs,
            "elapsed_s": state.elapsed(),
            "history": state.history,
            "stopped_early": state.stopped_early,
        }
        extra = None
        if averaging is not None:
            loop["averaged_updates"] = averaging.updates
            extra = averaging.tensors()
        save_training_state(state.out_dir, state.model, state.optimizer, loop, extra=extra)


class ProgressReporter(Callback):
    """Hands a `Progress` record of every finished epoch to ``report``."""

    def __init__(self, report: Callable[[Progress], None]) -> None:
        self.report = report

    def on_epoch_end(self, state: LoopState) -> None:
        self.report(
            Progress(
                epoch=state.epoch,
                epochs=state.config.epochs,
                loss=state.loss,
                validation=state.validation,
                elapsed_s=state.elapsed(),
                epoch_s=state.epoch_s,
                best_epoch=state.best_epoch,
                improved=state.improved,
                learning_rate=state.learning_rate,
            )
        )


class Cancellation(Callback):
    """Cancels the run when ``should_stop()`` returns True (polled before every mini-batch)."""

    def __init__(self, should_stop: Callable[[], bool]) -> None:
        self.should_stop = should_stop

    def on_batch_begin(self, state: LoopState) -> None:
        if self.should_stop():
            state.cancelled = True

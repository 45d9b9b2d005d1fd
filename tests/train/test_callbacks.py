"""The training loop's callbacks: early stopping, best checkpoint, cancellation, caller hooks."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest
from torch import nn

from hpinn.checkpoint import read_manifest
from hpinn.train import (
    Callback,
    CallbackList,
    EarlyStopping,
    LoopState,
    Progress,
    TrainConfig,
    fit,
)
from hpinn.train._state import STATE_DIR
from tests.train.test_loop import CFG, _dataset, _Factory

# Before the loop was split into callbacks (main at 2a62a60), `fit(CFG, _dataset(), ...)` with
# the test factory gave these per-epoch figures; the callbacks must not change a seeded run.
_BEFORE_SUPERVISED = [
    3.2819633484, 2.4391339421, 1.8203700185, 1.3327711523, 0.9696614593, 0.678046912,
    0.4717828929, 0.3400601521, 0.2689393945, 0.2283901274, 0.2007837668, 0.1764149591,
]  # fmt: skip
_BEFORE_SCORE = [
    1.6715983439956172, 1.472836114094481, 1.2881962677511634, 1.117417506477436,
    0.9560969230292305, 0.8022087657173468, 0.6744432564525297, 0.5881496483040538,
    0.5383836625163835, 0.5036047291215691, 0.47126163830870227, 0.4289231734787098,
]  # fmt: skip


def _state(epochs: int = 100) -> LoopState:
    cfg = TrainConfig(model_kind="lstm", epochs=epochs)
    return LoopState(cfg, nn.Linear(1, 1), None, Path("."), {})


def _scripted(scores: list[float], stopper: EarlyStopping, epochs: int = 100) -> LoopState:
    """Feed one validation score per epoch until the callback stops the run."""
    state = _state(epochs)
    for epoch, score in enumerate(scores, start=1):
        if state.stopped_early:
            break
        state.epoch = epoch
        state.validation = {"score": score}
        stopper.on_epoch_end(state)
    return state


def test_early_stopping_stops_after_patience_epochs_without_improvement() -> None:
    # best at epoch 3 (2.0); epochs 4, 5, 6 do not beat it: patience 3 runs out at epoch 6
    state = _scripted([4.0, 3.0, 2.0, 2.5, 2.0, 3.0, 1.0, 0.5], EarlyStopping(3, 0.0))
    assert state.stopped_early and state.epoch == 6
    assert (state.best_epoch, state.best_score, state.bad_epochs) == (3, 2.0, 3)
    # an improvement resets the counter: 2 bad, better, 2 bad -> still running at epoch 6
    state = _scripted([4.0, 5.0, 5.0, 3.0, 4.0, 4.0], EarlyStopping(3, 0.0))
    assert not state.stopped_early and state.best_epoch == 4 and state.bad_epochs == 2


def test_early_stopping_min_delta_is_relative_and_last_epoch_is_not_early() -> None:
    # 0.99995 is not 0.01 % below 1.0: no improvement with min_delta 1e-4
    state = _scripted([1.0, 0.99995, 0.99995], EarlyStopping(2, 1e-4))
    assert state.stopped_early and state.best_epoch == 1 and state.epoch == 3
    state = _scripted([1.0, 0.99, 0.98], EarlyStopping(2, 1e-4))
    assert not state.stopped_early and state.best_epoch == 3
    # patience running out on the run's last epoch is the epoch cap, not an early stop
    state = _scripted([1.0, 2.0, 2.0], EarlyStopping(2, 0.0), epochs=3)
    assert state.bad_epochs == 2 and not state.stopped_early


def test_fit_with_callbacks_gives_the_same_run_as_before_the_split(tmp_path: Path) -> None:
    result = fit(CFG, _dataset(), tmp_path, factory=_Factory())
    supervised = [h["loss"]["supervised"] for h in result.history]
    score = [h["validation"]["score"] for h in result.history]
    assert supervised == pytest.approx(_BEFORE_SUPERVISED, rel=1e-5)
    assert score == pytest.approx(_BEFORE_SCORE, rel=1e-5)
    assert result.best_epoch == 12


def test_best_checkpoint_holds_the_best_epoch(tmp_path: Path) -> None:
    # lr high enough that the validation score goes up and down: the best is not the last
    cfg = replace(CFG, learning_rate=0.3, epochs=10, grad_clip=None)
    result = fit(cfg, _dataset(), tmp_path, factory=_Factory())
    scores = [h["validation"]["score"] for h in result.history]
    best = 1 + min(range(len(scores)), key=scores.__getitem__)
    assert best != len(scores)  # the scenario this test is about
    assert result.best_epoch == best
    manifest = read_manifest(result.checkpoint_path)
    assert manifest.training["best_epoch"] == best
    assert manifest.metrics["validation"]["score"] == scores[best - 1]


class _Recorder(Callback):
    """Logs the moments it is called at, and what the loop had written by then."""

    def __init__(self, out: Path, cancel_at: tuple[int, int] | None = None) -> None:
        self.out = out
        self.events: list[str] = []
        self.batches = 0
        self.cancel_at = cancel_at
        self.saved_epochs: list[int] = []

    def on_train_begin(self, state: LoopState) -> None:
        self.events.append("train_begin")

    def on_epoch_begin(self, state: LoopState) -> None:
        self.events.append(f"epoch_begin {state.epoch}")
        self.batches = 0

    def on_batch_begin(self, state: LoopState) -> None:
        self.batches += 1
        if self.cancel_at == (state.epoch, self.batches):
            state.cancelled = True

    def on_epoch_end(self, state: LoopState) -> None:
        self.events.append(f"epoch_end {state.epoch}")
        loop = json.loads((self.out / STATE_DIR / "state.json").read_text())["loop"]
        self.saved_epochs.append(loop["epoch"])  # fit's own callbacks ran first

    def on_train_end(self, state: LoopState) -> None:
        self.events.append("train_end")


def test_caller_callbacks_run_after_fits_own_in_order(tmp_path: Path) -> None:
    rec = _Recorder(tmp_path)
    seen: list[Progress] = []
    cfg = replace(CFG, epochs=3)
    fit(cfg, _dataset(), tmp_path, factory=_Factory(), callbacks=[rec], progress=seen.append)
    assert rec.events == ["train_begin", "epoch_begin 1", "epoch_end 1", "epoch_begin 2",
                          "epoch_end 2", "epoch_begin 3", "epoch_end 3", "train_end"]  # fmt: skip
    assert rec.saved_epochs == [1, 2, 3]  # the resume state was on disk for each epoch
    assert [p.epoch for p in seen] == [1, 2, 3]


def test_a_callback_cancels_inside_an_epoch_and_resume_finishes_the_run(tmp_path: Path) -> None:
    data = _dataset()
    full = fit(CFG, data, tmp_path / "full", factory=_Factory())
    rec = _Recorder(tmp_path / "run", cancel_at=(4, 2))  # the 2nd mini-batch of epoch 4
    part = fit(CFG, data, tmp_path / "run", factory=_Factory(), callbacks=[rec])
    assert part.cancelled and part.epochs_run == 3 and len(part.history) == 3
    assert rec.events[-2:] == ["epoch_begin 4", "train_end"]  # epoch 4 never ended
    resumed = fit(CFG, data, tmp_path / "run", resume=True, factory=_Factory())
    assert resumed.epochs_run == 12 and not resumed.cancelled
    assert read_manifest(resumed.checkpoint_path).weights_sha256 == (
        read_manifest(full.checkpoint_path).weights_sha256
    )


def test_should_stop_keyword_is_a_cancellation_polled_once_per_batch(tmp_path: Path) -> None:
    polls = 0

    def stop() -> bool:
        nonlocal polls
        polls += 1
        return polls == 3 * 4 + 1  # 4 mini-batches per epoch: the first batch of epoch 4

    result = fit(CFG, _dataset(), tmp_path, factory=_Factory(), should_stop=stop)
    assert result.cancelled and result.epochs_run == 3 and polls == 13
    assert [h["epoch"] for h in result.history] == [1, 2, 3]


def test_callback_list_calls_every_callback_in_order() -> None:
    calls: list[tuple[str, str]] = []

    class Named(Callback):
        def __init__(self, name: str) -> None:
            self.name = name

        def on_epoch_end(self, state: LoopState) -> None:
            calls.append((self.name, "end"))

        def on_batch_end(self, state: LoopState) -> None:
            calls.append((self.name, "batch"))

    both = CallbackList([Named("a"), Named("b")])
    both.on_batch_end(_state())
    both.on_epoch_end(_state())
    both.on_train_begin(_state())  # no-op in both
    assert calls == [("a", "batch"), ("b", "batch"), ("a", "end"), ("b", "end")]

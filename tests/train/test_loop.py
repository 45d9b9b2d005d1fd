"""The training loop with a small real model: seeded, early stopping, cancel + resume."""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pytest
import torch
from torch import Tensor, nn

from hpinn.checkpoint import read_manifest, verify
from hpinn.data.dataset import Dataset
from hpinn.data.meta import DatasetMeta, Split
from hpinn.physics.config import MaterialConfig, ShovelConfig, load_material, load_shovel
from hpinn.train import Progress, TrainConfig, fit, split_cycles
from hpinn.types import LoadPrediction, SequenceBatch


@dataclass(frozen=True)
class _Terms:
    total: Tensor
    supervised: Tensor

    def as_dict(self) -> dict[str, float]:
        return {"total": float(self.total.detach()), "supervised": float(self.supervised.detach())}


class _Linear(nn.Module):
    """Forces = linear map of [q, q̇, q̈, d]; MSE loss on normalised forces (masked)."""

    kind: ClassVar[str] = "lstm"
    requires_training: ClassVar[bool] = True

    def __init__(self, scale: list[float]) -> None:
        super().__init__()
        self.lin = nn.Linear(7, 2)
        self.scale: Tensor
        self.register_buffer("scale", torch.tensor(scale))

    def forward(self, batch: SequenceBatch, material: Any = None) -> LoadPrediction:
        x = torch.cat([batch.q, batch.qd, batch.qdd, batch.depth[..., None]], dim=-1)
        y = self.lin(x) * self.scale
        return LoadPrediction(hoist_force=y[..., 0], crowd_force=y[..., 1])

    def loss(self, batch: SequenceBatch) -> _Terms:
        assert batch.motor_forces is not None
        err = (self(batch).motor_forces - batch.motor_forces) / self.scale
        mse = err[batch.mask].square().mean()
        return _Terms(total=mse, supervised=mse)


class _Fitted(_Linear):
    """A closed-form model (like the analytical baseline): least squares in fit()."""

    kind: ClassVar[str] = "analytical"
    requires_training: ClassVar[bool] = False

    def fit(self, batch: SequenceBatch) -> None:
        assert batch.motor_forces is not None
        x = torch.cat([batch.q, batch.qd, batch.qdd, batch.depth[..., None]], dim=-1)
        x1 = torch.cat([x, torch.ones_like(x[..., :1])], dim=-1)[batch.mask].double()
        y = (batch.motor_forces / self.scale)[batch.mask].double()
        sol = torch.linalg.lstsq(x1, y).solution.float()
        with torch.no_grad():
            self.lin.weight.copy_(sol[:7].T)
            self.lin.bias.copy_(sol[7])


class _Factory:
    def __init__(self) -> None:
        self.built = 0

    def normalisation(
        self, batch: SequenceBatch, shovel: ShovelConfig, material: MaterialConfig
    ) -> dict[str, Any]:
        assert batch.motor_forces is not None
        return {"scale": batch.motor_forces[batch.mask].std(0).tolist()}

    def build(
        self, kind: str, config: dict[str, Any], shovel: ShovelConfig,
        material: MaterialConfig, normalisation: dict[str, Any],
    ) -> nn.Module:  # fmt: skip
        self.built += 1
        cls = _Fitted if kind == "analytical" else _Linear
        return cls(normalisation["scale"])

    def architecture(self, model: nn.Module) -> dict[str, Any]:
        return {"inputs": 7}


def _dataset(n_cycles: int = 24, steps: int = 15, seed: int = 0) -> Dataset:
    rng = np.random.default_rng(seed)
    cols: dict[str, list[Any]] = {c: [] for c in (
        "cycle_id", "t", "psi", "r", "psi_dot", "r_dot", "psi_ddot", "r_ddot", "depth",
        "hoist_force", "crowd_force")}  # fmt: skip
    w = rng.normal(size=(7, 2))
    for c in range(n_cycles):
        x = rng.normal(size=(steps, 7))
        x[:, 6] = np.abs(x[:, 6])
        f = (x @ w) * 1e5 + 3e5 + rng.normal(size=(steps, 2)) * 1e3
        cols["cycle_id"] += [c] * steps
        cols["t"] += list(np.arange(steps) * 0.1)
        for j, name in enumerate(("psi", "r", "psi_dot", "r_dot", "psi_ddot", "r_ddot", "depth")):
            cols[name] += list(x[:, j])
        cols["hoist_force"] += list(f[:, 0])
        cols["crowd_force"] += list(f[:, 1])
    ids = [str(c) for c in range(n_cycles)]
    meta = DatasetMeta(
        shovel=load_shovel("wk55"), material=load_material("ore"), dt=0.1,
        split=Split(train=tuple(ids[: n_cycles - 4]), test=tuple(ids[n_cycles - 4 :])),
    )  # fmt: skip
    return Dataset.from_frame({k: np.asarray(v) for k, v in cols.items()}, meta)


CFG = TrainConfig(
    model_kind="lstm", epochs=12, batch_size=4, learning_rate=3e-2, seed=3, patience=50,
    validation_fraction=0.2,
)  # fmt: skip


def test_split_never_uses_test_cycles_and_is_seeded() -> None:
    data = _dataset()
    train, val, test = split_cycles(data, CFG)
    assert data.meta.split is not None and test == data.meta.split.test
    assert not (set(train) | set(val)) & set(test)
    assert len(val) == 4 and len(train) == 16
    assert split_cycles(data, CFG) == (train, val, test)
    few = split_cycles(data, TrainConfig(model_kind="lstm", max_train_cycles=5))
    assert len(few[0]) + len(few[1]) == 5


def test_fit_learns_writes_checkpoint_and_is_deterministic(tmp_path: Path) -> None:
    data = _dataset()
    seen: list[Progress] = []
    result = fit(CFG, data, tmp_path / "a", progress=seen.append, factory=_Factory())
    assert [p.epoch for p in seen] == list(range(1, 13))
    assert seen[-1].validation["score"] < 0.5 * seen[0].validation["score"]
    assert seen[-1].loss["supervised"] < seen[0].loss["supervised"]
    manifest = verify(result.checkpoint_path)
    assert manifest.kind == "lstm" and manifest.data_fingerprint == data.fingerprint
    assert manifest.training["seed"] == 3 and manifest.training["epochs_run"] == 12
    test = manifest.metrics["test"]["metrics"]["noisy"]["hoist_force"]
    assert test["samples"] == 4 * 15 and test["r2"] > 0.5
    assert result.best_epoch == max(seen, key=lambda p: -p.validation["score"]).epoch
    history = json.loads((tmp_path / "a" / "history.json").read_text())
    assert len(history) == 12
    again = fit(CFG, data, tmp_path / "b", factory=_Factory())
    assert read_manifest(again.checkpoint_path).weights_sha256 == manifest.weights_sha256


def test_early_stopping_on_validation(tmp_path: Path) -> None:
    cfg = TrainConfig(model_kind="lstm", epochs=30, batch_size=4, learning_rate=1e-9,
                      patience=3, seed=0)  # fmt: skip
    result = fit(cfg, _dataset(), tmp_path, factory=_Factory())
    assert result.stopped_early and result.epochs_run <= 1 + 3 + 1
    assert not result.cancelled


def test_cancel_then_resume_equals_uninterrupted(tmp_path: Path) -> None:
    data = _dataset()
    full = fit(CFG, data, tmp_path / "full", factory=_Factory())
    calls = 0

    def stop() -> bool:
        nonlocal calls
        calls += 1
        return calls > 4 * 5 + 2  # 4 mini-batches per epoch: cancel inside epoch 6

    part = fit(CFG, data, tmp_path / "run", should_stop=stop, factory=_Factory())
    assert part.cancelled and part.epochs_run == 5
    resumed = fit(CFG, data, tmp_path / "run", resume=True, factory=_Factory())
    assert not resumed.cancelled and resumed.epochs_run == 12
    assert [h["epoch"] for h in resumed.history] == list(range(1, 13))
    a = read_manifest(full.checkpoint_path).weights_sha256
    b = read_manifest(resumed.checkpoint_path).weights_sha256
    assert a == b
    other = TrainConfig(**{**CFG.__dict__, "learning_rate": 1e-2})
    with pytest.raises(ValueError, match="another config"):
        fit(other, data, tmp_path / "run", resume=True, factory=_Factory())


def test_closed_form_kind_is_fitted_not_trained(tmp_path: Path) -> None:
    cfg = TrainConfig(model_kind="analytical", epochs=5)
    result = fit(cfg, _dataset(), tmp_path, factory=_Factory())
    assert result.epochs_run == 0 and result.best_epoch == 0
    m = read_manifest(result.checkpoint_path)
    assert m.metrics["validation"]["hoist_r2"] > 0.9
    assert m.metrics["test"]["metrics"]["noisy"]["crowd_force"]["r2"] > 0.9


def test_config_errors_name_the_field() -> None:
    with pytest.raises(ValueError, match="model_kind"):
        TrainConfig(model_kind="transformer")
    with pytest.raises(ValueError, match="validation_fraction"):
        TrainConfig(validation_fraction=1.0)
    with pytest.raises(ValueError, match="max_train_cycles"):
        TrainConfig(max_train_cycles=1)


def test_step_schedule_lowers_the_rate_for_the_last_epochs_only() -> None:
    """lr_schedule="step": learning_rate for epochs 1 … E − N, min_lr_fraction × it for the
    last N; the constant schedule is unchanged by the new fields."""
    from hpinn.train.loop import _lr

    config = TrainConfig(epochs=12, learning_rate=2e-3, lr_schedule="step", lr_step_epochs=3,
                         min_lr_fraction=0.1)  # fmt: skip
    rates = [_lr(config, e) for e in range(1, 13)]
    assert rates[:9] == [2e-3] * 9
    assert rates[9:] == pytest.approx([2e-4] * 3, rel=1e-15)
    constant = replace(config, lr_schedule="constant")
    assert [_lr(constant, e) for e in range(1, 13)] == [2e-3] * 12
    with pytest.raises(ValueError, match="lr_step_epochs must be < epochs"):
        replace(config, lr_step_epochs=12)
    with pytest.raises(ValueError, match="lr_step_epochs must be an integer >= 1"):
        TrainConfig(lr_step_epochs=0)
    TrainConfig(epochs=5, lr_step_epochs=10)  # unused by the constant schedule: no error


def test_test_split_option_says_what_is_held_out(tmp_path: Path) -> None:
    recorded = _dataset(n_cycles=10)
    unsplit = recorded.with_meta(replace(recorded.meta, split=None))
    cfg = replace(CFG, epochs=2)
    # auto on a file without a split: test_fraction drawn with the seed, and named
    drawn = fit(cfg, unsplit, tmp_path / "drawn", factory=_Factory())
    assert drawn.test_split_source == "drawn" and len(drawn.test_cycles) == 2
    manifest = read_manifest(drawn.checkpoint_path)
    assert manifest.training["split"] == {"source": "drawn", "test": list(drawn.test_cycles)}
    assert "test" in manifest.metrics
    # none: every cycle trains (validation carved from them), no test metrics
    none = fit(replace(cfg, test_split="none"), unsplit, tmp_path / "none", factory=_Factory())
    assert none.test_cycles == () and none.test_split_source == "none"
    assert "test" not in read_manifest(none.checkpoint_path).metrics
    train, val, test = split_cycles(unsplit, replace(cfg, test_split="none"))
    assert test == () and len(train) + len(val) == 10
    # recorded: the file's split, or a clear error without one
    rec = fit(replace(cfg, test_split="recorded"), recorded, tmp_path / "rec", factory=_Factory())
    assert rec.test_split_source == "recorded" and rec.test_cycles == ("6", "7", "8", "9")
    with pytest.raises(ValueError, match="no recorded train/test split"):
        fit(replace(cfg, test_split="recorded"), unsplit, tmp_path / "x", factory=_Factory())
    with pytest.raises(ValueError, match="test_split"):
        TrainConfig(test_split="half")  # type: ignore[arg-type]


def test_run_at_epoch_cap_still_improving_says_so(tmp_path: Path) -> None:
    improving = fit(CFG, _dataset(), tmp_path / "a", factory=_Factory())  # lr 3e-2: improves
    assert not improving.stopped_early and improving.still_improving
    assert read_manifest(improving.checkpoint_path).training["still_improving"] is True
    flat = replace(CFG, learning_rate=1e-9, patience=3, epochs=4)  # nothing improves after 1
    stalled = fit(flat, _dataset(), tmp_path / "b", factory=_Factory())
    assert stalled.epochs_run == 4 and not stalled.stopped_early
    assert not stalled.still_improving


@pytest.mark.slow  # two real HPINN runs on simulated cycles: ~50 s on a loaded 2-core machine
@pytest.mark.parametrize("smoothing", [1.0])
def test_motion_fused_once_per_dataset_trains_identically(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, smoothing: float
) -> None:
    """The cached per-dataset motion fusion gives the same run as fusing every minibatch."""
    import warnings

    from hpinn.models import HPINNConfig
    from hpinn.simulate.simulator import SimulationConfig, simulate
    from hpinn.train import loop

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        data = simulate(
            SimulationConfig(shovel=load_shovel("wk55"), material=load_material("ore"),
                             n_cycles=12, duration=12.0, noise=0.05, seed=2, test_fraction=0.25)
        ).dataset  # fmt: skip
    cfg = TrainConfig(
        model_kind="hpinn", epochs=2, batch_size=3, learning_rate=1e-3, seed=5, patience=50,
        validation_fraction=0.2,
        model=HPINNConfig(hidden=8, normal_lstm_layers=1, motion_smoothing=smoothing),
    )  # fmt: skip
    calls: list[int] = []
    fuse = loop._prepared_view

    def counted(model: nn.Module, batch: SequenceBatch) -> SequenceBatch | None:
        calls.append(batch.batch_size)
        return fuse(model, batch)

    monkeypatch.setattr(loop, "_prepared_view", counted)
    cached = fit(cfg, data, tmp_path / "cached")
    # the 7 training cycles fused once, not once per minibatch, and the 2 validation cycles
    # once, not once per epoch
    assert calls == [7, 2]
    monkeypatch.setattr(loop, "_prepared_view", lambda model, batch: None)
    every = fit(cfg, data, tmp_path / "every")
    # The same run up to the floating-point rounding of the banded solve: LAPACK's summation
    # order depends on where a sequence sits in the batched system (7 cycles at once against
    # minibatches of 3), so the figures agree to float32 rounding, not bit for bit.
    for mine, theirs in zip(cached.history, every.history, strict=True):
        for part in ("loss", "validation"):
            assert mine[part].keys() == theirs[part].keys()
            for name, value in mine[part].items():
                assert value == pytest.approx(theirs[part][name], rel=1e-5, abs=1e-12), (part, name)
    reference = _weights(every.checkpoint_path)
    for name, tensor in _weights(cached.checkpoint_path).items():
        torch.testing.assert_close(tensor, reference[name], rtol=1e-5, atol=1e-7)
    # and the cached path itself is deterministic for a seed: bit for bit the same weights
    calls.clear()
    monkeypatch.setattr(loop, "_prepared_view", counted)
    again = fit(cfg, data, tmp_path / "again")
    a = read_manifest(cached.checkpoint_path).weights_sha256
    assert read_manifest(again.checkpoint_path).weights_sha256 == a


def _weights(checkpoint: Path) -> dict[str, Tensor]:
    from safetensors.torch import load_file

    return load_file(str(checkpoint / "model.safetensors"))

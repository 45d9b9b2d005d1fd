"""Model selection: the sensed score of a model with a sensor lag, the smoothed score, the
floor on early stopping, and the identification settings of `TrainConfig.identify`."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from torch import Tensor, nn

from hpinn.data.dataset import Dataset
from hpinn.data.meta import DatasetMeta, Split
from hpinn.models._drives import DriveEffects
from hpinn.physics.config import load_material, load_shovel
from hpinn.physics.identify import IdentificationConfig
from hpinn.physics.sensor import first_order_lag
from hpinn.train import EarlyStopping, TrainConfig, fit
from hpinn.train.validation import (
    force_sigma,
    moving_average,
    smoothing_window,
    validation_figures,
)
from hpinn.types import LoadPrediction, SequenceBatch
from tests.train.test_callbacks import _scripted

_TAU = 0.5  # s, the sensor lag of the synthetic measurements
_W = torch.tensor([[2.0, -1.0], [0.5, 1.5], [1.0, 0.3], [-0.7, 0.2], [0.1, 0.4], [0.2, -0.3],
                   [0.8, 0.6]], dtype=torch.float64)  # fmt: skip


def _delivered(batch: SequenceBatch) -> Tensor:
    """The 'true' motor forces (N) of the synthetic cycles: a fixed map of the motion."""
    x = torch.cat([batch.q, batch.qd, batch.qdd, batch.depth[..., None]], -1).double()
    return x @ _W * 1e5 + 3e5


class _Exact(nn.Module):
    """Predicts the delivered forces exactly; its sensors lag them by τ (a real DriveEffects)."""

    kind = "lstm"
    requires_training = True

    def __init__(self, tau: float) -> None:
        super().__init__()
        self.drives = DriveEffects(friction=False, lag=True, smoothing_speed=0.02)
        self.drives.set_parameters(torch.ones(2), lag=torch.tensor([tau, tau]))
        self.drives.double()

    def forward(self, batch: SequenceBatch, material: Any = None) -> LoadPrediction:
        f = _delivered(batch)
        return LoadPrediction(hoist_force=f[..., 0], crowd_force=f[..., 1])


def _lagged_dataset(n_cycles: int = 6, steps: int = 40, noise: float = 0.0) -> Dataset:
    """Cycles whose measured forces are the first-order lag (τ = _TAU) of `_delivered`."""
    rng = np.random.default_rng(0)
    names = ("psi", "r", "psi_dot", "r_dot", "psi_ddot", "r_ddot", "depth")
    cols: dict[str, list[Any]] = {c: [] for c in ("cycle_id", "t", *names, "hoist_force",
                                                    "crowd_force")}  # fmt: skip
    for c in range(n_cycles):
        t = np.arange(steps) * 0.1
        x = np.stack([np.sin(0.3 * t + k + c) for k in range(7)], -1)
        x[:, 6] = np.abs(x[:, 6])
        f = torch.from_numpy(x) @ _W * 1e5 + 3e5
        sensed = first_order_lag(f.unsqueeze(0), _TAU, 0.1)[0].numpy()
        sensed = sensed * (1 + noise * rng.uniform(-1, 1, size=sensed.shape))
        cols["cycle_id"] += [c] * steps
        cols["t"] += list(t)
        for j, name in enumerate(names):
            cols[name] += list(x[:, j])
        cols["hoist_force"] += list(sensed[:, 0])
        cols["crowd_force"] += list(sensed[:, 1])
    ids = [str(c) for c in range(n_cycles)]
    meta = DatasetMeta(shovel=load_shovel("wk55"), material=load_material("ore"), dt=0.1,
                       split=Split(train=tuple(ids), test=()))  # fmt: skip
    return Dataset.from_frame({k: np.asarray(v) for k, v in cols.items()}, meta)


def test_sensed_score_compares_the_models_lagged_forces_with_the_measured_ones() -> None:
    batch = _lagged_dataset().to_batch(dtype=torch.float64)
    sigma = force_sigma(batch)
    model = _Exact(_TAU)
    sensed = validation_figures(model, batch, sigma, sensed=True)
    motor = validation_figures(model, batch, sigma)
    # the exact model's sensors read what was measured; its un-lagged prediction does not
    assert sensed["score"] < 1e-9
    assert motor["score"] > 0.05
    assert sensed["hoist_r2"] == pytest.approx(1.0, abs=1e-12)
    # a model that learned no lag (τ → 0) scores better on "motor" than the exact one:
    # the bias "sensed" removes
    lagless = validation_figures(_Exact(1e-4), batch, sigma)
    assert lagless["score"] > sensed["score"]
    assert validation_figures(_Exact(1e-4), batch, sigma, sensed=True)["score"] > 0.05
    # a model without a learned lag: "sensed" is "motor"
    model.drives = None  # type: ignore[assignment]
    assert validation_figures(model, batch, sigma, sensed=True) == motor


def test_moving_average_by_hand_and_within_each_cycle() -> None:
    x = torch.tensor([[1.0, 2.0, 3.0, 4.0, 5.0]], dtype=torch.float64).unsqueeze(-1)
    full = torch.ones(1, 5, dtype=torch.bool)
    assert moving_average(x, full, 3)[0, :, 0].tolist() == [1.5, 2.0, 3.0, 4.0, 4.5]
    assert moving_average(x, full, 1)[0, :, 0].tolist() == [1.0, 2.0, 3.0, 4.0, 5.0]
    # the padded tail neither enters the real samples' means nor keeps a value
    padded = torch.tensor([[True, True, True, False, False]])
    x_pad = x.clone()
    x_pad[0, 3:] = float("nan")
    assert moving_average(x_pad, padded, 3)[0, :, 0].tolist() == [1.5, 2.0, 2.5, 0.0, 0.0]
    with pytest.raises(ValueError, match="odd"):
        moving_average(x, full, 4)
    assert smoothing_window(2.0, torch.tensor([0.1, 0.1])) == 21
    assert smoothing_window(0.0, torch.tensor([0.1])) == 1


def test_smoothed_score_averages_white_noise_out_and_keeps_a_smooth_error() -> None:
    noisy = _lagged_dataset(n_cycles=20, steps=200, noise=0.10).to_batch(dtype=torch.float64)
    sigma = force_sigma(noisy)
    exact, off = _Exact(_TAU), _Exact(0.3)  # off: a smooth error (the lag 0.2 s short)
    plain = [validation_figures(m, noisy, sigma, sensed=True)["score"] for m in (exact, off)]
    smooth = [validation_figures(m, noisy, sigma, sensed=True, smoothing=2.0)["score"]
              for m in (exact, off)]  # fmt: skip
    # the noise is most of the plain score; the 21-sample average leaves ~1/√21 of it
    assert smooth[0] < plain[0] / 3.5
    # the smooth error keeps most of its size: the plain score barely tells the two models
    # apart (noise-dominated), the smoothed one by a factor of two
    assert plain[1] / plain[0] < 1.15
    assert smooth[1] / smooth[0] > 2.0
    assert smooth[1] - smooth[0] > 2 * (plain[1] - plain[0])


def test_min_epochs_is_a_floor_on_early_stopping() -> None:
    scores = [1.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 0.5, 2.0]
    assert _scripted(scores, EarlyStopping(3, 0.0)).epoch == 4
    # patience runs out at epoch 4; with the floor at 8 the run stops at 8, at 9 it goes on
    # and finds epoch 9's best
    assert _scripted(scores, EarlyStopping(3, 0.0, min_epochs=8)).epoch == 8
    state = _scripted(scores, EarlyStopping(3, 0.0, min_epochs=9))
    assert state.best_epoch == 9 and not state.stopped_early and state.epoch == 10
    assert _scripted([1.0, 2.0, 2.0, 2.0, 2.0], EarlyStopping(3, 0.0, min_epochs=5)).epoch == 5


def test_selection_options_are_checked_and_recorded_only_when_used() -> None:
    base = TrainConfig()
    for name in ("selection", "selection_smoothing", "min_epochs", "identification"):
        assert name not in base.to_dict()  # the manifests and resume states as before
    cfg = TrainConfig(selection="sensed", selection_smoothing=2.0, min_epochs=30)
    assert {k: cfg.to_dict()[k] for k in ("selection", "selection_smoothing", "min_epochs")} == {
        "selection": "sensed", "selection_smoothing": 2.0, "min_epochs": 30}  # fmt: skip
    for bad in ({"selection": "noisy"}, {"selection_smoothing": -1.0}, {"min_epochs": -1}):
        with pytest.raises(ValueError, match=rf"TrainConfig\.{next(iter(bad))}"):
            TrainConfig(**bad)  # type: ignore[arg-type]


def test_identification_settings_need_identify_and_are_recorded() -> None:
    settings = IdentificationConfig(drive_friction=True, sensor_lag=0.2)
    with pytest.raises(ValueError, match=r"TrainConfig\.identification"):
        TrainConfig(identification=settings)
    with pytest.raises(ValueError, match=r"TrainConfig\.identification"):
        TrainConfig(identify=True, identification={"drive_friction": True})  # type: ignore[arg-type]
    record = TrainConfig(identify=True, identification=settings).to_dict()["identification"]
    assert record["drive_friction"] is True and record["sensor_lag"] == 0.2
    assert record["friction_speeds"] == list(settings.friction_speeds)  # JSON: a list


def test_fit_identifies_with_the_given_friction_and_lag_settings(tmp_path: Path) -> None:
    # the field scenario's drive friction and 0.2 s lag, clean: TrainConfig(identify=True)
    # with the friction + lag settings identifies what `identify_shovel` does with them,
    # records the fitted friction, and trains on that shovel
    from hpinn.checkpoint import read_manifest
    from hpinn.physics.identify import identify_shovel
    from hpinn.simulate import SimulationConfig, simulate
    from hpinn.simulate.field import FieldEffects
    from hpinn.train import split_cycles
    from hpinn.train.loop import IdentificationWarning

    shovel = load_shovel("wk55")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        data = simulate(SimulationConfig(shovel=shovel, material=load_material("ore"),
                                         n_cycles=30, noise=0.0, seed=0,
                                         field=FieldEffects())).dataset  # fmt: skip
    settings = IdentificationConfig(drive_friction=True, sensor_lag=0.2)
    cfg = TrainConfig(model_kind="analytical", identify=True, identification=settings)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IdentificationWarning)
        result = fit(cfg, data, tmp_path)
    training = read_manifest(result.checkpoint_path).training
    record = training["identification"]
    assert training["hyperparameters"]["identification"]["sensor_lag"] == 0.2
    assert "drive_friction" in record  # the friction the regression fitted
    train_ids = split_cycles(data, cfg)[0]
    direct = identify_shovel(data.to_batch(train_ids, dtype=torch.float64), shovel, settings)
    assert record["identified_shovel"] == direct.shovel.to_dict()
    assert read_manifest(result.checkpoint_path).shovel == direct.shovel.to_dict()
    # consistent with friction and lag modelled (the rigid body alone is not: test_identify)
    assert not any(p.startswith("physically inconsistent") for p in record["problems"])
    assert abs(direct.shovel.dipper_mass / shovel.dipper_mass - 1) < 0.02


class _Terms:
    def __init__(self, total: Tensor) -> None:
        self.total = total

    def as_dict(self) -> dict[str, float]:
        return {"total": float(self.total.detach())}


class _LagOnly(_Exact):
    """`_Exact` whose only parameter is its learned lag, trained on the lagged measurements."""

    def loss(self, batch: SequenceBatch) -> _Terms:
        assert batch.motor_forces is not None
        f = _delivered(batch)
        sensed = self.drives.lagged(f, batch.dt.double(), batch.mask)
        err = (sensed - batch.motor_forces.double()) / 1e5
        return _Terms(err[batch.mask].square().mean())


class _LagFactory:
    def normalisation(self, batch: SequenceBatch, shovel: Any, material: Any) -> dict[str, Any]:
        return {}

    def build(self, kind: str, config: dict[str, Any], shovel: Any, material: Any,
              normalisation: dict[str, Any]) -> nn.Module:  # fmt: skip
        return _LagOnly(_TAU)  # starts at the true lag

    def architecture(self, model: nn.Module) -> dict[str, Any]:
        return {}


def test_fit_selects_on_the_sensed_score_when_asked(tmp_path: Path) -> None:
    data = _lagged_dataset(n_cycles=10)
    runs = {}
    for selection in ("motor", "sensed"):
        cfg = TrainConfig(model_kind="lstm", epochs=2, batch_size=4, learning_rate=1e-4,
                          patience=5, selection=selection, test_split="none")  # fmt: skip
        runs[selection] = fit(cfg, data, tmp_path / selection, factory=_LagFactory())
    score = {k: r.history[-1]["validation"]["score"] for k, r in runs.items()}
    # the same weights (τ at the truth, moved by a few small steps): the sensed score sees the
    # near-exact fit, the motor one the lag between the delivered prediction and the data
    assert score["sensed"] < 1e-3 < 0.05 < score["motor"]

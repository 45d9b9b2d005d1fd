"""Weight averaging (`TrainConfig.weight_average_epochs`): the EMA, the checkpoint, resume."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from torch import nn

from hpinn.checkpoint import read_manifest
from hpinn.train import TrainConfig, fit
from hpinn.train._averaging import WeightAverage
from tests.train.test_loop import CFG, _dataset, _Factory

AVG = replace(CFG, weight_average_epochs=2.0)


def test_average_is_a_running_mean_then_an_ema() -> None:
    model = nn.Linear(1, 1, bias=False)
    avg = WeightAverage(model, epochs=1.0, steps_per_epoch=4)  # β = exp(−1/4)
    beta = math.exp(-0.25)
    values = [1.0, 2.0, 3.0, 10.0, -4.0]
    expected = 0.0
    for n, v in enumerate(values, start=1):
        with torch.no_grad():
            model.weight.fill_(v)
        avg.update(model)
        b = min(beta, (n - 1) / n)
        expected = b * expected + (1 - b) * v
        assert float(avg.averaged["weight"]) == pytest.approx(expected, rel=1e-6)
        if n == 2:  # the first updates are the plain mean: the initial weight is forgotten
            assert float(avg.averaged["weight"]) == pytest.approx(1.5)
    with avg.applied(model):
        assert float(model.weight.detach()) == pytest.approx(expected, rel=1e-6)
    assert float(model.weight.detach()) == -4.0  # the trained weights are back after the block


def test_checkpoint_holds_the_averaged_weights(tmp_path: Path) -> None:
    data = _dataset()
    plain = fit(CFG, data, tmp_path / "plain", factory=_Factory())
    averaged = fit(AVG, data, tmp_path / "avg", factory=_Factory())
    # the same optimiser trajectory (averaging does not touch the trained weights) ...
    raw_plain = load_file(str(tmp_path / "plain" / "state" / "model.safetensors"))
    raw_avg = load_file(str(tmp_path / "avg" / "state" / "model.safetensors"))
    assert torch.equal(raw_plain["lin.weight"], raw_avg["lin.weight"])
    # ... but validation and the checkpoint use the average, which differs from the last step
    ema = load_file(str(tmp_path / "avg" / "state" / "averaged.safetensors"))
    assert not torch.allclose(ema["averaged.lin.weight"], raw_avg["lin.weight"])
    vp = [h["validation"]["score"] for h in plain.history]
    va = [h["validation"]["score"] for h in averaged.history]
    assert vp != va
    ma, mp = read_manifest(averaged.checkpoint_path), read_manifest(plain.checkpoint_path)
    assert ma.weights_sha256 != mp.weights_sha256
    assert ma.training["hyperparameters"]["weight_average_epochs"] == 2.0
    assert "weight_average_epochs" not in mp.training["hyperparameters"]  # off: as before
    assert not (tmp_path / "plain" / "state" / "averaged.safetensors").exists()


def test_cancel_then_resume_equals_uninterrupted_with_averaging(tmp_path: Path) -> None:
    data = _dataset()
    full = fit(AVG, data, tmp_path / "full", factory=_Factory())
    calls = 0

    def stop() -> bool:
        nonlocal calls
        calls += 1
        return calls > 4 * 5 + 2  # 4 mini-batches per epoch: cancel inside epoch 6

    part = fit(AVG, data, tmp_path / "run", should_stop=stop, factory=_Factory())
    assert part.cancelled and part.epochs_run == 5
    resumed = fit(AVG, data, tmp_path / "run", resume=True, factory=_Factory())
    assert resumed.epochs_run == 12
    assert [h["validation"]["score"] for h in resumed.history] == [
        h["validation"]["score"] for h in full.history
    ]
    a = read_manifest(full.checkpoint_path).weights_sha256
    b = read_manifest(resumed.checkpoint_path).weights_sha256
    assert a == b


def test_config_rejects_a_negative_time_constant() -> None:
    with pytest.raises(ValueError, match="weight_average_epochs"):
        TrainConfig(weight_average_epochs=-1.0)
    with pytest.raises(ValueError, match="weight_average_epochs"):
        TrainConfig(weight_average_epochs=math.inf)

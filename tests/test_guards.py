"""Guards: configuration comparison and the physics-consistency check, and the Predictor's use."""

from __future__ import annotations

import warnings
from dataclasses import replace
from datetime import UTC, datetime
from typing import Any, ClassVar

import numpy as np
import pytest
import torch
from torch import nn

from hpinn.checkpoint import FORMAT_VERSION, Manifest
from hpinn.guards import (
    ConfigurationMismatchWarning,
    PhysicsConsistencyWarning,
    configuration_differences,
    consistency_check,
)
from hpinn.inference import Predictor, WindowInput
from hpinn.physics.config import load_material, load_shovel
from hpinn.types import LoadPrediction, SequenceBatch


def test_configuration_differences_name_each_number() -> None:
    wk55, ore = load_shovel("wk55"), load_material("ore")
    assert configuration_differences(wk55, ore, wk55, ore) == []
    heavier = replace(wk55, handle_mass=wk55.handle_mass * 1.1, name="other")
    other = replace(ore, cohesion=4000.0)
    msgs = configuration_differences(wk55, ore, heavier, other)
    assert len(msgs) == 2
    assert "handle_mass" in msgs[0] and "+10.0 %" in msgs[0] and "'other'" in msgs[0]
    assert "dipper_mass" not in msgs[0]
    assert "cohesion 4000.0" in msgs[1]
    # a renamed copy with the same numbers is the same machine; a partial dict compares its keys
    assert configuration_differences(wk55, None, replace(wk55, name="x"), None) == []
    assert configuration_differences(wk55.to_dict(), None, {"sheave_x": 10.0}, None)
    assert configuration_differences(wk55, ore, None, None) == []


def test_consistency_check_compares_with_validation_rmse() -> None:
    rng = np.random.default_rng(0)
    t = 200
    measured = rng.normal(size=(t, 2)) * 1e5 + 1e6
    depth = np.where(np.arange(t) < 100, 0.0, 1.0)
    validation = {"hoist_rmse": 1e4, "crowd_rmse": 1e4}
    good = measured + rng.normal(size=(t, 2)) * 1e4
    assert consistency_check(good, measured, depth, validation) == []
    bad = good.copy()
    bad[:100, 0] += 1e5  # hoist wrong out of the pile only
    msgs = consistency_check(bad, measured, depth, validation)
    assert any("hoist force out of the pile" in m and "rigid-body" in m for m in msgs)
    assert not any(m.startswith("crowd") for m in msgs)
    assert consistency_check(bad, measured, depth, None) == []
    assert consistency_check(bad, measured, depth, {"hoist_rmse": None}) == []


class _Echo(nn.Module):
    """hoist = 1e6 + 1e5 ψ, crowd = 1e5 r."""

    kind: ClassVar[str] = "lstm"

    def __init__(self) -> None:
        super().__init__()
        self.gain = nn.Parameter(torch.tensor(1.0))

    def forward(self, batch: SequenceBatch, material: Any = None) -> LoadPrediction:
        return LoadPrediction(hoist_force=1e6 + 1e5 * self.gain * batch.q[..., 0],
                              crowd_force=1e5 * batch.q[..., 1])  # fmt: skip


def _predictor() -> Predictor:
    manifest = Manifest(
        kind="lstm", name="t", version="1", format_version=FORMAT_VERSION, architecture={},
        normalisation={}, shovel=load_shovel("wk55").to_dict(),
        material=load_material("ore").to_dict(), data_fingerprint="",
        metrics={"validation": {"hoist_rmse": 1e3, "crowd_rmse": 1e3}},
        weights_sha256="0" * 64, created_at=datetime.now(UTC), hpinn_version="0", training={},
    )  # fmt: skip
    return Predictor(_Echo(), manifest)


def test_predictor_warns_on_another_shovel_and_inconsistent_windows() -> None:
    p = _predictor()
    n = 50
    w = WindowInput(psi=np.linspace(0, 1, n), r=np.linspace(9, 10, n), depth=np.zeros(n), dt=0.1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        preds = p.predict([w], shovel=load_shovel("wk55"))  # same shovel: silent
    other = replace(load_shovel("wk55"), dipper_mass=1.1 * load_shovel("wk55").dipper_mass)
    with pytest.warns(ConfigurationMismatchWarning, match="dipper_mass"):
        p.predict([w], shovel=other)
    assert p.configuration_warnings(None, load_material("ore"), warn=False) == []
    right = (preds[0].hoist_force, preds[0].crowd_force)
    wrong = (preds[0].hoist_force * 1.5, preds[0].crowd_force)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert p.consistency_warnings([w], preds, [right]) == [[]]
        assert p.consistency_warnings([w], preds, [None]) == [[]]
    with pytest.warns(PhysicsConsistencyWarning, match="window 0: hoist force"):
        found = p.consistency_warnings([w], preds, [wrong])
    assert len(found[0]) == 2  # all samples, and the out-of-pile ones

"""Predictor: validation, padding/masking, one forward pass, derivatives completed."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any, ClassVar

import numpy as np
import pytest
import torch
from torch import nn

from hpinn.checkpoint import FORMAT_VERSION, Manifest
from hpinn.inference import InputError, Predictor, WindowInput
from hpinn.names import OUTPUT_NAMES
from hpinn.types import LoadPrediction, SequenceBatch


class _Causal(nn.Module):
    """hoist = running sum of ψ (causal), crowd = 2 r + ṙ + r̈; counts its calls."""

    kind: ClassVar[str] = "lstm"

    def __init__(self) -> None:
        super().__init__()
        self.gain = nn.Parameter(torch.tensor(1.0))
        self.calls = 0
        self.last_batch: SequenceBatch | None = None

    def forward(self, batch: SequenceBatch, material: Any = None) -> LoadPrediction:
        self.calls += 1
        self.last_batch = batch
        hoist = self.gain * torch.cumsum(batch.q[..., 0], dim=1)
        crowd = 2 * batch.q[..., 1] + batch.qd[..., 1] + batch.qdd[..., 1]
        if material is not None:
            crowd = crowd + float(material)
        return LoadPrediction(hoist_force=hoist, crowd_force=crowd)


class _RecordsMode(_Causal):
    """Records whether it ran under ``torch.inference_mode`` (no autograd graph at all)."""

    kind: ClassVar[str] = "hpinn"
    inference_mode: bool | None = None

    def forward(self, batch: SequenceBatch, material: Any = None) -> LoadPrediction:
        self.inference_mode = torch.is_inference_mode_enabled()
        return super().forward(batch, material)


def _manifest(kind: str) -> Manifest:
    return Manifest(
        kind=kind, name="t", version="1", format_version=FORMAT_VERSION, architecture={},
        normalisation={}, shovel={"handle_length": 2.0}, material={}, data_fingerprint="",
        metrics={}, weights_sha256="0" * 64, created_at=datetime.now(UTC), hpinn_version="0",
        training={},
    )  # fmt: skip


def _window(n: int, *, dt: float = 0.1, seed: int = 0, derivatives: bool = True) -> WindowInput:
    rng = np.random.default_rng(seed)
    extra: dict[str, Any] = {}
    if derivatives:
        extra = {k: rng.normal(size=n) for k in ("psi_dot", "r_dot", "psi_ddot", "r_ddot")}
    return WindowInput(
        psi=rng.normal(size=n), r=1 + rng.random(n), depth=rng.random(n), dt=dt, **extra
    )


def test_padded_batch_equals_one_window_at_a_time() -> None:
    model = _Causal()
    pred = Predictor(model, _manifest("lstm"))
    windows = [_window(5, seed=1), _window(12, seed=2), _window(3, seed=3)]
    together = pred.predict(windows)
    assert model.calls == 1  # one vectorised forward pass for all windows
    assert model.last_batch is not None
    assert model.last_batch.mask.sum(dim=1).tolist() == [5, 12, 3]
    for w, got in zip(windows, together, strict=True):
        alone = pred.predict([w])[0]
        assert got.steps == len(np.asarray(w.psi))
        np.testing.assert_allclose(got.hoist_force, alone.hoist_force, rtol=1e-6)
        np.testing.assert_allclose(got.crowd_force, alone.crowd_force, rtol=1e-6)
        expected = np.cumsum(np.asarray(w.psi))
        np.testing.assert_allclose(got.hoist_force, expected, rtol=1e-5, atol=1e-5)
        assert got.normal_resistance is None
    assert pred.predict([]) == []


def test_material_is_passed_to_the_model() -> None:
    pred = Predictor(_Causal(), _manifest("lstm"))
    w = _window(4)
    base = pred.predict([w])[0].crowd_force
    shifted = pred.predict([w], material=10.0)[0].crowd_force
    np.testing.assert_allclose(shifted - base, 10.0, rtol=1e-5)


@pytest.mark.parametrize("kind", ["hpinn", "lstm", "analytical", "delan"])
def test_every_kind_predicts_under_inference_mode(kind: str) -> None:
    model = _RecordsMode()
    out = Predictor(model, _manifest(kind)).predict([_window(6)])[0]
    assert model.inference_mode is True
    assert len(out.to_dict()["hoist_force"] or []) == 6


@pytest.mark.parametrize(
    ("change", "field", "index"),
    [
        ({"psi": [0.0, np.nan, 0.0, 0.0]}, "psi", 1),
        ({"r_dot": [0.0, 0.0, 0.0, np.inf]}, "r_dot", 3),
        ({"depth": [0.0, 0.0, -0.1, 0.0]}, "depth", 2),
        ({"r": [1.0, 1.0, 1.0]}, "r", None),
        ({"psi": [0.0, 0.1], "r": [1.0, 1.0], "depth": [0.0, 0.0]}, "psi", None),
        ({"dt": 0.0}, "dt", None),
        ({"dt": float("nan")}, "dt", None),
        ({"psi": [[0.0, 1.0, 2.0, 3.0]]}, "psi", None),
    ],
)
def test_bad_windows_name_field_and_index(
    change: dict[str, Any], field: str, index: int | None
) -> None:
    pred = Predictor(_Causal(), _manifest("lstm"))
    base: dict[str, Any] = {
        "psi": [0.0, 0.1, 0.2, 0.3],
        "r": [1.0, 1.1, 1.2, 1.3],
        "depth": [0.0, 0.1, 0.2, 0.0],
        "dt": 0.1,
        "psi_dot": [0.0] * 4,
        "r_dot": [0.0] * 4,
        "psi_ddot": [0.0] * 4,
        "r_ddot": [0.0] * 4,
    }
    if "psi" in change and len(change) == 3:  # the short-window case drops derivatives
        base = {"dt": 0.1}
    base.update(change)
    with pytest.raises(InputError) as info:
        pred.predict([_window(4), WindowInput(**base)])
    err = info.value
    assert (err.window, err.field, err.index) == (1, field, index)
    assert field in str(err) and "window 1" in str(err)


def test_missing_derivatives_are_central_differences() -> None:
    model = _Causal()
    pred = Predictor(model, _manifest("lstm"))
    dt = 0.05
    t = np.arange(40) * dt
    r = 1.0 + 0.5 * t**2  # ṙ = t, r̈ = 1 exactly; central differences are exact on quadratics
    w = WindowInput(psi=np.sin(t), r=r, depth=np.zeros_like(t), dt=dt)
    pred.predict([w, _window(7, dt=0.2, derivatives=False)])
    assert model.last_batch is not None
    qd = model.last_batch.qd[0, 1:-1, 1].double().numpy()
    qdd = model.last_batch.qdd[0, 2:-2, 1].double().numpy()
    np.testing.assert_allclose(qd, t[1:-1], atol=1e-4)
    np.testing.assert_allclose(qdd, 1.0, atol=1e-3)


def test_warmup_runs_the_model() -> None:
    model = _Causal()
    Predictor(model, _manifest("lstm")).warmup(steps=10)
    assert model.calls == 1
    assert model.last_batch is not None and model.last_batch.steps == 10


def test_complete_derivatives_fills_only_what_is_missing() -> None:
    import numpy as np

    from hpinn.inference import complete_derivatives

    t = np.arange(50) * 0.1
    given = {"psi": 0.3 + 0.1 * t**2, "r": 9.0 + 0.2 * t, "psi_dot": np.full(50, 7.0)}
    other = {"psi": 0.5 - 0.05 * t**2, "r": 10.0 - 0.1 * t}
    first, second = complete_derivatives([given, other], [0.1, 0.1])
    assert first["psi_dot"] is not None and np.array_equal(first["psi_dot"], given["psi_dot"])
    np.testing.assert_allclose(first["psi_ddot"], 0.2, atol=1e-9)  # exact on quadratics
    np.testing.assert_allclose(first["r_dot"], 0.2, atol=1e-9)
    np.testing.assert_allclose(second["psi_dot"], -0.1 * t, atol=1e-9)
    np.testing.assert_allclose(second["r_ddot"], 0.0, atol=1e-9)
    assert set(given) == {"psi", "r", "psi_dot"}  # the inputs are not modified


@pytest.mark.parametrize(
    ("value", "index"),
    [([1e308, 1e308, 1.0, 0.5], 0), ([0.1, 0.2, 10**400, 0.3], None)],
    ids=["finite-values-whose-sum-overflows", "int-beyond-float64"],
)
def test_values_that_overflow_are_an_input_error(value: list[float], index: int | None) -> None:
    pred = Predictor(_Causal(), _manifest("lstm"))
    bad = WindowInput(psi=value, r=[1.0, 1.1, 1.2, 1.3], depth=[0.0] * 4, dt=0.1)
    with pytest.raises(InputError) as info:
        pred.predict([bad])
    assert (info.value.window, info.value.field, info.value.index) == (0, "psi", index)
    assert "psi" in str(info.value)


def test_shipped_model_alone_equals_padded_batch_in_float64() -> None:
    """The no-padding paths (a window alone: no hold, no mask, dense smoothing) equal the
    masked paths (the same window padded in a batch) on random windows, float64."""
    import warnings

    from hpinn.checkpoint import default_checkpoint_path, load_checkpoint
    from hpinn.physics.config import load_material, load_shovel
    from hpinn.simulate.simulator import SimulationConfig, simulate

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        ds = simulate(
            SimulationConfig(shovel=load_shovel("wk55"), material=load_material("ore"),
                             n_cycles=4, seed=11, duration=11.9, noise=0.05)
        ).dataset  # fmt: skip
    rng = np.random.default_rng(5)
    windows = []
    for c, n in zip(ds.cycles(), (120, 97, 64, 120), strict=True):
        start = int(rng.integers(0, 120 - n + 1))
        cut = {k: np.asarray(c[k])[start : start + n] for k in ("psi", "r", "depth")}
        windows.append(WindowInput(dt=c.dt, **cut))
    loaded = load_checkpoint(default_checkpoint_path(), dtype=torch.float64)
    pred = Predictor(loaded.model, loaded.manifest)
    together = pred.predict(windows)
    for w, got in zip(windows, together, strict=True):
        alone = pred.predict([w])[0]
        for name in OUTPUT_NAMES:
            a, b = getattr(got, name), getattr(alone, name)
            scale = float(np.abs(b).max())
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-9 * scale, err_msg=name)

"""Metrics exactly as conventions §5: mean per-cycle R², pooled MAE/RMSE, masks respected."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from hpinn.evaluate.metrics import channel_metrics
from hpinn.evaluate.report import EvaluationReport, evaluate_prediction, write_report
from hpinn.types import LoadPrediction, SequenceBatch


def _reference(pred: np.ndarray, truth: np.ndarray, lengths: list[int]) -> tuple[float, ...]:
    """Independent loop implementation of Eqs. 18-20 over variable-length cycles."""
    r2s, abs_err, sq_err, n = [], 0.0, 0.0, 0
    for i, t_i in enumerate(lengths):
        p, y = pred[i, :t_i], truth[i, :t_i]
        r2s.append(1 - ((p - y) ** 2).sum() / ((y - y.mean()) ** 2).sum())
        abs_err += np.abs(p - y).sum()
        sq_err += ((p - y) ** 2).sum()
        n += t_i
    return float(np.mean(r2s)), abs_err / n, math.sqrt(sq_err / n)


@settings(max_examples=30, deadline=None)
@given(st.lists(st.integers(min_value=3, max_value=9), min_size=1, max_size=5), st.integers(0, 99))
def test_matches_independent_reference(lengths: list[int], seed: int) -> None:
    rng = np.random.default_rng(seed)
    b, t = len(lengths), max(lengths)
    truth = rng.normal(size=(b, t)) * rng.uniform(1, 1e5, size=(b, 1))
    pred = truth + rng.normal(size=(b, t)) * 1e3
    mask = np.arange(t)[None, :] < np.asarray(lengths)[:, None]
    pred_t = torch.from_numpy(np.where(mask, pred, 1e12))  # padding would dominate if counted
    got = channel_metrics(pred_t, torch.from_numpy(truth), torch.from_numpy(mask))
    r2, mae, rmse = _reference(pred, truth, lengths)
    assert got.r2 == pytest.approx(r2, rel=1e-10, abs=1e-12)
    assert got.mae == pytest.approx(mae, rel=1e-12)
    assert got.rmse == pytest.approx(rmse, rel=1e-12)
    assert got.samples == sum(lengths) and got.r2_cycles == b


def test_r2_is_mean_of_cycles_not_pooled() -> None:
    # cycle 0 varies a lot and is predicted well; cycle 1 barely varies and is predicted badly
    truth = torch.tensor([[0.0, 10.0, 20.0, 30.0], [5.0, 5.1, 5.0, 5.1]], dtype=torch.float64)
    pred = truth + torch.tensor([[0.1, -0.1, 0.1, -0.1], [0.1, -0.1, 0.1, -0.1]])
    m = channel_metrics(pred, truth)
    per_cycle = [1 - 0.04 / 500.0, 1 - 0.04 / 0.01]
    assert m.r2 == pytest.approx(np.mean(per_cycle))
    pooled = 1 - 0.08 / float(((truth - truth.mean()) ** 2).sum())
    assert m.r2 != pytest.approx(pooled)


def test_constant_cycles_are_left_out_of_r2_and_perfect_is_one() -> None:
    truth = torch.tensor([[0.0, 0.0, 0.0], [1.0, 2.0, 4.0]], dtype=torch.float64)
    m = channel_metrics(truth.clone(), truth)
    assert m.r2 == 1.0 and m.mae == 0.0 and m.rmse == 0.0 and m.r2_cycles == 1
    none = channel_metrics(torch.zeros(1, 3), torch.zeros(1, 3))
    assert none.r2 is None and none.r2_cycles == 0


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match=r"\(B, T\)"):
        channel_metrics(torch.zeros(2, 3), torch.zeros(2, 4))
    with pytest.raises(ValueError, match="no real"):
        channel_metrics(torch.zeros(1, 3), torch.zeros(1, 3), torch.zeros(1, 3, dtype=torch.bool))


def _batch() -> SequenceBatch:
    b, t = 2, 5
    g = torch.Generator().manual_seed(0)
    clean = torch.randn(b, t, 2, generator=g, dtype=torch.float64) * 1e5
    noisy = clean * (1 + 0.1 * (2 * torch.rand(b, t, 2, generator=g, dtype=torch.float64) - 1))
    mask = torch.ones(b, t, dtype=torch.bool)
    mask[1, 3:] = False
    z = torch.zeros(b, t, 2, dtype=torch.float64)
    return SequenceBatch(
        q=z, qd=z, qdd=z, depth=z[..., 0], dt=torch.full((b,), 0.1), mask=mask,
        motor_forces=noisy, clean_motor_forces=clean,
        normal_resistance=torch.randn(b, t, generator=g, dtype=torch.float64),
    )  # fmt: skip


def test_report_against_noisy_and_clean(tmp_path: Path) -> None:
    batch = _batch()
    assert batch.clean_motor_forces is not None
    pred = LoadPrediction(
        hoist_force=batch.clean_motor_forces[..., 0],
        crowd_force=batch.clean_motor_forces[..., 1],
        normal_resistance=batch.normal_resistance,
    )
    report = evaluate_prediction(pred, batch, info={"model": "oracle"})
    clean, noisy = report.get("hoist_force", "clean"), report.get("hoist_force", "noisy")
    assert clean is not None and noisy is not None
    assert clean.rmse == 0.0 and noisy.rmse > 0.0 and noisy.samples == 8
    fn = report.get("normal_resistance", "noisy")
    assert fn is not None and fn.r2 == 1.0
    assert report.get("tangential_resistance") is None  # no truth, no prediction: not reported
    json_path, md_path = write_report(report, tmp_path / "out" / "report.json", title="T")
    assert EvaluationReport.from_dict(json.loads(json_path.read_text())) == report
    md = md_path.read_text()
    assert "### Against the clean targets" in md and "| hoist force F_r | N | 1.0000 |" in md


def test_report_needs_some_truth() -> None:
    b = _batch()
    bare = SequenceBatch(q=b.q, qd=b.qd, qdd=b.qdd, depth=b.depth, dt=b.dt, mask=b.mask)
    pred = LoadPrediction(hoist_force=b.depth, crowd_force=b.depth)
    with pytest.raises(ValueError, match="hoist_force and crowd_force"):
        evaluate_prediction(pred, bare)


def test_noise_ceiling_is_one_without_noise_and_below_one_with_it() -> None:
    """The clean truth scores R² = 1 against itself and < 1 against noisy targets; field data
    (no clean columns) has no ceiling."""
    from hpinn.data import Dataset
    from hpinn.evaluate.metrics import noise_ceiling
    from hpinn.physics.config import load_material, load_shovel
    from hpinn.simulate import SimulationConfig, simulate

    def data(noise: float) -> Dataset:
        config = SimulationConfig(
            shovel=load_shovel("wk55"), material=load_material("ore"), n_cycles=5, noise=noise,
            seed=3, test_fraction=0.4,
        )  # fmt: skip
        return simulate(config).dataset

    clean, noisy = noise_ceiling(data(0.0)), noise_ceiling(data(0.2))
    assert set(clean) == set(noisy) == {"hoist_force", "crowd_force"}
    for ch in clean:
        assert clean[ch] == pytest.approx(1.0, abs=1e-9)
        value = noisy[ch]
        assert value is not None and 0.0 < value < 0.999
    field = data(0.2)
    table = field.to_table().drop_columns(["hoist_force_clean", "crowd_force_clean"])
    assert noise_ceiling(Dataset.from_frame(table, field.meta)) == {}

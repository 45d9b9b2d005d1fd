"""hpinn.uncertainty: conformal scaling, sensitivity, intervals, manifest round trip."""

from __future__ import annotations

import math
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from hpinn.checkpoint import (
    default_checkpoint_path,
    load_checkpoint,
    read_manifest,
    set_uncertainty,
)
from hpinn.inference import Predictor, WindowInput
from hpinn.physics.config import load_material, load_shovel
from hpinn.simulate.simulator import SimulationConfig, simulate
from hpinn.types import SequenceBatch
from hpinn.uncertainty import (
    DEFAULT_PERTURBATIONS,
    LATENTS,
    SHOVEL_PERTURBATIONS,
    Calibration,
    Perturbation,
    calibrate,
    calibration_of,
    concatenate_batches,
    conformal_quantile,
    coverage_report,
    dataset_intervals,
    sensitivity,
)


@pytest.fixture(scope="module")
def model() -> torch.nn.Module:
    return load_checkpoint(default_checkpoint_path()).model


@pytest.fixture(scope="module")
def batch() -> SequenceBatch:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # torch.func's first call (2.13)
        data = simulate(SimulationConfig(shovel=load_shovel("wk55"), material=load_material("ore"),
                                         n_cycles=6, noise=0.1, seed=21)).dataset  # fmt: skip
    return data.to_batch()


def test_conformal_quantile_covers_gaussian_errors_at_the_level() -> None:
    """Heteroscedastic Gaussian errors with known σ: the split-conformal q̂ of |e|/σ covers
    fresh samples at 90 % within binomial error (and q̂ ≈ the normal 95 % point, 1.645)."""
    rng = np.random.default_rng(0)
    n_cal, n_test = 2000, 20000
    sigma_cal, sigma_test = rng.uniform(0.1, 5.0, n_cal), rng.uniform(0.1, 5.0, n_test)
    q = conformal_quantile(np.abs(rng.standard_normal(n_cal) * sigma_cal) / sigma_cal, 0.9)
    errors = rng.standard_normal(n_test) * sigma_test
    coverage = float(np.mean(np.abs(errors) <= q * sigma_test))
    # binomial sd of the test share plus the calibration quantile's own spread (~1/sqrt(n_cal))
    tolerance = 4 * math.sqrt(0.09 / n_test) + 3 * math.sqrt(0.09 / n_cal)
    assert abs(coverage - 0.9) < tolerance, coverage
    assert abs(q - 1.645) < 0.1


def test_conformal_quantile_rank_and_small_n() -> None:
    scores = np.arange(1.0, 11.0)  # 1..10
    assert conformal_quantile(scores, 0.5) == 6.0  # ceil(11 * 0.5) = 6th smallest
    assert conformal_quantile(scores, 0.95) == math.inf  # ceil(11 * 0.95) = 11 > n


def test_shovel_perturbations_leave_the_hpinn_latents_unchanged(
    model: torch.nn.Module, batch: SequenceBatch
) -> None:
    """Documented in docs/model.md: masses and sheave enter only the motor-force conversion."""
    nominal = {k: getattr(model(batch), k).detach().double().numpy() for k in LATENTS}
    sigma = sensitivity(model, batch, nominal, SHOVEL_PERTURBATIONS)
    for name in LATENTS:  # float32 rounding only (grad mode vs inference mode)
        assert np.max(sigma[name]) < 1e-6 * np.max(np.abs(nominal[name])), name
    material = sensitivity(model, batch, nominal, DEFAULT_PERTURBATIONS)
    in_pile = (batch.depth > 0).numpy() & batch.mask.numpy()
    assert np.all(material["tangential_resistance"][in_pile] > 0)


def test_sensitivity_grows_with_the_perturbation_size(
    model: torch.nn.Module, batch: SequenceBatch
) -> None:
    nominal = {k: getattr(model(batch), k).detach().double().numpy() for k in LATENTS}
    in_pile = (batch.depth > 0).numpy() & batch.mask.numpy()
    widths = []
    for size in (0.1, 0.2, 0.4):
        ps = [Perturbation("c-", material={"cohesion": -size, "density": -size / 2}),
              Perturbation("c+", material={"cohesion": size, "density": size / 2})]  # fmt: skip
        widths.append(sensitivity(model, batch, nominal, ps))
    for name in ("tangential_resistance", "normal_resistance"):
        a, b, c = (w[name][in_pile] for w in widths)
        assert np.all(b > a) and np.all(c > b), name
    a, b, c = (float(w["loaded_mass"].mean()) for w in widths)
    assert 0 < a < b < c


def test_calibration_covers_its_data_and_intervals_contain_the_estimate(
    model: torch.nn.Module, batch: SequenceBatch
) -> None:
    cal = calibrate(model, batch)
    found = dataset_intervals(model, batch, cal)
    report = coverage_report(found, batch)
    for name in LATENTS:
        assert report[name]["coverage"] >= 0.9, (name, report[name])  # in-sample: ≥ level
        estimate = getattr(model(batch), name).detach().double().numpy()
        iv = found[name]
        m = batch.mask.numpy()
        assert np.all(iv.lower[m] <= estimate[m] + 1e-9) and np.all(estimate[m] <= iv.upper[m])
    out_of_pile = batch.mask.numpy() & (batch.depth.numpy() == 0)
    ft = found["tangential_resistance"]
    assert np.all(ft.upper[out_of_pile] == ft.lower[out_of_pile])  # zero there by definition
    # a higher level gives wider intervals
    wide = dataset_intervals(model, batch, cal, level=0.95)
    assert float(
        np.mean(wide["normal_resistance"].upper - wide["normal_resistance"].lower)
    ) > float(np.mean(found["normal_resistance"].upper - found["normal_resistance"].lower))


def test_grouped_calibration_covers_every_group(model: torch.nn.Module) -> None:
    """Two cases (the model's material and a softer one): per-group q̂ covers each."""
    from hpinn.study.robustness import TRUE_MATERIAL

    parts = []
    for i, material in enumerate((load_material("ore"), TRUE_MATERIAL)):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            parts.append(simulate(SimulationConfig(shovel=load_shovel("wk55"), material=material,
                                                   n_cycles=4, noise=0.1, seed=30 + i)
                                  ).dataset.to_batch())  # fmt: skip
    both = concatenate_batches(parts)
    groups = ["ore"] * 4 + ["true"] * 4
    pooled, grouped = calibrate(model, both), calibrate(model, both, groups=groups)
    for name in LATENTS:
        assert grouped.q(name) >= pooled.q(name) or grouped.floors[name] != pooled.floors[name]
    for part in parts:
        report = coverage_report(dataset_intervals(model, part, grouped), part)
        for name in LATENTS:
            assert report[name]["coverage"] >= 0.9, (name, report[name])


def test_manifest_round_trip_and_old_checkpoints(tmp_path: Path, batch: SequenceBatch) -> None:
    ckpt = tmp_path / "ck"
    shutil.copytree(default_checkpoint_path(), ckpt)
    old = read_manifest(ckpt)
    assert old.uncertainty is None and "uncertainty" not in old.model_dump(mode="json")
    assert "uncertainty" not in old.to_json()
    uncal = Predictor.from_checkpoint(ckpt)
    w = WindowInput(psi=np.linspace(0.3, 0.8, 40), r=np.linspace(9.0, 11.0, 40),
                    depth=np.sin(np.linspace(0, np.pi, 40)), dt=0.1)  # fmt: skip
    assert uncal.calibration is None
    assert uncal.predict([w], intervals=True)[0].intervals is None

    cal = calibrate(load_checkpoint(ckpt).model, batch)
    set_uncertainty(ckpt, cal.to_dict())
    back = calibration_of(read_manifest(ckpt))
    assert back == Calibration.from_dict(cal.to_dict())
    assert back is not None and back.q("loaded_mass") == cal.q("loaded_mass")
    assert read_manifest(ckpt).weights_sha256 == old.weights_sha256
    pred = Predictor.from_checkpoint(ckpt)  # weights verified: still loads
    [plain] = pred.predict([w])
    [with_iv] = pred.predict([w], intervals=True)
    assert plain.intervals is None and with_iv.intervals is not None
    np.testing.assert_array_equal(plain.normal_resistance, with_iv.normal_resistance)
    for name in LATENTS:
        iv = with_iv.intervals[name]
        assert iv.level == 0.9 and iv.lower.shape == (40,)
        assert np.all(iv.lower <= getattr(with_iv, name)) and np.all(
            getattr(with_iv, name) <= iv.upper
        )
    [again] = pred.predict_intervals([w], [plain])
    np.testing.assert_allclose(again.intervals["loaded_mass"].upper, iv.upper)
    set_uncertainty(ckpt, None)
    assert read_manifest(ckpt).to_json() == old.to_json()


def test_calibrate_refuses_data_without_latent_truth(
    model: torch.nn.Module, batch: SequenceBatch
) -> None:
    from dataclasses import replace

    with pytest.raises(ValueError, match="measured data cannot calibrate"):
        calibrate(model, replace(batch, normal_resistance=None))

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
from hpinn.types import LoadPrediction, SequenceBatch
from hpinn.uncertainty import (
    DEFAULT_PERTURBATIONS,
    LATENTS,
    SHOVEL_PERTURBATIONS,
    Calibration,
    Perturbation,
    batch_intervals,
    calibrate,
    calibration_of,
    case_split,
    case_statistic,
    concatenate_batches,
    conformal_quantile,
    coverage_report,
    dataset_intervals,
    residual_fit,
    residual_sensitivity,
    sensitivity,
    window_blocks,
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
        assert grouped.q(name) >= pooled.q(name) or grouped.scale(name) != pooled.scale(name)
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
    assert again.intervals is not None
    np.testing.assert_allclose(again.intervals["loaded_mass"].upper, iv.upper)
    set_uncertainty(ckpt, None)
    assert read_manifest(ckpt).to_json() == old.to_json()


def test_calibrate_refuses_data_without_latent_truth(
    model: torch.nn.Module, batch: SequenceBatch
) -> None:
    from dataclasses import replace

    with pytest.raises(ValueError, match="measured data cannot calibrate"):
        calibrate(model, replace(batch, normal_resistance=None))


# --- the residual sensitivity ρ and the normaliser u = f + a σ + b ρ --------------------------


def test_residual_sensitivity_recovers_a_known_shift_and_ignores_nuisance_directions() -> None:
    """Residual = 2 × direction 0 + 5 × direction 1 (a nuisance one: it moves no latent) +
    noise: ρ ≈ |2 ΔY_0| (ridge-shrunk a little), and a window without forces is NaN."""
    rng = np.random.default_rng(1)
    b, t = 3, 400
    x0 = rng.standard_normal((b, t, 2)) * 1e3
    x1 = rng.standard_normal((b, t, 2)) * 1e3
    dy0 = np.abs(rng.standard_normal((b, t))) * 50.0 + 10.0
    residual = 2.0 * x0 + 5.0 * x1 + rng.standard_normal((b, t, 2)) * 100.0
    residual[2] = np.nan  # the third window has no measured force
    mask = np.ones((b, t), dtype=bool)
    rho = residual_sensitivity(residual, [x0, x1], {"y": [dy0, np.zeros((b, t))]}, mask)["y"]
    np.testing.assert_allclose(rho[:2], 2.0 * dy0[:2], rtol=0.02)
    assert np.all(np.isnan(rho[2]))
    # pure noise: the shift stays far below the one a real misfit gives
    noise = rng.standard_normal((b, t, 2)) * 100.0
    quiet = residual_sensitivity(noise, [x0, x1], {"y": [dy0, np.zeros((b, t))]}, mask)["y"]
    assert float(np.max(quiet)) < 0.05 * float(np.min(rho[:2]))
    # a misfit along the nuisance direction alone moves no latent
    rigid = residual_sensitivity(7.0 * x1 + noise, [x0, x1], {"y": [dy0, np.zeros((b, t))]}, mask)[
        "y"
    ]
    assert float(np.max(rigid)) < 0.05 * float(np.min(rho[:2]))


class _ToyModel(torch.nn.Module):
    """A model whose F_t is a McKyes-like law of the material (exact when the material is
    right) and whose motor forces carry F_t: what the HPINN does, in closed form."""

    def __init__(self) -> None:
        super().__init__()
        self.shovel = load_shovel("wk55")
        self.material = load_material("ore")

    def forward(self, batch: SequenceBatch, material: object = None) -> LoadPrediction:
        mat = material if material is not None else self.material
        d = batch.depth.double()
        ft = mat.cohesion * 4.0 * d + mat.density * 9.81 * 1.5 * d**2  # type: ignore[attr-defined]
        fn = 0.4 * ft
        mt = mat.density * 2.0 * torch.cummax(d, dim=1).values  # type: ignore[attr-defined]
        hoist = 2e5 + 2.5 * ft + 9.81 * mt
        crowd = 5e4 + 1.2 * ft - 0.8 * fn
        return LoadPrediction(hoist_force=hoist, crowd_force=crowd, tangential_resistance=ft,
                              normal_resistance=fn, loaded_mass=mt)  # fmt: skip


def _toy_batch(
    model: _ToyModel, material: object, cycles: int, seed: int, noise: float = 0.02
) -> SequenceBatch:
    """Cycles whose TRUE material is ``material``: latents from the toy law with it (plus a
    0.2 % error, so that the right material is not exact), motor forces with ``noise``
    (relative, Gaussian; 2 % by default)."""
    rng = np.random.default_rng(seed)
    t = 120
    s = np.linspace(0.0, 1.0, t)
    depth = np.maximum(0.0, np.sin(np.pi * s)[None, :] * rng.uniform(1.0, 2.5, (cycles, 1)))
    zeros = torch.zeros(cycles, t, 2, dtype=torch.float64)
    base = SequenceBatch(q=zeros, qd=zeros, qdd=zeros, depth=torch.tensor(depth),
                         dt=torch.full((cycles,), 0.1, dtype=torch.float64),
                         mask=torch.ones(cycles, t, dtype=torch.bool))  # fmt: skip
    true = model(base, material)

    def truth(y: torch.Tensor) -> torch.Tensor:
        return y * (1.0 + 0.002 * torch.tensor(rng.standard_normal(tuple(y.shape))))

    forces = true.motor_forces * (1.0 + noise * torch.tensor(rng.standard_normal((cycles, t, 2))))
    from dataclasses import replace

    return replace(base, motor_forces=forces,
                   tangential_resistance=truth(true.tangential_resistance),
                   normal_resistance=truth(true.normal_resistance),
                   loaded_mass=truth(true.loaded_mass))  # fmt: skip


def test_residual_term_covers_a_wrong_material_and_narrows_the_right_one() -> None:
    """A quarter of the cycles come from another material (cohesion −40 %, density +10 %)
    that the model does not know. σ alone cannot tell the two apart: per group (the
    ``hpinn calibrate`` default) the right material's F_t is over-covered (1.000) with an
    interval as wide as the wrong one's; pooled, the wrong material is under-covered. With ρ
    every group is covered near the level on held-out cycles, the right-material F_t
    interval is a small fraction of the wrong one's, and pooled covers the wrong F_t too."""
    from dataclasses import replace

    from hpinn.uncertainty import MATERIAL_EACH

    model = _ToyModel()
    ore = model.material
    wrong = replace(ore, cohesion=ore.cohesion * 0.6, density=ore.density * 1.1)
    cal_batch = concatenate_batches(
        [_toy_batch(model, ore, 60, 1), _toy_batch(model, wrong, 20, 2)]
    )
    groups = ["right"] * 60 + ["wrong"] * 20
    right_test, wrong_test = _toy_batch(model, ore, 40, 3), _toy_batch(model, wrong, 40, 4)

    def report(cal: Calibration, data: SequenceBatch) -> dict[str, dict[str, float]]:
        return coverage_report(dataset_intervals(model, data, cal), data)

    each = MATERIAL_EACH
    grouped = calibrate(model, cal_batch, perturbations=each, groups=groups)
    grouped_sigma = calibrate(model, cal_batch, perturbations=each, groups=groups, residual=False)
    assert grouped.uses_residual and grouped.scale("tangential_resistance").residual > 0
    assert not grouped_sigma.uses_residual and grouped_sigma.unmeasured is None
    good, bad = report(grouped, right_test), report(grouped, wrong_test)
    good_sigma = report(grouped_sigma, right_test)
    for name in LATENTS:
        assert min(good[name]["coverage"], bad[name]["coverage"]) >= 0.85, name
    ft = "tangential_resistance"
    assert good[ft]["coverage"] < 0.97 and good_sigma[ft]["coverage"] == 1.0
    assert good[ft]["mean_width"] < 0.1 * bad[ft]["mean_width"]
    assert good[ft]["mean_width"] < 0.1 * good_sigma[ft]["mean_width"]

    pooled = calibrate(model, cal_batch, perturbations=each)
    pooled_sigma = calibrate(model, cal_batch, perturbations=each, residual=False)
    assert report(pooled_sigma, wrong_test)[ft]["coverage"] < 0.75
    assert report(pooled, wrong_test)[ft]["coverage"] >= 0.8
    # without the measured forces: the unmeasured calibration, i.e. the σ-only one
    bare = dataset_intervals(model, wrong_test, grouped, use_forces=False)
    same = dataset_intervals(model, wrong_test, grouped_sigma)
    for name in LATENTS:
        np.testing.assert_allclose(bare[name].upper, same[name].upper)


# --- the dataset calibration: the residual fitted over blocks of windows -------------------


def test_window_blocks_split_each_case_into_whole_blocks() -> None:
    """Blocks of n consecutive windows per case, the remainder joins the last block, a case
    shorter than n gets no block (−1), and blocks never mix cases."""
    np.testing.assert_array_equal(window_blocks(7, 3), [0, 0, 0, 1, 1, 1, 1])
    np.testing.assert_array_equal(window_blocks(2, 3), [-1, -1])
    cases = ["a"] * 4 + ["b"] * 2 + ["c"] * 6
    np.testing.assert_array_equal(
        window_blocks(12, 3, cases), [0, 0, 0, 0, -1, -1, 1, 1, 1, 2, 2, 2]
    )
    with pytest.raises(ValueError, match="labels for"):
        window_blocks(3, 2, ["a"])


def test_block_fit_finds_a_shift_one_window_cannot() -> None:
    """A shift common to 40 windows, buried in noise 30 times the force change of one unit
    of α: each window alone shrinks it toward the prior's 0, the block fit finds it within
    its posterior sd, and that sd shrinks as the information adds up. Without blocks,
    `residual_fit` is `residual_sensitivity`."""
    rng = np.random.default_rng(5)
    b, t = 40, 100
    x0 = rng.standard_normal((b, t, 2)) * 1e3
    x1 = rng.standard_normal((b, t, 2)) * 1e3
    dy0 = np.full((b, t), 100.0)
    noise = rng.standard_normal((b, t, 2)) * 3e4
    residual = 1.5 * x0 + 4.0 * x1 + noise
    mask = np.ones((b, t), dtype=bool)
    changes = {"y": [dy0, np.zeros((b, t))]}
    alone = residual_fit(residual, [x0, x1], changes, mask)
    blocked = residual_fit(residual, [x0, x1], changes, mask, blocks=np.zeros(b))
    np.testing.assert_allclose(
        np.abs(alone.shift["y"]), residual_sensitivity(residual, [x0, x1], changes, mask)["y"]
    )
    shift = blocked.shift["y"][0, 0]
    assert abs(shift - 150.0) < 3.0 * blocked.sd["y"][0, 0] < 100.0, (shift, blocked.sd["y"][0, 0])
    assert np.allclose(blocked.shift["y"], shift)  # one α per block
    assert float(np.median(np.abs(alone.shift["y"][:, 0]))) < 0.5 * 150.0
    ratio = float(np.median(alone.sd["y"][:, 0])) / float(blocked.sd["y"][0, 0])
    # sqrt((1 + 40 I) / (1 + I)) with I ≈ 0.22 the information of one window: ≈ 2.8 here
    assert 2.0 < ratio < math.sqrt(40.0), ratio
    halves = residual_fit(residual, [x0, x1], changes, mask, blocks=np.arange(b) // 20)
    assert np.all(np.isfinite(halves.shift["y"])) and halves.shift["y"][0, 0] != shift


def test_dataset_calibration_separates_a_wrong_material_one_window_cannot() -> None:
    """The toy at 30 % force noise, where one window cannot tell the materials apart: per
    window (grouped), the right material's F_t interval is nearly as wide as the wrong one's
    (and covers 1.000); pooled, the wrong material is under-covered. With the residual fitted
    over blocks of 10 windows (`Calibration.dataset`, what `dataset_intervals` uses), every
    group is covered, the right material's F_t interval shrinks to a fraction of the wrong
    one's, and pooled covers the wrong one. The record round-trips."""
    from dataclasses import replace

    from hpinn.uncertainty import MATERIAL_EACH

    model = _ToyModel()
    ore = model.material
    wrong = replace(ore, cohesion=ore.cohesion * 0.6, density=ore.density * 1.1)
    cal_batch = concatenate_batches(
        [_toy_batch(model, ore, 200, 1, 0.3), _toy_batch(model, wrong, 100, 2, 0.3)]
    )
    groups = ["right"] * 200 + ["wrong"] * 100
    right_test, wrong_test = (
        _toy_batch(model, ore, 200, 3, 0.3),
        _toy_batch(model, wrong, 200, 4, 0.3),
    )
    ft, fn = "tangential_resistance", "normal_resistance"

    def report(cal: Calibration, data: SequenceBatch) -> dict[str, dict[str, float]]:
        return coverage_report(dataset_intervals(model, data, cal), data)

    each = MATERIAL_EACH
    grouped = calibrate(model, cal_batch, perturbations=each, groups=groups, block_windows=10)
    assert grouped.dataset is not None and grouped.dataset.block_windows == 10
    assert Calibration.from_dict(grouped.to_dict()) == grouped
    window = replace(grouped, dataset=None)  # the per-window calibration alone
    good, bad = report(grouped, right_test), report(grouped, wrong_test)
    good_w, bad_w = report(window, right_test), report(window, wrong_test)
    for name in (ft, fn):
        assert min(good[name]["coverage"], bad[name]["coverage"]) >= 0.85, name
    assert (
        good_w[ft]["coverage"] == 1.0 and good_w[ft]["mean_width"] > 0.5 * bad_w[ft]["mean_width"]
    )
    assert good[ft]["mean_width"] < 0.25 * bad[ft]["mean_width"]
    pooled = calibrate(model, cal_batch, perturbations=each, cases=groups, block_windows=10)
    assert pooled.dataset is not None
    # a case with fewer cycles than one block: no dataset calibration (it would miss that case)
    short_case = concatenate_batches(
        [cal_batch.select(slice(0, 200)), wrong_test.select(slice(0, 5))]
    )
    labels = ["right"] * 200 + ["wrong"] * 5
    assert (
        calibrate(model, short_case, perturbations=each, groups=labels, block_windows=10).dataset
        is None
    )
    assert report(replace(pooled, dataset=None), wrong_test)[ft]["coverage"] < 0.8
    assert report(pooled, wrong_test)[ft]["coverage"] >= 0.85
    # a dataset shorter than one block gets the per-window intervals
    short = wrong_test.select(slice(0, 5))
    a, b = dataset_intervals(model, short, grouped), dataset_intervals(model, short, window)
    np.testing.assert_allclose(a[ft].upper, b[ft].upper)
    # a record of the first round (no "dataset" key) loads and gives the per-window intervals
    record = grouped.to_dict()
    del record["dataset"]
    old = Calibration.from_dict(record)
    assert old.dataset is None
    c, d = dataset_intervals(model, wrong_test, old), dataset_intervals(model, wrong_test, window)
    np.testing.assert_allclose(c[ft].upper, d[ft].upper)


def test_legacy_records_load_and_give_their_old_intervals(batch: SequenceBatch) -> None:
    """A record of the first method (u = f + σ) gives ŷ ± q̂ (σ + f) as before, with or without
    forces; an unknown method or a broken record fails naming `hpinn calibrate`."""
    record = {"method": "perturbation-conformal", "level": 0.9,
              "floors": {k: 10.0 for k in LATENTS},
              "quantiles": {k: {"0.9": 1.5, "0.5": 0.7} for k in LATENTS},
              "perturbations": [p.to_dict() for p in DEFAULT_PERTURBATIONS],
              "info": {}}  # fmt: skip
    cal = Calibration.from_dict(record)
    assert not cal.uses_residual and cal.for_unmeasured() is cal
    rng = np.random.default_rng(2)
    shape = tuple(batch.mask.shape)
    nominal = {k: rng.uniform(1e3, 2e3, shape) for k in LATENTS}
    sigma = {k: rng.uniform(0.0, 100.0, shape) for k in LATENTS}
    rho = {k: rng.uniform(0.0, 1e4, shape) for k in LATENTS}
    pile = batch.depth.numpy() > 0
    for r in (None, rho):
        found = batch_intervals(nominal, sigma, batch, cal, rho=r)
        for k in LATENTS:
            half = 1.5 * (sigma[k] + 10.0)
            if k != "loaded_mass":
                half = np.where(pile, half, 0.0)
            np.testing.assert_allclose(found[k].upper, nominal[k] + half)
    assert Calibration.from_dict(cal.to_dict()) == cal
    with pytest.raises(ValueError, match=r"unknown uncertainty method.*hpinn calibrate"):
        Calibration.from_dict({**record, "method": "bootstrap"})
    with pytest.raises(ValueError, match=r"malformed.*hpinn calibrate"):
        Calibration.from_dict({k: v for k, v in record.items() if k != "floors"})
    with pytest.raises(ValueError, match="needs its `unmeasured`"):
        Calibration(level=0.9, floors=cal.floors, quantiles=cal.quantiles,
                    residual_weights={"loaded_mass": 1.0})  # fmt: skip


def test_measured_forces_widen_the_predictor_intervals(tmp_path: Path) -> None:
    """Through `Predictor`: a calibration with a residual term gives the same intervals for
    forces the model explains exactly (ρ = 0) as the floor-and-σ part, and wider ones for
    forces it explains worse; no forces: the unmeasured calibration."""
    ckpt = tmp_path / "ck"
    shutil.copytree(default_checkpoint_path(), ckpt)
    q = {k: {"0.9": 2.0} for k in LATENTS}
    fallback = Calibration(level=0.9, floors={k: 1.0 for k in LATENTS},
                           quantiles={k: {"0.9": 3.0} for k in LATENTS})  # fmt: skip
    cal = Calibration(level=0.9, floors={k: 1.0 for k in LATENTS}, quantiles=q,
                      sigma_weights={k: 1.0 for k in LATENTS},
                      residual_weights={k: 1.0 for k in LATENTS}, unmeasured=fallback)  # fmt: skip
    set_uncertainty(ckpt, cal.to_dict())
    pred = Predictor.from_checkpoint(ckpt)
    assert pred.calibration == cal
    s = np.linspace(0.0, 1.0, 60)
    w = WindowInput(psi=0.3 + 0.5 * s, r=9.5 + 2.0 * s, depth=np.sin(np.pi * s) * 2.0, dt=0.1)
    [plain] = pred.predict([w])
    exact = (plain.hoist_force, plain.crowd_force)
    off = (plain.hoist_force * 1.3 + 2e5, plain.crowd_force * 0.7)
    [a, b, c] = pred.predict_intervals([w, w, w], [plain] * 3, measured=[exact, off, None])
    [d] = pred.predict_intervals([w], [plain])
    assert a.intervals and b.intervals and c.intervals and d.intervals
    sigma = sensitivity(pred.model, _one(w, pred), {k: getattr(plain, k)[None] for k in LATENTS})
    for k in LATENTS:
        width_a = a.intervals[k].upper - a.intervals[k].lower
        width_b = b.intervals[k].upper - b.intervals[k].lower
        in_pile = np.asarray(w.depth) > 0
        np.testing.assert_allclose(
            a.intervals[k].upper[in_pile],
            (getattr(plain, k) + 2.0 * (1.0 + sigma[k][0]))[in_pile],
            rtol=1e-6,
        )
        assert float(width_b.sum()) > 1.2 * float(width_a.sum()), k
        np.testing.assert_allclose(c.intervals[k].upper, d.intervals[k].upper, rtol=1e-6)
        np.testing.assert_allclose(
            d.intervals[k].upper[in_pile],
            (getattr(plain, k) + 3.0 * (1.0 + sigma[k][0]))[in_pile],
            rtol=1e-6,
        )


def _one(w: WindowInput, pred: Predictor) -> SequenceBatch:
    from hpinn.inference import _make_batch, _validate

    return _make_batch([_validate(w, 0)], pred._dtype)


# --- case types: the per-file calibration split by the case statistic Z ---------------------


def test_case_statistic_is_the_mean_over_each_cases_blocks() -> None:
    """Z² is the mean of the blocks' Z_b² (each block once, whatever its length), per case;
    a case without a block is NaN."""
    cases = ["a"] * 7 + ["b"] * 3 + ["c"] * 2
    blocks = window_blocks(12, 3, cases)  # a: blocks 0 (3) and 1 (4); b: 2; c: none
    z2 = np.array([4.0] * 3 + [16.0] * 4 + [9.0] * 3 + [np.nan] * 2)
    z = case_statistic(z2, blocks, cases)
    np.testing.assert_allclose(z[:7], math.sqrt(10.0))  # (4 + 16) / 2, not window-weighted
    np.testing.assert_allclose(z[7:10], 3.0)
    assert np.all(np.isnan(z[10:]))


def test_case_split_needs_a_gap() -> None:
    """The gate sits mid-way (geometric) in the largest ratio gap, only if ≥ the ratio and
    the biased side starts at `CASE_Z_MIN` or more."""
    z = [1.1, 1.3, 1.6, 1.9, 4.5, 5.6]
    assert case_split(z) == pytest.approx(math.sqrt(1.9 * 4.5))
    assert case_split([1.1, 1.3, 1.6, 1.9, 2.4]) is None  # noise alone: no type
    assert case_split([2.0]) is None and case_split([]) is None
    assert case_split([0.6, 1.3, 1.4, 2.3, 2.8]) == pytest.approx(math.sqrt(1.4 * 2.3))
    assert case_split([0.5, 1.2, 1.4]) is None  # a gap under CASE_Z_MIN is noise
    assert case_split(np.repeat(z, 50)) == case_split(z)  # one value per sample is fine


def _toy_files(
    model: _ToyModel, cycles: int, seed: int, noise: float
) -> tuple[list[SequenceBatch], list[str]]:
    """Three right-material files and two wrong-material ones (cohesion −40 %, density
    +10 %), ``cycles`` each."""
    from dataclasses import replace

    ore = model.material
    wrong = replace(ore, cohesion=ore.cohesion * 0.6, density=ore.density * 1.1)
    mats = [ore, ore, ore, wrong, wrong]
    names = ["right 1", "right 2", "right 3", "wrong 1", "wrong 2"]
    return [_toy_batch(model, m, cycles, seed + i, noise) for i, m in enumerate(mats)], names


def test_case_types_cover_right_and_wrong_material_files_near_the_level() -> None:
    """The toy at 30 % force noise, files of 40 cycles (4 blocks of 10): with one type (the
    second round), the right material's F_t is over-covered (> 0.95 in some file); with the
    case types every held-out file's F_t, F_n and m_t are covered at 0.85–0.95 and the
    right-material F_t interval is a small fraction of the one-type one. The record
    round-trips; without its gates (a record of the second round) it gives the one-type
    intervals."""
    from dataclasses import replace

    from hpinn.uncertainty import MATERIAL_EACH

    model = _ToyModel()
    cal_files, names = _toy_files(model, 40, 10, 0.3)
    cal_batch = concatenate_batches(cal_files)
    groups = [n for n, b in zip(names, cal_files, strict=True) for _ in range(b.batch_size)]
    kw = {"perturbations": MATERIAL_EACH, "groups": groups, "block_windows": 10,
          "dataset_perturbations": MATERIAL_EACH}  # fmt: skip
    typed = calibrate(model, cal_batch, **kw)
    one = calibrate(model, cal_batch, case_types=False, **kw)
    assert typed.dataset is not None and one.dataset is not None
    ft = "tangential_resistance"
    assert ft in typed.dataset.gates and not one.dataset.gates
    assert Calibration.from_dict(typed.to_dict()) == typed
    test_files, _ = _toy_files(model, 40, 50, 0.3)
    over = []
    for i, data in enumerate(test_files):
        new = coverage_report(dataset_intervals(model, data, typed), data)
        old = coverage_report(dataset_intervals(model, data, one), data)
        for name in LATENTS:
            assert 0.85 <= new[name]["coverage"] <= 0.95, (i, name, new[name])
        if i < 3:  # right material
            over.append(old[ft]["coverage"])
            assert new[ft]["mean_width"] < 0.2 * old[ft]["mean_width"], (new[ft], old[ft])
    assert max(over) > 0.95, over
    # the type each file was given (what `hpinn predict` reports; a biased one on stderr)
    from hpinn.uncertainty import dataset_report

    for i, data in enumerate(test_files):
        [kind] = dataset_report(model, data, typed).case_types[ft]
        assert (
            kind.kind == ("quiet" if i < 3 else "biased") and kind.gate == typed.dataset.gates[ft]
        )
    assert dataset_report(model, test_files[0], one).case_types == {}
    record = typed.to_dict()
    del record["dataset"]["gates"], record["dataset"]["biased"]
    legacy = Calibration.from_dict(record)
    assert legacy.dataset is not None and not legacy.dataset.gates
    data = test_files[0]
    a = dataset_intervals(model, data, legacy)[ft]
    b = dataset_intervals(model, data, replace(typed, dataset=replace(typed.dataset, gates={},
                                                                     biased=None)))[ft]  # fmt: skip
    np.testing.assert_allclose(a.upper, b.upper)
    # a gate without the biased scale is a malformed record
    record = typed.to_dict()
    del record["dataset"]["biased"]
    with pytest.raises(ValueError, match=r"malformed.*hpinn calibrate"):
        Calibration.from_dict(record)


def test_case_types_need_enough_blocks_per_case() -> None:
    """With fewer than `CASE_MIN_BLOCKS` blocks in some calibration case, one type."""
    from hpinn.uncertainty import CASE_MIN_BLOCKS, MATERIAL_EACH

    model = _ToyModel()
    files, names = _toy_files(model, 10 * (CASE_MIN_BLOCKS - 1), 10, 0.3)
    groups = [n for n, b in zip(names, files, strict=True) for _ in range(b.batch_size)]
    cal = calibrate(model, concatenate_batches(files), perturbations=MATERIAL_EACH,
                    groups=groups, block_windows=10,
                    dataset_perturbations=MATERIAL_EACH)  # fmt: skip
    assert cal.dataset is None or not cal.dataset.gates


def test_gated_latent_without_a_statistic_takes_the_biased_type(batch: SequenceBatch) -> None:
    """`batch_intervals` with a block residual but no case statistic: the wider, biased
    type (not the quiet one); with Z under the gate, the quiet one."""
    floors = {k: 10.0 for k in LATENTS}
    fallback = Calibration(level=0.9, floors=floors, quantiles={k: {"0.9": 1.0} for k in LATENTS})
    biased = Calibration(level=0.9, floors=floors, quantiles={k: {"0.9": 9.0} for k in LATENTS},
                         block_windows=2)  # fmt: skip
    dataset = Calibration(level=0.9, floors=floors, quantiles={k: {"0.9": 2.0} for k in LATENTS},
                          unmeasured=fallback, block_windows=2, gates={k: 3.0 for k in LATENTS},
                          biased=biased)  # fmt: skip
    cal = replace_dataset(fallback, dataset)
    shape = tuple(batch.mask.shape)
    nominal = {k: np.full(shape, 1e3) for k in LATENTS}
    sigma = {k: np.zeros(shape) for k in LATENTS}
    rb = {k: np.ones(shape) for k in LATENTS}
    m = "loaded_mass"
    unknown = batch_intervals(nominal, sigma, batch, cal, rho_block=rb)[m]
    quiet = batch_intervals(nominal, sigma, batch, cal, rho_block=rb,
                            case_z={k: np.full(shape[0], 2.0) for k in LATENTS})[m]  # fmt: skip
    wide = batch_intervals(nominal, sigma, batch, cal, rho_block=rb,
                           case_z={k: np.full(shape[0], 4.0) for k in LATENTS})[m]  # fmt: skip
    np.testing.assert_allclose(unknown.upper, 1e3 + 90.0)
    np.testing.assert_allclose(wide.upper, 1e3 + 90.0)
    np.testing.assert_allclose(quiet.upper, 1e3 + 20.0)
    with pytest.raises(ValueError, match="biased case type"):
        Calibration(level=0.9, floors=floors, quantiles=dataset.quantiles, block_windows=2,
                    gates={m: 1.0})  # fmt: skip


def replace_dataset(cal: Calibration, dataset: Calibration) -> Calibration:
    from dataclasses import replace

    return replace(cal, dataset=dataset)


def test_predictor_one_shovel_gives_the_per_file_intervals(tmp_path: Path) -> None:
    """`Predictor.predict(..., one_shovel=True)` with measured forces gives, per window,
    the intervals `dataset_intervals` gives on the same windows as a file; without it (the
    default), or with fewer windows than a block, the per-window ones."""
    from dataclasses import replace

    ckpt = tmp_path / "ck"
    shutil.copytree(default_checkpoint_path(), ckpt)
    floors = {k: 1.0 for k in LATENTS}
    fallback = Calibration(level=0.9, floors=floors, quantiles={k: {"0.9": 3.0} for k in LATENTS})
    biased = Calibration(level=0.9, floors=floors, quantiles={k: {"0.9": 5.0} for k in LATENTS},
                         block_windows=4)  # fmt: skip
    dataset = Calibration(level=0.9, floors=floors, quantiles={k: {"0.9": 0.5} for k in LATENTS},
                          unmeasured=fallback, block_windows=4, biased=biased,
                          gates={"tangential_resistance": 1e9},
                          residual_weights={"loaded_mass": 1.0})  # fmt: skip
    cal = replace(fallback, unmeasured=fallback, dataset=dataset)
    set_uncertainty(ckpt, cal.to_dict())
    assert Predictor.from_checkpoint(ckpt).calibration == cal
    pred = Predictor.from_checkpoint(ckpt)
    s = np.linspace(0.0, 1.0, 60)
    windows = [
        WindowInput(psi=0.3 + 0.5 * s, r=9.5 + (1.5 + 0.1 * i) * s,
                    depth=np.sin(np.pi * s) * (1.5 + 0.1 * i), dt=0.1)
        for i in range(6)
    ]  # fmt: skip
    plain = pred.predict(windows)
    measured = [(p.hoist_force * 1.05, p.crowd_force * 0.97) for p in plain]
    got = pred.predict(windows, intervals=True, measured=measured, one_shovel=True)
    default = pred.predict(windows, intervals=True, measured=measured)
    from hpinn.inference import _make_batch, _validate

    batch = _make_batch([_validate(w, i) for i, w in enumerate(windows)], pred._dtype)
    forces = np.stack([np.stack(m, axis=-1) for m in measured])
    ref = dataset_intervals(pred.model, replace(batch, motor_forces=torch.tensor(forces)), cal)
    for i, (g, d) in enumerate(zip(got, default, strict=True)):
        assert g.intervals and d.intervals
        for k in LATENTS:
            np.testing.assert_allclose(g.intervals[k].upper, ref[k].upper[i], rtol=1e-5)
        assert not np.allclose(g.intervals[k].upper, d.intervals[k].upper)
    short = pred.predict(windows[:3], intervals=True, measured=measured[:3], one_shovel=True)
    alone = pred.predict(windows[:3], intervals=True, measured=measured[:3])
    for a, b in zip(short, alone, strict=True):
        assert a.intervals and b.intervals
        for k in LATENTS:
            np.testing.assert_allclose(a.intervals[k].upper, b.intervals[k].upper, rtol=1e-6)

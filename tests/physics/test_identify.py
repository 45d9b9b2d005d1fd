"""Identification of the rigid-body parameters from the samples out of the pile (float64)."""

from __future__ import annotations

import math
import warnings
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from hpinn.checkpoint import load_checkpoint, read_manifest
from hpinn.cli import build_app
from hpinn.data import Dataset, write_dataset
from hpinn.physics.config import MaterialConfig, ShovelConfig, load_material, load_shovel
from hpinn.physics.dynamics import ShovelMasses, inverse_dynamics
from hpinn.physics.identify import (
    IdentificationConfig,
    IdentificationError,
    base_regressors,
    identify_shovel,
    lag_free_depth,
    out_of_pile_segments,
    rigid_body_regressors,
)
from hpinn.physics.sensor import first_order_lag
from hpinn.simulate import SimulationConfig, simulate
from hpinn.types import SequenceBatch

CLI = build_app()
SHOVEL = load_shovel("wk55")
MATERIAL = load_material("ore")


def _simulate(n_cycles: int, noise: float, seed: int = 0) -> Dataset:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # torch.func's first call
        return simulate(SimulationConfig(shovel=SHOVEL, material=MATERIAL, n_cycles=n_cycles,
                                         noise=noise, seed=seed)).dataset  # fmt: skip


def _wrong(shovel: ShovelConfig) -> ShovelConfig:
    """The robustness study's combined error: masses ×1.1, sheave x +0.3 m."""
    return replace(
        shovel,
        handle_mass=shovel.handle_mass * 1.1,
        dipper_mass=shovel.dipper_mass * 1.1,
        sheave_x=shovel.sheave_x + 0.3,
    )


@pytest.fixture(scope="module")
def clean() -> Dataset:
    return _simulate(40, 0.0)


@pytest.fixture(scope="module")
def noisy() -> Dataset:
    return _simulate(160, 0.05)


def _relative(result_value: float, truth: float) -> float:
    return abs(result_value - truth) / abs(truth)


def test_regressors_reproduce_the_inverse_dynamics() -> None:
    gen = torch.Generator().manual_seed(3)
    q = torch.stack([torch.rand(50, generator=gen, dtype=torch.float64) - 0.2,
                     8 + 3 * torch.rand(50, generator=gen, dtype=torch.float64)], -1)  # fmt: skip
    qd = torch.randn(50, 2, generator=gen, dtype=torch.float64) * 0.1
    qdd = torch.randn(50, 2, generator=gen, dtype=torch.float64) * 0.1
    s = SHOVEL
    expected = inverse_dynamics(q, qd, qdd, ShovelMasses.from_config(s))
    reg = rigid_body_regressors(q, qd, qdd, s.handle_length, s.dipper_length, s.gravity)
    torch.testing.assert_close(s.handle_mass * reg.handle + s.dipper_mass * reg.dipper, expected,
                               rtol=1e-12, atol=1e-6)  # fmt: skip
    m_b, m_d, L_b, L_d = s.handle_mass, s.dipper_mass, s.handle_length, s.dipper_length
    pi = torch.tensor([m_b + m_d, m_d * L_d - m_b * L_b, (m_b * L_b**2 + m_d * L_d**2) / 3],
                      dtype=torch.float64)  # fmt: skip
    torch.testing.assert_close(base_regressors(q, qd, qdd, s.gravity) @ pi, expected,
                               rtol=1e-12, atol=1e-6)  # fmt: skip


def test_segments_label_empty_then_loaded_runs() -> None:
    depth = torch.tensor([[0, 0, 1, 1, 0, 0, 0, 1, 0, 0], [0, 1, 0, 0, 0, 0, 1, 1, 0, 0]],
                         dtype=torch.float64)  # fmt: skip
    mask = torch.ones_like(depth, dtype=torch.bool)
    mask[1, -1] = False
    seg = out_of_pile_segments(depth, mask, min_samples=2)
    assert seg.label.tolist() == [[0, 0, -1, -1, 1, 1, 1, -1, 2, 2],
                                  [0, -1, 3, 3, 3, 3, -1, -1, -1, -1]]  # fmt: skip
    assert seg.loaded == 3


def test_clean_data_recovers_masses_and_sheave_exactly(clean: Dataset) -> None:
    batch = clean.to_batch(dtype=torch.float64)
    result = identify_shovel(batch, _wrong(SHOVEL), IdentificationConfig(motion_smoothing=0))
    assert result.well_posed, result.problems
    for name in ("handle_mass", "dipper_mass", "sheave_x", "sheave_y"):
        assert _relative(result.parameter(name).value, getattr(SHOVEL, name)) < 1e-6, name
    assert result.relative_residual < 1e-8
    # the loaded segments' masses are the true loads (constant out of the pile)
    assert result.loaded_masses.numel() > 0
    assert bool((result.loaded_masses > 0).all())


def test_noisy_data_identifies_the_study_perturbations(noisy: Dataset) -> None:
    batch = noisy.to_batch(dtype=torch.float64)
    for believed in (_wrong(SHOVEL), replace(SHOVEL, handle_mass=SHOVEL.handle_mass * 0.9,
                                             dipper_mass=SHOVEL.dipper_mass * 0.9,
                                             sheave_x=SHOVEL.sheave_x - 0.3)):  # fmt: skip
        result = identify_shovel(batch, believed)
        got = result.shovel
        # the 10 % mass and 0.3 m sheave errors shrink to a fraction of themselves
        assert _relative(got.dipper_mass, SHOVEL.dipper_mass) < 0.02
        assert _relative(got.handle_mass, SHOVEL.handle_mass) < 0.05
        assert _relative(got.empty_front_end_mass, SHOVEL.empty_front_end_mass) < 0.01
        assert abs(got.sheave_x - SHOVEL.sheave_x) < 0.15
        assert result.parameter("handle_mass").identified
        assert result.parameter("sheave_x").identified
        # what the data cannot separate from the masses is flagged and kept at the believed
        if not result.parameter("sheave_y").identified:
            assert got.sheave_y == believed.sheave_y and not result.well_posed


def test_too_little_motion_out_of_the_pile_is_flagged(clean: Dataset) -> None:
    batch = clean.to_batch(clean.cycle_ids[:1], dtype=torch.float64)
    depth = batch.depth.clone()
    depth[:, :4] = 0.0  # out of the pile only while starting from rest (d < 0.4 mm there)
    depth[:, 4:] = torch.clamp(depth[:, 4:], min=1.0)
    result = identify_shovel(replace(batch, depth=depth), _wrong(SHOVEL))
    # one pose, nearly at rest: 4 unknowns, 2 independent equations
    assert not result.well_posed
    assert result.condition_number > 1e4
    assert any("ill-conditioned" in p for p in result.problems)
    assert any("dipper_mass not identified" in p for p in result.problems)
    assert result.shovel.dipper_mass == _wrong(SHOVEL).dipper_mass


def test_no_sample_out_of_the_pile_is_an_error(clean: Dataset) -> None:
    batch = clean.to_batch(clean.cycle_ids[:2], dtype=torch.float64)
    with pytest.raises(IdentificationError, match="out of the pile"):
        identify_shovel(replace(batch, depth=batch.depth + 1.0), SHOVEL)


def _believed_file(data: Dataset, shovel: ShovelConfig, material: MaterialConfig) -> Dataset:
    return data.with_meta(replace(data.meta, shovel=shovel, material=material))


def test_cli_identify_prints_warns_and_writes_the_shovel(noisy: Dataset, tmp_path: Path) -> None:
    path = write_dataset(_believed_file(noisy, _wrong(SHOVEL), MATERIAL), tmp_path / "d.parquet")
    out = tmp_path / "identified.toml"
    r = CliRunner().invoke(CLI, ["identify", "--data", str(path), "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "handle_mass" in r.stdout and "warning: dipper_mass identified" in r.stderr
    got = load_shovel(out)
    assert _relative(got.dipper_mass, SHOVEL.dipper_mass) < 0.02
    assert abs(got.sheave_x - SHOVEL.sheave_x) < 0.15
    assert got.handle_length == SHOVEL.handle_length


def test_training_with_identify_records_both_and_inference_uses_identified(
    noisy: Dataset, tmp_path: Path
) -> None:
    from hpinn.train import IdentificationWarning, TrainConfig, fit

    believed = _wrong(SHOVEL)
    data = _believed_file(noisy, believed, MATERIAL)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IdentificationWarning)
        plain = fit(TrainConfig(model_kind="analytical"), data, tmp_path / "plain")
        ident = fit(TrainConfig(model_kind="analytical", identify=True), data, tmp_path / "id")
    manifest = read_manifest(ident.checkpoint_path)
    record = manifest.training["identification"]
    assert ShovelConfig.from_dict(record["believed_shovel"]) == believed
    assert manifest.shovel == record["identified_shovel"]
    assert _relative(manifest.shovel["dipper_mass"], SHOVEL.dipper_mass) < 0.04  # 115 cycles
    loaded = load_checkpoint(ident.checkpoint_path)
    assert loaded.model.shovel.dipper_mass == manifest.shovel["dipper_mass"]
    assert "identification" not in read_manifest(plain.checkpoint_path).training

    def r2(result: object, channel: str) -> float:
        return float(result.metrics["test"]["metrics"]["clean"][channel]["r2"])  # type: ignore[attr-defined]

    # the identified shovel explains the clean motor forces; the believed one does not
    assert r2(ident, "hoist_force") > 0.99 > r2(plain, "hoist_force")


def test_guard_accepts_the_believed_shovel_of_an_identified_checkpoint() -> None:
    from hpinn.guards import configuration_differences

    identified = replace(SHOVEL, handle_mass=SHOVEL.handle_mass * 0.98)
    believed = _wrong(SHOVEL)
    assert configuration_differences(identified, MATERIAL, believed, MATERIAL)
    assert not configuration_differences(identified, MATERIAL, believed, MATERIAL,
                                         believed_shovel=believed)  # fmt: skip
    # another shovel than the one the training file gave is still reported
    assert configuration_differences(identified, MATERIAL, SHOVEL, MATERIAL,
                                     believed_shovel=believed)  # fmt: skip


def test_cli_train_identify_reports_and_records(noisy: Dataset, tmp_path: Path) -> None:
    path = write_dataset(_believed_file(noisy, _wrong(SHOVEL), MATERIAL), tmp_path / "d.parquet")
    r = CliRunner().invoke(CLI, ["train", "--data", str(path), "--model", "analytical",
                                 "--identify", "--out", str(tmp_path / "run")])  # fmt: skip
    assert r.exit_code == 0, r.output
    assert "identified shovel (trained on it)" in r.stderr
    training = read_manifest(tmp_path / "run" / "checkpoint").training
    assert training["hyperparameters"]["identify"] is True
    assert (
        training["identification"]["believed_shovel"]["handle_mass"] == _wrong(SHOVEL).handle_mass
    )


def test_forces_the_rigid_body_cannot_explain_keep_the_believed_shovel() -> None:
    # the field scenario's drive friction acts out of the pile too; the rigid-body fit then
    # drifts (here the sheave far outside its search box): flagged, nothing of it is used
    from hpinn.simulate.field import FieldEffects

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        config = SimulationConfig(
            shovel=SHOVEL, material=MATERIAL, n_cycles=40, noise=0.0, seed=0, field=FieldEffects()
        )
        data = simulate(config).dataset
    result = identify_shovel(data.to_batch(data.cycle_ids, dtype=torch.float64), SHOVEL)
    assert not result.well_posed
    assert any(p.startswith("physically inconsistent") for p in result.problems), result.problems
    assert not any(p.identified for p in result.parameters)
    assert result.shovel == SHOVEL
    # the same motion without the friction is explained, and identified
    clean_effects = replace(FieldEffects(), friction_coulomb=0.0, friction_load=0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        config = SimulationConfig(
            shovel=SHOVEL, material=MATERIAL, n_cycles=40, noise=0.0, seed=0, field=clean_effects
        )
        data = simulate(config).dataset
    result = identify_shovel(data.to_batch(data.cycle_ids, dtype=torch.float64), SHOVEL)
    assert not any(p.startswith("physically inconsistent") for p in result.problems)
    assert result.parameter("dipper_mass").identified
    assert result.parameter("dipper_mass").value == pytest.approx(SHOVEL.dipper_mass, rel=0.02)


def test_drive_friction_and_lag_regressors_recover_the_shovel_under_field_friction() -> None:
    # the field scenario's drive friction tanh(v/v₀)(F₀ + μ|F|) (F₀ = 2 % of the rating,
    # μ = 0.06, v₀ = 0.05 m/s), motion and forces clean, from the robustness study's wrong
    # belief: the rigid body alone is inconsistent (test above); with the friction columns
    # the masses, the sheave and the friction itself come back, v_s picked from the grid
    from hpinn.simulate.field import FieldEffects

    def batch(effects: FieldEffects) -> SequenceBatch:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            data = simulate(SimulationConfig(shovel=SHOVEL, material=MATERIAL, n_cycles=40,
                                             noise=0.0, seed=0, field=effects)).dataset  # fmt: skip
        return data.to_batch(data.cycle_ids, dtype=torch.float64)

    no_lag = batch(replace(FieldEffects(), sensor_lag=0.0))
    result = identify_shovel(no_lag, _wrong(SHOVEL), IdentificationConfig(drive_friction=True))
    assert result.well_posed, result.problems
    assert _relative(result.parameter("handle_mass").value, SHOVEL.handle_mass) < 0.01
    assert _relative(result.parameter("dipper_mass").value, SHOVEL.dipper_mass) < 0.005
    assert abs(result.parameter("sheave_x").value - SHOVEL.sheave_x) < 0.05
    assert abs(result.parameter("sheave_y").value - SHOVEL.sheave_y) < 0.15
    f = result.friction
    assert f is not None and f.smoothing_speed == 0.05
    assert SHOVEL.hoist_force_max is not None and SHOVEL.crowd_force_max is not None
    assert f.coulomb[0] == pytest.approx(0.02 * SHOVEL.hoist_force_max, rel=0.1)
    assert f.coulomb[1] == pytest.approx(0.02 * SHOVEL.crowd_force_max, rel=0.1)
    assert f.load == pytest.approx((0.06, 0.06), abs=0.003)
    assert "drive_friction" in result.to_dict()
    assert "drive_friction" not in identify_shovel(no_lag, SHOVEL).to_dict()
    # with the field's 0.2 s sensor lag too, given: close, not exact (the in-pile forces the
    # lag carries out of the pile are left out only down to lag_contamination)
    lagged = batch(FieldEffects())
    config = IdentificationConfig(drive_friction=True, sensor_lag=0.2)
    result = identify_shovel(lagged, _wrong(SHOVEL), config)
    assert not any(p.startswith("physically inconsistent") for p in result.problems)
    assert _relative(result.parameter("handle_mass").value, SHOVEL.handle_mass) < 0.05
    assert _relative(result.parameter("dipper_mass").value, SHOVEL.dipper_mass) < 0.02
    assert abs(result.parameter("sheave_x").value - SHOVEL.sheave_x) < 0.1
    assert result.friction is not None
    assert result.friction.load == pytest.approx((0.06, 0.06), abs=0.01)
    # the same data without the lag modelled: the friction fit drifts far more
    unlagged = identify_shovel(lagged, _wrong(SHOVEL), IdentificationConfig(drive_friction=True))
    assert unlagged.friction is not None
    assert abs(unlagged.friction.load[0] - 0.06) > 0.02


def test_lag_free_depth_uses_the_exact_first_order_lag() -> None:
    # the in-pile indicator (1 for 10 samples, then 0) lagged by τ ẏ + y = x exactly
    # (hpinn.physics.sensor.first_order_lag, first-order hold): after the exit at sample k₀
    # y = c a^j, a = e^{−Δt/τ}, c = (τ/Δt)(1 − a); at τ = 0.2 s, Δt = 0.1 s it stays at or
    # above 0.005 for j = 0…10: 11 samples are still "in the pile" (the backward-Euler step
    # y_k = y_{k−1} + Δt/(τ + Δt)(x_k − y_{k−1}) would keep 13)
    depth = torch.zeros(1, 40, dtype=torch.float64)
    depth[0, :10] = 0.5
    dt = torch.tensor([0.1], dtype=torch.float64)
    out = lag_free_depth(depth, dt, IdentificationConfig(sensor_lag=0.2))
    contaminated = torch.isinf(out[0, 10:]).nonzero().flatten().tolist()
    a = math.exp(-0.5)
    c = 2.0 * (1.0 - a)
    expected = [j for j in range(30) if c * a**j >= 0.005]
    assert contaminated == expected == list(range(11))
    memory = first_order_lag((depth > 0).double(), 0.2, dt)
    assert memory[0, 10].item() == pytest.approx(c, rel=1e-12)
    assert torch.equal(out[0, :10], torch.full((10,), math.inf, dtype=torch.float64))
    assert torch.equal(out[0, 21:], depth[0, 21:])  # free of the pile: the depth as it was
    assert torch.equal(lag_free_depth(depth, dt, IdentificationConfig()), depth)  # τ = 0


def test_cli_identify_fits_the_drive_friction_and_refuses_a_negative_lag(tmp_path: Path) -> None:
    # the field scenario's friction without lag (the test above): the rigid body alone is
    # biased by the friction; --drive-friction identifies the masses and prints the friction
    from hpinn.simulate.field import FieldEffects

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        effects = replace(FieldEffects(), sensor_lag=0.0)
        config = SimulationConfig(shovel=SHOVEL, material=MATERIAL, n_cycles=40, noise=0.0,
                                  seed=0, field=effects)  # fmt: skip
        data = simulate(config).dataset
    path = write_dataset(_believed_file(data, _wrong(SHOVEL), MATERIAL), tmp_path / "f.parquet")
    out = tmp_path / "identified.toml"
    rigid = tmp_path / "rigid.toml"
    plain = CliRunner().invoke(CLI, ["identify", "--data", str(path), "--out", str(rigid)])
    assert plain.exit_code == 0, plain.output
    assert "friction:" not in plain.stdout
    assert _relative(load_shovel(rigid).dipper_mass, SHOVEL.dipper_mass) > 0.02
    r = CliRunner().invoke(CLI, ["identify", "--data", str(path), "--drive-friction",
                                 "--out", str(out)])  # fmt: skip
    assert r.exit_code == 0, r.output
    assert "hoist friction: F_c" in r.stdout and "crowd friction: F_c" in r.stdout
    got = load_shovel(out)
    assert _relative(got.dipper_mass, SHOVEL.dipper_mass) < 0.005
    bad = CliRunner().invoke(CLI, ["identify", "--data", str(path), "--sensor-lag", "-1"])
    assert bad.exit_code == 2 and "sensor_lag" in bad.output

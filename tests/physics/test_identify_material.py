"""Identification of the material (γ, c, φ) from the samples in the pile (float64)."""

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
from hpinn.physics.config import MaterialConfig, load_material, load_shovel
from hpinn.physics.identify import IdentificationError, identify_shovel
from hpinn.physics.identify_material import (
    MaterialIdentificationConfig,
    identify_material,
    material_design,
)
from hpinn.simulate import SimulationConfig, simulate
from hpinn.study.robustness import TRUE_MATERIAL

CLI = build_app()
SHOVEL = load_shovel("wk55")
ORE = load_material("ore")  # what the file believes; the data is simulated with TRUE_MATERIAL


def _simulate(n_cycles: int, noise: float, material: MaterialConfig = TRUE_MATERIAL) -> Dataset:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # torch.func's first call
        return simulate(SimulationConfig(shovel=SHOVEL, material=material, n_cycles=n_cycles,
                                         noise=noise, seed=0)).dataset  # fmt: skip


def _believing(data: Dataset, material: MaterialConfig) -> Dataset:
    return data.with_meta(replace(data.meta, material=material))


@pytest.fixture(scope="module")
def clean() -> Dataset:
    return _simulate(20, 0.0)


@pytest.fixture(scope="module")
def noisy() -> Dataset:
    return _simulate(200, 0.05)


def _rel(value: float, truth: float) -> float:
    return abs(value - truth) / abs(truth)


def test_clean_data_recovers_the_material_exactly(clean: Dataset) -> None:
    batch = clean.to_batch(dtype=torch.float64)
    result = identify_material(
        batch, SHOVEL, ORE, MaterialIdentificationConfig(relative_noise=False)
    )
    assert result.well_posed, result.problems
    # the hidden F_n is not F_n = k F_t: only its exact elimination recovers the material
    assert _rel(result.material.density, TRUE_MATERIAL.density) < 1e-3
    assert _rel(result.material.cohesion, TRUE_MATERIAL.cohesion) < 1e-2
    assert abs(result.material.internal_friction - TRUE_MATERIAL.internal_friction) < 1e-3
    assert result.relative_residual < 1e-3
    # δ and β are never identified: flagged and kept at the believed values
    for name in ("external_friction", "cutting_angle"):
        p = result.parameter(name)
        assert not p.identified and p.value == getattr(ORE, name)
        assert any(problem.startswith(name) for problem in result.problems)


def test_the_design_is_the_simulators_force_model(clean: Dataset) -> None:
    """F = G⁻¹[Q_0 + γ Y_γ] + F_t·(∂F/∂F_t) + F_n·(∂F/∂F_n) with the simulator's own latents."""
    batch = clean.to_batch(dtype=torch.float64)
    d = material_design(batch, SHOVEL, motion_smoothing=0.0)
    entered = torch.cummax(((batch.depth > 0) & batch.mask).long(), 1).values.bool() & batch.mask
    f_t, f_n = batch.tangential_resistance, batch.normal_resistance
    assert f_t is not None and f_n is not None
    model = (d.rigid + TRUE_MATERIAL.density * d.load + f_t[entered].unsqueeze(-1) * d.tangential
             + f_n[entered].unsqueeze(-1) * d.normal)  # fmt: skip
    torch.testing.assert_close(model, d.measured, rtol=1e-6, atol=1.0)


def test_noisy_data_recovers_gamma_c_phi(noisy: Dataset) -> None:
    batch = noisy.to_batch(dtype=torch.float64)
    # ore believes γ 1800 (−10 %), c 7000 (+75 %), φ 35° (−3°); at ±5 % noise, true rigid body:
    result = identify_material(batch, SHOVEL, ORE)
    got = result.material
    assert _rel(got.density, TRUE_MATERIAL.density) < 0.01
    assert _rel(got.cohesion, TRUE_MATERIAL.cohesion) < 0.10
    assert abs(got.internal_friction - TRUE_MATERIAL.internal_friction) < math.radians(1.0)
    for name in ("density", "cohesion", "internal_friction"):
        p = result.parameter(name)
        assert p.identified, result.problems
        # the standard error is a lower bound, but not a wild one (factor 5 of the error)
        assert abs(p.value - getattr(TRUE_MATERIAL, name)) < 5 * p.standard_error, name
    assert result.condition_number < 100
    assert -0.9 < result.correlation < 0.0  # γ and c trade off, but are separable

    # with the rigid body identified from a wrong file (masses ×1.1, S_x +0.3 m): γ is
    # identified together with the rigid body (m_d = m_0 + γ v); on these 200 cycles the
    # rigid-body fit takes S_y 0.4 m off, and γ moves by ~2 %
    wrong = replace(SHOVEL, handle_mass=SHOVEL.handle_mass * 1.1,
                    dipper_mass=SHOVEL.dipper_mass * 1.1,
                    sheave_x=SHOVEL.sheave_x + 0.3)  # fmt: skip
    shovel = identify_shovel(batch, wrong).shovel
    got = identify_material(batch, shovel, ORE).material
    assert _rel(got.density, TRUE_MATERIAL.density) < 0.03
    assert _rel(got.cohesion, TRUE_MATERIAL.cohesion) < 0.10
    assert abs(got.internal_friction - TRUE_MATERIAL.internal_friction) < math.radians(1.5)
    # and every number is far closer to the truth than the believed ore's
    assert abs(got.cohesion - 4000.0) < 0.2 * abs(ORE.cohesion - 4000.0)


def test_too_little_digging_leaves_cohesion_unidentified(clean: Dataset) -> None:
    batch = _simulate(6, 0.10).to_batch(dtype=torch.float64)
    result = identify_material(
        batch,
        SHOVEL,
        ORE,
        MaterialIdentificationConfig(max_relative_error=0.01, max_cohesion_error=0.01),
    )
    assert not result.well_posed
    loose = [p for p in result.parameters[:3] if not p.identified]
    assert loose, "a 1 % limit on 6 noisy cycles must flag a number"
    for p in loose:
        assert p.value == p.believed == getattr(ORE, p.name)
        assert any(problem.startswith(p.name) for problem in result.problems)
    # c and φ trade off: never one held at the file's value and the other fitted
    c, phi = result.parameter("cohesion"), result.parameter("internal_friction")
    assert c.identified == phi.identified


def test_no_samples_in_the_pile_is_an_error(clean: Dataset) -> None:
    batch = clean.to_batch(clean.cycle_ids[:2], dtype=torch.float64)
    with pytest.raises(IdentificationError, match="in the pile"):
        identify_material(replace(batch, depth=torch.zeros_like(batch.depth)), SHOVEL, ORE)
    with pytest.raises(IdentificationError, match="hoist_force"):
        identify_material(replace(batch, motor_forces=None), SHOVEL, ORE)


def test_train_identify_material_records_both_and_trains_on_the_identified(
    noisy: Dataset, tmp_path: Path
) -> None:
    from hpinn.guards import configuration_differences

    path = write_dataset(_believing(noisy, ORE), tmp_path / "d.parquet")
    r = CliRunner().invoke(CLI, ["train", "--data", str(path), "--model", "analytical",
                                 "--identify-material", "--out",
                                 str(tmp_path / "run")])  # fmt: skip
    assert r.exit_code == 0, r.output
    assert "identified material (trained on it)" in r.stderr
    manifest = read_manifest(tmp_path / "run" / "checkpoint")
    record = manifest.training["identification"]
    assert manifest.training["hyperparameters"]["identify"] == "shovel+material"
    assert MaterialConfig.from_dict(record["believed_material"]) == ORE
    assert manifest.material == record["material"]["identified_material"]
    assert _rel(manifest.material["density"], TRUE_MATERIAL.density) < 0.02
    assert _rel(manifest.material["cohesion"], TRUE_MATERIAL.cohesion) < 0.15
    loaded = load_checkpoint(tmp_path / "run" / "checkpoint")
    assert loaded.model.material.cohesion == manifest.material["cohesion"]
    # the guard: the file's own believed material is not a mismatch, another one is
    believed = record["believed_material"]
    assert configuration_differences(manifest.shovel, manifest.material, None, ORE)
    assert not configuration_differences(manifest.shovel, manifest.material, None, ORE,
                                         believed_material=believed)  # fmt: skip
    assert configuration_differences(manifest.shovel, manifest.material, None, TRUE_MATERIAL,
                                     believed_material=believed)  # fmt: skip
    # F_t of the identified material fits the truth better than the believed one's
    f_t = float(manifest.metrics["test"]["metrics"]["clean"]["tangential_resistance"]["r2"])
    assert f_t > 0.995


def test_cli_identify_material_prints_and_writes(clean: Dataset, tmp_path: Path) -> None:
    path = write_dataset(_believing(clean, ORE), tmp_path / "d.parquet")
    out = tmp_path / "material.toml"
    r = CliRunner().invoke(CLI, ["identify", "--data", str(path), "--material",
                                 "--material-out", str(out)])  # fmt: skip
    assert r.exit_code == 0, r.output
    assert "cohesion" in r.stdout and "warning: cohesion identified" in r.stderr
    assert "external_friction" in r.stderr  # held, flagged
    got = load_material(out)
    assert _rel(got.cohesion, TRUE_MATERIAL.cohesion) < 0.02
    assert got.external_friction == pytest.approx(ORE.external_friction)

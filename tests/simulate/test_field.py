"""The ``field`` scenario: each effect, and a small field dataset end to end."""

from __future__ import annotations

import warnings
from dataclasses import replace

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from hpinn.cli import build_app
from hpinn.data import load_dataset
from hpinn.physics.config import load_material, load_shovel
from hpinn.physics.kinematics import tip_velocity
from hpinn.physics.soil import mckyes_resistance
from hpinn.simulate import SimulationConfig, simulate
from hpinn.simulate.field import (
    FieldEffects,
    drive_friction,
    first_order_lag,
    fragments,
    material_along_face,
    scenario,
)

CLI = build_app()


def test_first_order_lag_step_response() -> None:
    x = torch.cat([torch.zeros(1, 5), torch.ones(1, 200)], dim=1).double()
    y = first_order_lag(x, 0.1, 0.2)
    a = 0.1 / (0.2 + 0.1)  # backward-Euler gain Δt/(τ + Δt)
    assert float(y[0, 4]) == 0.0
    for k in range(4):
        assert float(y[0, 5 + k]) == pytest.approx(1 - (1 - a) ** (k + 1), rel=1e-12)
    assert 0.55 < float(y[0, 7]) < 0.75  # about 1 − 1/e one time constant after the step
    assert float(y[0, -1]) == pytest.approx(1.0, abs=1e-6)
    assert torch.equal(first_order_lag(x, 0.1, 0.0), x)


def test_friction_opposes_motion_and_grows_with_load() -> None:
    fx = FieldEffects()
    force = torch.tensor([1e5, 1e6, 1e6])
    speed = torch.tensor([1.0, 1.0, -1.0])
    f = drive_friction(force, speed, 1e4, fx)
    assert float(f[0]) > 0 and float(f[1]) > float(f[0]) and float(f[2]) < 0
    assert float(f[1]) == pytest.approx(1e4 + 0.06 * 1e6, rel=1e-3)


def test_material_varies_along_the_face_and_fragments_bump_ft() -> None:
    gen = torch.Generator().manual_seed(0)
    x = torch.linspace(0, 20, 100, dtype=torch.float64).expand(4, -1)
    ore = load_material("ore")
    mat = material_along_face(x, ore, FieldEffects(), 20.0, gen)
    assert mat.density.shape == (4, 100)
    assert float(mat.density.std(dim=1).min()) > 0  # varies along x
    assert float(mat.density.min()) > 0.7 * ore.density
    assert float(mat.cohesion.max()) < 1.8 * ore.cohesion
    bump = fragments(x, FieldEffects(boulders=3), 20.0, gen)
    assert float(bump.min()) >= 1.0 and float(bump.max()) > 1.05
    assert scenario("classic") is None and scenario("field") == FieldEffects()
    with pytest.raises(ValueError, match="unknown scenario 'mine'"):
        scenario("mine")
    with pytest.raises(ValueError, match="fill_efficiency"):
        FieldEffects(fill_efficiency=(0.5, 1.5))


def test_field_dataset_differs_from_classical_physics() -> None:
    shovel, ore = load_shovel("wk55"), load_material("ore")
    base = SimulationConfig(shovel=shovel, material=ore, n_cycles=8, noise=0.0, seed=4)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # torch.func's first call (2.13)
        classic = simulate(base).dataset
        field = simulate(replace(base, field=FieldEffects())).dataset
    assert field.meta.extra["scenario"] == "field" and "scenario" not in classic.meta.extra
    # sensor lag: the measured force is the lagged clean one (no noise here), classic: equal
    assert np.array_equal(classic.column("hoist_force"), classic.column("hoist_force_clean"))
    b = field.to_batch(dtype=torch.float64)
    assert b.clean_motor_forces is not None and b.motor_forces is not None
    lagged = first_order_lag(b.clean_motor_forces[..., 0], 0.1, 0.2)
    torch.testing.assert_close(b.motor_forces[..., 0][b.mask], lagged[b.mask])
    # material along the face: F_t / nominal McKyes is no constant
    v = tip_velocity(b.q[..., 0], b.q[..., 1], b.qd[..., 0], b.qd[..., 1], shovel.dipper_length)
    nominal = mckyes_resistance(b.depth, v.norm(dim=-1), ore, shovel.dipper_width).total
    assert b.tangential_resistance is not None
    sel = (b.depth > 0.5) & b.mask
    ratio = (b.tangential_resistance[sel] / nominal[sel]).numpy()
    assert ratio.std() > 0.05
    # bulking: the dipper holds less than the bank-density capacity allows
    assert b.loaded_mass is not None
    assert float(b.loaded_mass.max()) < ore.density * shovel.dipper_capacity / 1.15


def test_cli_scenario_option(tmp_path: object) -> None:
    from pathlib import Path

    out = Path(str(tmp_path)) / "f.parquet"
    r = CliRunner().invoke(CLI, ["simulate", "--scenario", "field", "--cycles", "3",
                                 "--out", str(out)])  # fmt: skip
    assert r.exit_code == 0, r.output
    assert load_dataset(out).meta.extra["scenario"] == "field"
    r = CliRunner().invoke(CLI, ["simulate", "--scenario", "moon", "--out", str(out)])
    assert r.exit_code != 0 and "--scenario" in r.output

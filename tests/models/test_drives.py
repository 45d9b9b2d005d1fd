"""The HPINN's learned drive friction and sensor lag (hpinn.models._drives), options on and off."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from hpinn.checkpoint import default_checkpoint_path, load_checkpoint
from hpinn.models import HPINN, HPINNConfig, Normalisation
from hpinn.physics.config import MaterialConfig, ShovelConfig
from hpinn.physics.friction import drive_friction, drive_speeds
from hpinn.physics.sensor import first_order_lag
from tests.models._synthetic import make_cycles

F64 = torch.float64
KNOWN = {
    "coulomb": torch.tensor([3e4, 1.5e4], dtype=F64),  # N
    "load": torch.tensor([0.05, 0.08], dtype=F64),
    "viscous": torch.tensor([2e4, 1e4], dtype=F64),  # N·s/m
    "lag": torch.tensor([0.2, 0.3], dtype=F64),  # s
}

# |sum| of the shipped checkpoint's float64 predictions on make_cycles(wk55, ore, steps=60),
# recorded with the code before the drive options existed (the options must change nothing)
SHIPPED = {
    "hoist_force": 259411844.87552452,
    "crowd_force": 88553206.1049112,
    "normal_resistance": 3772369.2572704246,
    "tangential_resistance": 9414229.398436567,
    "loaded_mass": 2683872.7908834484,
}


def test_shipped_checkpoint_has_no_drive_effects_and_predicts_as_before(
    wk55: ShovelConfig, ore: MaterialConfig
) -> None:
    model = load_checkpoint(default_checkpoint_path(), dtype=F64).model
    assert isinstance(model, HPINN)
    assert model.drives is None
    assert not model.config.drive_friction and not model.config.sensor_lag
    assert not [k for k in model.state_dict() if "drives" in k]
    batch = make_cycles(wk55, ore, steps=60).batch
    with torch.no_grad():
        p = model(batch)
        out = model.evaluate(batch)
    assert out.drive_friction is None
    for name, expected in SHIPPED.items():
        # 1e-7: the motion fusion amplifies last-bit differences of the float64 arithmetic
        # (numpy/BLAS versions, operation order) to ~1e-9 relative; any effect of an option
        # is orders larger
        assert float(getattr(p, name).abs().sum()) == pytest.approx(expected, rel=1e-7), name


def test_config_round_trip_and_defaults_off() -> None:
    config = HPINNConfig(drive_friction=True, sensor_lag=True, friction_speed=0.05)
    assert HPINNConfig.from_dict(config.to_dict()) == config
    assert not HPINNConfig().drive_friction and not HPINNConfig().sensor_lag
    with pytest.raises(ValueError, match="friction_speed must be > 0"):
        HPINNConfig(friction_speed=0.0)


def _models(wk55: ShovelConfig, ore: MaterialConfig) -> tuple[HPINN, HPINN, HPINN, object]:
    data = make_cycles(wk55, ore, steps=50)
    norm = Normalisation.from_batch(data.batch, wk55, ore)
    off = HPINNConfig(hidden=16, motion_smoothing=0.0)
    on = replace(off, drive_friction=True, sensor_lag=True)
    torch.manual_seed(0)
    plain = HPINN(off, wk55, ore, norm).double().eval()
    known = HPINN(on, wk55, ore, norm).double().eval()
    fresh = HPINN(on, wk55, ore, norm).double().eval()
    missing, unexpected = known.load_state_dict(plain.state_dict(), strict=False)
    assert not unexpected and all(k.startswith("drives.") for k in missing) and missing
    fresh.load_state_dict(known.state_dict())
    assert known.drives is not None
    known.drives.set_parameters(known.norm_force_scale, **KNOWN)
    return plain, known, fresh, data


def test_friction_law_set_to_known_values_reproduces_the_motor_forces(
    wk55: ShovelConfig, ore: MaterialConfig
) -> None:
    plain, known, _, data = _models(wk55, ore)
    assert known.drives is not None
    with torch.no_grad():
        p = known.drives.parameters_si(known.norm_force_scale)
    for name, value in zip(("coulomb", "load", "viscous", "lag"), p, strict=True):
        torch.testing.assert_close(value, KNOWN[name])
    b = data.batch
    with torch.no_grad():
        base, on = plain.evaluate(b), known.evaluate(b)
    assert on.drive_friction is not None
    v = drive_speeds(b.q, b.qd, plain.sheave)
    for i, (speed, load, motor) in enumerate(
        ((v.hoist, base.hoist_force, on.hoist_force), (v.crowd, base.crowd_force, on.crowd_force))
    ):
        law = drive_friction(speed, load, KNOWN["coulomb"][i], KNOWN["load"][i],
                             KNOWN["viscous"][i], known.config.friction_speed)  # fmt: skip
        torch.testing.assert_close(on.drive_friction[..., i], law)
        torch.testing.assert_close(motor, load + law)  # motor = load side + friction
        assert float(law.abs().max()) > 1e3  # the friction is not negligible here
    # the latents and the dynamics are the friction-free model's
    torch.testing.assert_close(on.normal_resistance, base.normal_resistance)
    torch.testing.assert_close(on.dynamic_force, base.dynamic_force)


def test_loss_is_zero_on_measurements_made_with_the_known_friction_and_lag(
    wk55: ShovelConfig, ore: MaterialConfig
) -> None:
    plain, known, fresh, data = _models(wk55, ore)
    b = data.batch
    with torch.no_grad():
        out = known.evaluate(b)
        truth = torch.stack([out.hoist_force, out.crowd_force], dim=-1)
        measured = first_order_lag(truth, KNOWN["lag"], b.dt, b.mask)
    batch = replace(b, motor_forces=measured)
    with torch.no_grad():
        exact, start, without = known.loss(batch), fresh.loss(batch), plain.loss(batch)
    assert exact.data is not None and exact.energy is not None
    assert start.data is not None and without.data is not None
    assert float(exact.data) < 1e-18 and float(exact.energy) < 1e-18
    assert float(start.data) > 1e-4 and float(without.data) > 1e-4
    # the friction's parameters get a gradient from J_d
    loss = fresh.loss(batch)
    loss.total.backward()
    assert fresh.drives is not None
    for name in ("friction_coulomb", "friction_load", "friction_viscous", "sensor_lag"):
        grad = getattr(fresh.drives, name).grad
        assert grad is not None and bool((grad != 0).all()), name


def test_friction_without_viscous_part_is_coulomb_plus_load_and_exact_on_such_data(
    wk55: ShovelConfig, ore: MaterialConfig
) -> None:
    """friction_viscous=False: no b parameter, F_f = tanh(v/v_s)(F_c + μ|F|); on measurements
    made with that law (b = 0) and the known lag the losses vanish (float64), while the model
    with the viscous part at a positive b does not fit them."""
    plain, known, _, data = _models(wk55, ore)
    config = replace(known.config, friction_viscous=False)
    assert HPINNConfig.from_dict(config.to_dict()) == config
    assert HPINNConfig().friction_viscous  # the default keeps b
    no_b = HPINN(config, wk55, ore, known.normalisation).double().eval()
    missing, unexpected = no_b.load_state_dict(plain.state_dict(), strict=False)
    assert not unexpected and "drives.friction_viscous" not in missing
    assert no_b.drives is not None and not hasattr(no_b.drives, "friction_viscous")
    known_no_b = {k: v for k, v in KNOWN.items() if k != "viscous"}
    no_b.drives.set_parameters(no_b.norm_force_scale, **known_no_b)
    with pytest.raises(ValueError, match="friction_viscous is not learned here"):
        no_b.drives.set_parameters(no_b.norm_force_scale, viscous=KNOWN["viscous"])
    with torch.no_grad():
        p = no_b.drives.parameters_si(no_b.norm_force_scale)
    assert p.viscous is not None and bool((p.viscous == 0).all())
    b = data.batch
    with torch.no_grad():
        base, out = plain.evaluate(b), no_b.evaluate(b)
    assert out.drive_friction is not None
    v = drive_speeds(b.q, b.qd, plain.sheave)
    for i, (speed, load) in enumerate(((v.hoist, base.hoist_force), (v.crowd, base.crowd_force))):
        law = drive_friction(speed, load, KNOWN["coulomb"][i], KNOWN["load"][i], 0.0,
                             config.friction_speed)  # fmt: skip
        torch.testing.assert_close(out.drive_friction[..., i], law)
    with torch.no_grad():
        truth = torch.stack([out.hoist_force, out.crowd_force], dim=-1)
        measured = first_order_lag(truth, KNOWN["lag"], b.dt, b.mask)
    batch = replace(b, motor_forces=measured)
    with torch.no_grad():
        exact, with_b = no_b.loss(batch), known.loss(batch)
    assert exact.data is not None and exact.energy is not None and with_b.data is not None
    assert float(exact.data) < 1e-18 and float(exact.energy) < 1e-18
    assert float(with_b.data) > 1e-6

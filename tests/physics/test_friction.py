"""Drive friction (hpinn.physics.friction) and the drives' speeds."""

from __future__ import annotations

import math

import pytest
import torch

from hpinn.physics.dynamics import motor_generalized_force
from hpinn.physics.friction import drive_friction, drive_speeds
from hpinn.physics.power import rope_motion

F64 = torch.float64
SX, SY = 10.5, 10.5


def _grid() -> tuple[torch.Tensor, torch.Tensor]:
    v = torch.linspace(-1.5, 1.5, 61, dtype=F64).unsqueeze(-1).expand(61, 41)
    f = torch.linspace(-2e6, 2e6, 41, dtype=F64).unsqueeze(0).expand(61, 41)
    return v, f


def test_friction_is_odd_in_speed_and_dissipative() -> None:
    v, f = _grid()
    ff = drive_friction(v, f, 2e4, 0.05, 3e3, 0.02)
    torch.testing.assert_close(drive_friction(-v, f, 2e4, 0.05, 3e3, 0.02), -ff)
    torch.testing.assert_close(drive_friction(v, -f, 2e4, 0.05, 3e3, 0.02), ff)  # |F|
    assert bool((ff * v >= 0).all())  # only ever dissipates power
    assert bool(((ff * v) > 0)[v != 0].all())


def test_friction_vanishes_at_rest_and_is_coulomb_plus_load_when_moving() -> None:
    f = torch.tensor([0.0, 1e5, -7e5], dtype=F64)
    zero = drive_friction(torch.zeros(3, dtype=F64), f, 2e4, 0.05, 3e3, 0.02)
    assert bool((zero == 0).all())
    for vs in (0.02, 1e-3, 1e-5):  # the smooth sign tends to sgn(v): classical Coulomb
        moving = drive_friction(torch.full((3,), 0.3, dtype=F64), f, 2e4, 0.05, 0.0, vs)
        expected = 2e4 + 0.05 * f.abs()
        tol = 2 * math.exp(-2 * 0.3 / vs) + 1e-14
        torch.testing.assert_close(moving, expected, rtol=tol, atol=0)
    tiny = drive_friction(torch.tensor([1e-9], dtype=F64), f[:1], 2e4, 0.05, 0.0, 0.02)
    # → 0 linearly with v (smooth, no stiction jump): (F_c + μ|F|) v / v_s near v = 0
    torch.testing.assert_close(tiny, torch.tensor([2e4 * 1e-9 / 0.02], dtype=F64), rtol=1e-9,
                               atol=0)  # fmt: skip


def test_friction_scales_with_its_parameters() -> None:
    v, f = _grid()
    base = drive_friction(v, f, 2e4, 0.05, 3e3, 0.02)
    torch.testing.assert_close(drive_friction(v, f, 4e4, 0.10, 6e3, 0.02), 2 * base)
    torch.testing.assert_close(drive_friction(v, 3 * f, 0.0, 0.05, 0.0, 0.02),
                               3 * drive_friction(v, f, 0.0, 0.05, 0.0, 0.02))  # fmt: skip
    viscous = drive_friction(v, f, 0.0, 0.0, 3e3, 0.02)
    torch.testing.assert_close(viscous, 3e3 * v)
    assert torch.equal(drive_friction(v, f, 0.0, 0.0, 0.0, 0.02), torch.zeros_like(v))
    params = torch.tensor([2e4, 0.05, 3e3], dtype=F64, requires_grad=True)
    drive_friction(v, f, params[0], params[1], params[2], 0.02).sum().backward()
    assert params.grad is not None and bool((params.grad != 0).all())
    with pytest.raises(ValueError, match="smoothing_speed must be > 0"):
        drive_friction(v, f, 2e4, 0.05, 3e3, 0.0)


def test_drive_speeds_are_the_rope_take_up_and_the_crowd_rate() -> None:
    t = torch.linspace(0.0, 3.0, 31, dtype=F64)
    psi, r = 0.3 + 0.4 * torch.sin(0.7 * t), 9.0 + 2.0 * t - 0.3 * t * t
    psi_d, r_d = 0.28 * torch.cos(0.7 * t), 2.0 - 0.6 * t
    q, qd = torch.stack([psi, r], -1), torch.stack([psi_d, r_d], -1)
    speeds = drive_speeds(q, qd, (SX, SY))
    rope = rope_motion(psi, r, psi_d, r_d, torch.zeros_like(t), torch.zeros_like(t), SX, SY)
    torch.testing.assert_close(speeds.hoist, -rope.speed)
    assert torch.equal(speeds.crowd, r_d)
    # the motors' power q̇·Q_M is F_r v_h + F_h v_c: the speeds are the drives' own
    f_r = torch.linspace(1e6, 2e6, 31, dtype=F64)
    f_h = torch.linspace(-3e5, 4e5, 31, dtype=F64)
    power = (qd * motor_generalized_force(q, f_r, f_h, (SX, SY))).sum(-1)
    torch.testing.assert_close(power, f_r * speeds.hoist + f_h * speeds.crowd)

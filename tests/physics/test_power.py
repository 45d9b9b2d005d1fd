"""Rope motion and motor powers (hpinn.physics.power)."""

from __future__ import annotations

import math

import torch

from hpinn.physics.kinematics import bail_point
from hpinn.physics.power import (
    crowd_power,
    cycle_energy,
    hoist_power,
    rope_length,
    rope_motion,
)

SX, SY = 10.5, 10.5


def _motion(t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return 0.3 + 0.4 * torch.sin(0.7 * t), 9.0 + 2.0 * t - 0.3 * t * t


def test_rope_length_is_the_distance_from_the_sheave_to_the_bail_point() -> None:
    psi, r = (
        torch.tensor([0.1, 0.8, -0.2], dtype=torch.float64),
        torch.tensor([8.0, 10.0, 12.0], dtype=torch.float64),
    )
    expected = torch.linalg.vector_norm(
        torch.tensor([SX, SY], dtype=torch.float64) - bail_point(psi, r), dim=-1
    )
    assert torch.allclose(rope_length(psi, r, SX, SY), expected, rtol=0, atol=1e-12)


def test_rope_speed_and_acceleration_are_the_time_derivatives_of_the_length() -> None:
    t = torch.linspace(0.0, 3.0, 31, dtype=torch.float64).requires_grad_(True)
    psi, r = _motion(t)
    length = rope_length(psi, r, SX, SY)
    (speed,) = torch.autograd.grad(length.sum(), t, create_graph=True)
    (accel,) = torch.autograd.grad(speed.sum(), t)
    td = t.detach()
    psi_d, psi_dd = 0.28 * torch.cos(0.7 * td), -0.196 * torch.sin(0.7 * td)
    r_d, r_dd = 2.0 - 0.6 * td, torch.full_like(td, -0.6)
    m = rope_motion(psi.detach(), r.detach(), psi_d, r_d, psi_dd, r_dd, SX, SY)
    assert torch.allclose(m.length, length, atol=1e-12)
    assert torch.allclose(m.speed, speed, atol=1e-10)
    assert torch.allclose(m.accel, accel, atol=1e-10)


def test_hoist_power_is_positive_while_the_rope_is_wound_in_under_tension() -> None:
    force = torch.tensor([1e6, 1e6])
    speed = torch.tensor([-0.5, 0.5])  # winding in, paying out
    assert hoist_power(force, speed).tolist() == [5e5, -5e5]
    assert crowd_power(torch.tensor([2e5]), torch.tensor([0.25])).tolist() == [5e4]


def test_cycle_energy_is_the_trapezoid_of_the_positive_part_and_of_the_power() -> None:
    power = torch.tensor([[1.0, 1.0, 1.0, 1.0], [2.0, -2.0, 2.0, -2.0]], dtype=torch.float64)
    e = cycle_energy(power, 0.5)
    assert e.energy.tolist() == [1.5, 1.5]  # 3 intervals × 0.5 s × mean of positive ends
    assert math.isclose(float(e.net_energy[1]), 0.0, abs_tol=1e-15)
    mask = torch.tensor([[True, True, False, False], [True, True, True, True]])
    masked = cycle_energy(power, torch.tensor([0.5, 0.5], dtype=torch.float64), mask)
    assert masked.energy.tolist() == [0.5, 1.5]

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
    rope_payout_speed,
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


def test_rope_payout_speed_is_the_time_derivative_of_the_length_on_both_paths() -> None:
    # autograd of ℓ(t) along an analytic motion is the oracle; the torch path (a graph is
    # wanted, or the input is long) and the NumPy twin (no graph, short input) both match it
    t = torch.linspace(0.0, 3.0, 31, dtype=torch.float64).requires_grad_(True)
    psi, r = _motion(t)
    (speed,) = torch.autograd.grad(rope_length(psi, r, SX, SY).sum(), t)
    td = t.detach()
    psi_d, r_d = 0.28 * torch.cos(0.7 * td), 2.0 - 0.6 * td
    args = (psi.detach(), r.detach(), psi_d, r_d, SX, SY)
    graph = rope_payout_speed(*args)  # grad mode on: the torch path
    with torch.no_grad():
        twin = rope_payout_speed(*args)
        long = rope_payout_speed(*(a.repeat(40) for a in args[:4]), SX, SY)  # 1240 > 1024
    assert graph.dtype == twin.dtype == torch.float64 and twin.shape == speed.shape
    assert torch.allclose(graph, speed, rtol=0, atol=1e-12)
    assert torch.allclose(twin, speed, rtol=0, atol=1e-12)
    assert torch.allclose(long[:31], graph, rtol=1e-15, atol=0)
    assert torch.allclose(twin, graph, rtol=1e-14, atol=0)
    # the sign: positive while the rope pays out (bail point moving away from the sheave)
    still = torch.zeros(1, dtype=torch.float64)
    with torch.no_grad():
        away = rope_payout_speed(torch.tensor([0.2], dtype=torch.float64),
                                 torch.tensor([9.0], dtype=torch.float64), still,
                                 torch.tensor([1.0], dtype=torch.float64), SX, SY)  # fmt: skip
    # ψ = 0.2: the handle points down, the sheave is above: extending it moves P_b away
    assert float(away) > 0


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

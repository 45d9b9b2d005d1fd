"""Kinematics: round trips, Jacobians against autograd, generalised forces by virtual work."""

from __future__ import annotations

import math
from collections.abc import Callable

import pytest
import torch

from hpinn.physics.config import load_shovel
from hpinn.physics.dynamics import motor_generalized_force, resistance_generalized_force
from hpinn.physics.kinematics import (
    bail_jacobian,
    bail_point,
    crowd_jacobian,
    handle_direction,
    handle_normal,
    joints_from_tip,
    point_generalized_force,
    point_jacobian,
    rope_angle,
    rope_direction,
    tip_jacobian,
    tip_position,
    tip_velocity,
    velocity_frame,
)

F64 = torch.float64
L_D = 3.22


def jacobian(f: Callable[[torch.Tensor], torch.Tensor], q0: torch.Tensor) -> torch.Tensor:
    """∂f/∂q at q0 by autograd, rows = components of f."""
    q = q0.detach().clone().requires_grad_(True)
    out = f(q)
    rows = [torch.autograd.grad(out[k], q, retain_graph=True)[0] for k in range(out.shape[0])]
    return torch.stack(rows)


@pytest.fixture
def states() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    psi = torch.empty(6, 5, dtype=F64).uniform_(-0.5, 2.0, generator=g)
    r = torch.empty(6, 5, dtype=F64).uniform_(4.0, 14.0, generator=g)
    psi_dot = torch.randn(6, 5, dtype=F64, generator=g) * 0.2
    r_dot = torch.randn(6, 5, dtype=F64, generator=g) * 0.5
    return psi, r, psi_dot, r_dot


def test_handle_frame_is_orthonormal_and_n_is_du_dpsi() -> None:
    psi = torch.linspace(-3.0, 3.0, 13, dtype=F64, requires_grad=True)
    u, n = handle_direction(psi), handle_normal(psi)
    torch.testing.assert_close((u * u).sum(-1), torch.ones(13, dtype=F64))
    torch.testing.assert_close((u * n).sum(-1), torch.zeros(13, dtype=F64))
    du = torch.stack(
        [torch.autograd.grad(u[:, k].sum(), psi, retain_graph=True)[0] for k in (0, 1)], -1
    )
    torch.testing.assert_close(du, n)
    # ψ = 0 hangs straight down; ψ > 0 swings toward the bank (+x)
    torch.testing.assert_close(
        handle_direction(torch.zeros((), dtype=F64)), torch.tensor([0.0, -1.0], dtype=F64)
    )
    assert float(handle_direction(torch.tensor(0.3, dtype=F64))[0]) > 0


def test_tip_joint_round_trips(states: tuple[torch.Tensor, ...]) -> None:
    psi, r, _, _ = states
    p = tip_position(psi, r, L_D)
    back = joints_from_tip(p[..., 0], p[..., 1], L_D)
    torch.testing.assert_close(back.psi, psi, rtol=0, atol=1e-12)
    torch.testing.assert_close(back.r, r, rtol=0, atol=1e-12)
    g = torch.Generator().manual_seed(2)
    x = torch.empty(50, dtype=F64).uniform_(2.0, 15.0, generator=g)
    y = torch.empty(50, dtype=F64).uniform_(-12.0, 8.0, generator=g)
    j = joints_from_tip(x, y, L_D)
    torch.testing.assert_close(
        tip_position(j.psi, j.r, L_D), torch.stack([x, y], -1), rtol=0, atol=1e-12
    )
    # the bail point lies L_d behind the tip on the handle axis
    torch.testing.assert_close(
        torch.linalg.vector_norm(tip_position(psi, r, L_D) - bail_point(psi, r), dim=-1),
        torch.full_like(psi, L_D),
    )


def test_tip_jacobian_matches_autograd_and_velocity(states: tuple[torch.Tensor, ...]) -> None:
    psi, r, psi_dot, r_dot = states
    for i in range(3):
        q0 = torch.stack([psi[0, i], r[0, i]])
        auto = jacobian(lambda q: tip_position(q[0], q[1], L_D), q0)
        torch.testing.assert_close(tip_jacobian(q0[0], q0[1], L_D), auto, rtol=1e-13, atol=1e-13)
        auto_bail = jacobian(lambda q: bail_point(q[0], q[1]), q0)
        torch.testing.assert_close(
            point_jacobian(q0[0], q0[1], 1.0), auto_bail, rtol=1e-13, atol=1e-13
        )
        torch.testing.assert_close(bail_jacobian(q0[0], q0[1]), auto_bail, rtol=1e-13, atol=1e-13)
    jac = tip_jacobian(psi, r, L_D)
    qd = torch.stack([psi_dot, r_dot], -1)
    torch.testing.assert_close(
        tip_velocity(psi, r, psi_dot, r_dot, L_D), (jac @ qd.unsqueeze(-1)).squeeze(-1)
    )


def test_tip_velocity_is_the_time_derivative_of_the_tip() -> None:
    t = torch.tensor(0.7, dtype=F64, requires_grad=True)
    psi, r = 0.4 + 0.3 * t + 0.1 * torch.sin(2 * t), 9.5 + 0.4 * t**2
    p = tip_position(psi, r, L_D)
    dp = torch.stack([torch.autograd.grad(p[k], t, retain_graph=True)[0] for k in (0, 1)])
    psi_dot, r_dot = 0.3 + 0.2 * torch.cos(2 * t), 0.8 * t
    torch.testing.assert_close(tip_velocity(psi, r, psi_dot, r_dot, L_D), dp)


def test_velocity_frame() -> None:
    v = torch.tensor([[0.3, 1.2], [-2.0, 0.1], [0.0, 0.0]], dtype=F64)
    frame = velocity_frame(v)
    norms = torch.linalg.vector_norm(frame.v_hat, dim=-1)
    torch.testing.assert_close(norms[:2], torch.ones(2, dtype=F64), rtol=1e-10, atol=0)
    assert float(norms[2]) == 0.0  # at rest the smooth unit vector vanishes instead of NaN
    torch.testing.assert_close((frame.v_hat * frame.n_hat).sum(-1), torch.zeros(3, dtype=F64))
    cross = frame.v_hat[:, 0] * frame.n_hat[:, 1] - frame.v_hat[:, 1] * frame.n_hat[:, 0]
    assert bool((cross[:2] > 0.999).all())  # +90° rotation
    # climbing the face (moving up and toward the bank): n̂ points away from the bank
    assert float(frame.n_hat[0, 0]) < 0
    vz = torch.zeros(2, dtype=F64, requires_grad=True)
    (grad,) = torch.autograd.grad(velocity_frame(vz).v_hat.sum(), vz)
    assert bool(torch.isfinite(grad).all())


def test_rope_direction_points_at_the_sheave(states: tuple[torch.Tensor, ...]) -> None:
    psi, r, _, _ = states
    s = load_shovel("wk55")
    e = rope_direction(psi, r, s.sheave_x, s.sheave_y)
    pb = bail_point(psi, r)
    sheave = torch.tensor([s.sheave_x, s.sheave_y], dtype=F64)
    dist = torch.linalg.vector_norm(sheave - pb, dim=-1, keepdim=True)
    torch.testing.assert_close(pb + dist * e, sheave.expand_as(pb))


def test_generalized_forces_by_virtual_work(states: tuple[torch.Tensor, ...]) -> None:
    """Q·q̇ equals the power F·ṗ of the force at its point of action."""
    psi, r, psi_dot, r_dot = states
    qd = torch.stack([psi_dot, r_dot], -1)
    g = torch.Generator().manual_seed(3)
    force = torch.randn(*psi.shape, 2, dtype=F64, generator=g) * 1e5
    # at the tip
    q_tip = point_generalized_force(psi, r + L_D, 1.0, force)
    v_tip = tip_velocity(psi, r, psi_dot, r_dot, L_D)
    torch.testing.assert_close((q_tip * qd).sum(-1), (force * v_tip).sum(-1))
    # at the bail point
    q_bail = point_generalized_force(psi, r, 1.0, force)
    v_bail = tip_velocity(psi, r, psi_dot, r_dot, 0.0)
    torch.testing.assert_close((q_bail * qd).sum(-1), (force * v_bail).sum(-1))
    # Q = Jᵀ F for the bail point and for the crowd (a force along u through O)
    jt_f = (bail_jacobian(psi, r).transpose(-1, -2) @ force.unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(q_bail, jt_f)
    crowd = 3e5 * handle_direction(psi)
    q_crowd = (crowd_jacobian(psi).transpose(-1, -2) @ crowd.unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(
        q_crowd, torch.stack([torch.zeros_like(psi), torch.full_like(psi, 3e5)], -1)
    )


def test_motor_projection_is_eq_17_with_the_rope_angle(states: tuple[torch.Tensor, ...]) -> None:
    psi, r, psi_dot, r_dot = states
    s = load_shovel("wk55")
    q = torch.stack([psi, r], -1)
    hoist = torch.full_like(psi, 1.2e6)
    crowd = torch.full_like(psi, -3.0e5)
    q_m = motor_generalized_force(q, hoist, crowd, (s.sheave_x, s.sheave_y))
    theta = rope_angle(psi, r, s.sheave_x, s.sheave_y)
    torch.testing.assert_close(q_m[..., 0], hoist * r * torch.sin(theta))
    torch.testing.assert_close(q_m[..., 1], crowd - hoist * torch.cos(theta))
    # power of the motors: hoist along the rope at the bail point, crowd along the handle
    qd = torch.stack([psi_dot, r_dot], -1)
    e = rope_direction(psi, r, s.sheave_x, s.sheave_y)
    v_bail = tip_velocity(psi, r, psi_dot, r_dot, 0.0)
    power = hoist * (e * v_bail).sum(-1) + crowd * r_dot
    torch.testing.assert_close((q_m * qd).sum(-1), power)


def test_resistance_normal_force_does_no_work(states: tuple[torch.Tensor, ...]) -> None:
    psi, r, psi_dot, r_dot = states
    q, qd = torch.stack([psi, r], -1), torch.stack([psi_dot, r_dot], -1)
    f_t = torch.full_like(psi, 2.0e5)
    zero = torch.zeros_like(psi)
    speed = torch.linalg.vector_norm(tip_velocity(psi, r, psi_dot, r_dot, L_D), dim=-1)
    p_t = (resistance_generalized_force(q, qd, f_t, zero, L_D) * qd).sum(-1)
    torch.testing.assert_close(p_t, -f_t * speed, rtol=1e-9, atol=0)
    p_n = (resistance_generalized_force(q, qd, zero, f_t, L_D) * qd).sum(-1)
    assert float(p_n.abs().max()) <= 1e-9 * float((f_t * speed).max())


def test_rope_angle_right_angle_case() -> None:
    # handle horizontal toward the bank (ψ = π/2), sheave straight above the bail point
    psi = torch.tensor(math.pi / 2, dtype=F64)
    r = torch.tensor(5.0, dtype=F64)
    theta = rope_angle(psi, r, 5.0, 7.0)
    assert float(theta) == pytest.approx(math.pi / 2, abs=1e-12)
    assert float(rope_angle(psi, r, 0.0 + 1e-9, 0.0 + 1e-12).abs()) < 1e-6  # rope along −u

"""Energy balance with a growing load on an analytic motion (not the simulator)."""

from __future__ import annotations

import torch

from hpinn.physics.config import load_material, load_shovel
from hpinn.physics.dynamics import (
    ShovelMasses,
    inverse_dynamics,
    motor_forces_from_generalized,
    motor_generalized_force,
    resistance_generalized_force,
)
from hpinn.physics.energy import load_gain_power, mechanical_energy, power_balance
from hpinn.physics.kinematics import tip_velocity
from hpinn.physics.soil import mckyes_resistance
from tests.physics._motion import dig_motion

F64 = torch.float64


def _balance(steps: int) -> tuple[float, float, float]:
    """(relative residual with the ṁ terms, without them, relative power of F_n)."""
    shovel = load_shovel("wk55")
    material = load_material("ore")
    payload = material.density * shovel.dipper_capacity
    motion = dig_motion(duration=10.0, steps=steps, length_scale=14.0, payload=payload)
    masses = ShovelMasses.from_config(shovel, motion.loaded_mass)
    dt = float(motion.t[1] - motion.t[0])
    psi, r = motion.q[:, 0], motion.q[:, 1]
    v = tip_velocity(psi, r, motion.qd[:, 0], motion.qd[:, 1], shovel.dipper_length)
    speed = torch.linalg.vector_norm(v, dim=-1)
    depth = 1.5 * torch.sin(torch.pi * motion.t / 10.0) ** 2
    f_t = mckyes_resistance(depth, speed, material, shovel.dipper_width).total
    f_n = 0.4 * f_t * (1 + 0.5 * torch.sin(motion.t))
    sheave = (shovel.sheave_x, shovel.sheave_y)
    # motor forces the motion needs, then the applied generalised force rebuilt from them
    q_total = inverse_dynamics(motion.q, motion.qd, motion.qdd, masses, motion.loaded_mass_rate)
    q_res = resistance_generalized_force(motion.q, motion.qd, f_t, f_n, shovel.dipper_length)
    motors = motor_forces_from_generalized(motion.q, q_total - q_res, sheave)
    q_applied = motor_generalized_force(motion.q, motors.hoist, motors.crowd, sheave) + q_res

    out = power_balance(motion.q, motion.qd, q_applied, masses, motion.loaded_mass_rate, dt)
    scale = float(out.applied_power.abs().max())
    inner = slice(1, -1)  # the balance itself, the ends carry the one-sided stencil error too
    with_terms = float(out.residual.abs().max()) / scale
    without = float((out.energy_rate - out.applied_power)[inner].abs().max()) / scale
    q_normal = resistance_generalized_force(
        motion.q, motion.qd, torch.zeros_like(f_n), f_n, shovel.dipper_length
    )
    normal_power = float((q_normal * motion.qd).sum(-1).abs().max()) / scale
    return with_terms, without, normal_power


def test_power_balance_closes_with_the_growing_load_terms() -> None:
    coarse, without, normal_power = _balance(201)
    fine, _, _ = _balance(401)
    assert coarse < 2e-4  # the differentiator's O(Δt²) error at Δt = 0.05 s
    assert fine < coarse / 3.5  # and it is that error: halving Δt divides it by ~4
    assert without > 0.05  # leaving out the ṁ terms breaks the balance
    assert normal_power < 1e-9  # F_n does no work


def test_load_gain_power_is_the_mass_derivative_of_t_minus_v() -> None:
    """−½ q̇ᵀ(∂M/∂m)q̇ + ∂V/∂m = −∂(T − V)/∂m_d, by autograd in m_d."""
    shovel = load_shovel("prototype")
    q = torch.tensor([[0.4, 1.3], [1.1, 1.6]], dtype=F64)
    qd = torch.tensor([[0.2, -0.1], [0.3, 0.05]], dtype=F64)
    m_d = torch.tensor([380.0, 600.0], dtype=F64, requires_grad=True)
    masses = ShovelMasses(
        shovel.handle_mass, shovel.handle_length, m_d, shovel.dipper_length, shovel.gravity
    )
    energy_t = mechanical_energy(q, qd, masses) - 2 * (
        mechanical_energy(q, qd, masses) - mechanical_energy(q, torch.zeros_like(qd), masses)
    )  # = V − T
    (grad,) = torch.autograd.grad(energy_t.sum(), m_d)
    torch.testing.assert_close(load_gain_power(q, qd, masses, 1.0), grad)

"""Froude similarity: lengths ×λ, speeds ×√λ, cohesion ×λ => every force ×λ³ (conventions §3)."""

from __future__ import annotations

import math

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from hpinn.physics.config import load_material, load_shovel
from hpinn.physics.dynamics import ShovelMasses, inverse_dynamics, motor_forces_from_motion
from hpinn.physics.kinematics import tip_velocity
from hpinn.physics.loading import loaded_mass
from hpinn.physics.soil import mckyes_resistance

F64 = torch.float64
# Not exact to rounding: the unit velocity v̂ = v/√(|v|² + ε²) keeps ε = 1e-6 m/s at every
# scale, a relative effect (ε/|v|)² ~ 1e-8 at the slowest sampled tip speeds.
RTOL = 1e-7


def _close(scaled: torch.Tensor, base: torch.Tensor, factor: float) -> None:
    torch.testing.assert_close(
        scaled, base * factor, rtol=RTOL, atol=1e-9 * float(base.abs().max()) * factor
    )


def _state(
    seed: int, length: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    n = 8
    psi = torch.empty(n, dtype=F64).uniform_(0.1, 1.5, generator=g)
    r = torch.empty(n, dtype=F64).uniform_(0.65, 0.9, generator=g) * length
    psi_dot = torch.empty(n, dtype=F64).uniform_(0.02, 0.3, generator=g)
    r_dot = torch.empty(n, dtype=F64).uniform_(-0.2, 0.3, generator=g)
    q = torch.stack([psi, r], -1)
    qd = torch.stack([psi_dot, r_dot], -1)
    qdd = torch.randn(n, 2, dtype=F64, generator=g) * 0.05
    depth = torch.empty(n, dtype=F64).uniform_(0.0, 0.2, generator=g) * length
    return q, qd, qdd, depth


@settings(max_examples=25, deadline=None)
@given(lam=st.floats(min_value=0.2, max_value=12.0), seed=st.integers(0, 10_000))
def test_every_force_scales_by_lambda_cubed(lam: float, seed: float) -> None:
    base_shovel = load_shovel("prototype")
    base_material = load_material("ore-1to7")
    shovel = base_shovel.froude_scaled(lam)
    material = base_material.froude_scaled(lam)
    q, qd, qdd, depth = _state(int(seed), base_shovel.handle_length)
    root = math.sqrt(lam)
    # similar motion: ψ same, r ×λ, time ×√λ
    q_s = q * torch.tensor([1.0, lam], dtype=F64)
    qd_s = qd * torch.tensor([1.0 / root, root], dtype=F64)
    qdd_s = qdd * torch.tensor([1.0 / lam, 1.0], dtype=F64)

    def speed_of(qq: torch.Tensor, qqd: torch.Tensor, l_d: float) -> torch.Tensor:
        v = tip_velocity(qq[:, 0], qq[:, 1], qqd[:, 0], qqd[:, 1], l_d)
        return torch.linalg.vector_norm(v, dim=-1)

    speed = speed_of(q, qd, base_shovel.dipper_length)
    speed_s = speed_of(q_s, qd_s, shovel.dipper_length)
    _close(speed_s, speed, root)

    # McKyes: F_c, F_v, F_s, F_t ×λ³, same failure angle
    soil = mckyes_resistance(depth, speed, base_material, base_shovel.dipper_width)
    soil_s = mckyes_resistance(lam * depth, speed_s, material, shovel.dipper_width)
    for name in ("cutting", "velocity", "surcharge", "total"):
        _close(getattr(soil_s, name), getattr(soil, name), lam**3)
    torch.testing.assert_close(soil_s.failure_angle, soil.failure_angle, rtol=1e-7, atol=1e-9)

    # loaded mass ×λ³ (time step ×√λ), its rate ×λ^2.5
    dt = 0.1
    fill = loaded_mass(
        depth,
        speed,
        dt,
        width=base_shovel.dipper_width,
        density=material.density,
        capacity=base_shovel.dipper_capacity,
    )
    fill_s = loaded_mass(
        lam * depth,
        speed_s,
        dt * root,
        width=shovel.dipper_width,
        density=material.density,
        capacity=shovel.dipper_capacity,
    )
    _close(fill_s.mass, fill.mass, lam**3)
    _close(fill_s.rate, fill.rate, lam**2.5)

    # dynamics: Q_ψ (N·m) ×λ⁴, Q_r (N) ×λ³, growing load included
    masses = ShovelMasses.from_config(base_shovel, fill.mass)
    masses_s = ShovelMasses.from_config(shovel, fill_s.mass)
    gen = inverse_dynamics(q, qd, qdd, masses, fill.rate)
    gen_s = inverse_dynamics(q_s, qd_s, qdd_s, masses_s, fill_s.rate)
    _close(gen_s[:, 0], gen[:, 0], lam**4)
    _close(gen_s[:, 1], gen[:, 1], lam**3)

    # hoist and crowd ×λ³
    f_n = 0.3 * soil.total
    motors = motor_forces_from_motion(
        q, qd, qdd, masses, (base_shovel.sheave_x, base_shovel.sheave_y), soil.total, f_n, fill.rate
    )
    motors_s = motor_forces_from_motion(
        q_s,
        qd_s,
        qdd_s,
        masses_s,
        (shovel.sheave_x, shovel.sheave_y),
        soil_s.total,
        lam**3 * f_n,
        fill_s.rate,
    )
    _close(motors_s.hoist, motors.hoist, lam**3)
    _close(motors_s.crowd, motors.crowd, lam**3)


def test_shipped_pair_is_similar() -> None:
    """The shipped wk55/ore and prototype/ore-1to7 give forces in the ratio 7³ = 343."""
    proto, wk55 = load_shovel("prototype"), load_shovel("wk55")
    small, full = load_material("ore-1to7"), load_material("ore")
    depth = torch.tensor([0.05, 0.1, 0.2], dtype=F64)
    speed = torch.tensor([0.1, 0.3, 0.4], dtype=F64)
    a = mckyes_resistance(depth, speed, small, proto.dipper_width).total
    b = mckyes_resistance(7 * depth, math.sqrt(7) * speed, full, wk55.dipper_width).total
    torch.testing.assert_close(b / a, torch.full_like(a, 343.0), rtol=1e-6, atol=0)

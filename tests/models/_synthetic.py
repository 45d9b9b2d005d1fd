"""Synthetic dig cycles built in the tests from hpinn.physics (never from the simulator).

Smooth polynomial joint motions with exact derivatives, a depth profile that enters and leaves
the pile, a growing load m_t(t) with exact ṁ_t, the McKyes F_t and a made-up F_n = κ(t) F_t;
the motor forces are the physics inverse dynamics (growing load included) minus the resistance.
Lengths and masses are taken relative to the shovel, so any shovel config works.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from hpinn.physics import dynamics, kinematics, loading, soil
from hpinn.physics.config import MaterialConfig, ShovelConfig
from hpinn.types import SequenceBatch


@dataclass(frozen=True)
class Synthetic:
    """A batch plus the truths that the batch does not carry."""

    batch: SequenceBatch
    loaded_mass_rate: Tensor  # (B, T) ṁ_t (kg/s)
    normal_ratio: Tensor  # (B, T) κ = F_n / F_t


def _smoothstep(s: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """h = 3s² − 2s³ and its first two derivatives w.r.t. s."""
    return 3 * s**2 - 2 * s**3, 6 * s - 6 * s**2, 6 - 12 * s


def make_cycles(
    shovel: ShovelConfig,
    material: MaterialConfig,
    *,
    batch: int = 3,
    steps: int = 60,
    dt: float = 0.1,
    seed: int = 0,
    load: str = "smooth",
    normal_ratio: float | None = None,
) -> Synthetic:
    """Float64 synthetic cycles (see the module docstring).

    Args:
        load: ``"smooth"`` (m_t = M h(s), exact ṁ_t) or ``"swept"`` (m_t from
            :func:`hpinn.physics.loading.loaded_mass`, the analytical method's own model).
        normal_ratio: a constant κ (F_n = κ F_t); None for a κ that varies over the cycle.
    """
    g = torch.Generator().manual_seed(seed)
    f64 = torch.float64

    def uniform(lo: float, hi: float) -> Tensor:
        return lo + (hi - lo) * torch.rand(batch, 1, generator=g, dtype=f64)

    duration = steps * dt
    t = torch.arange(steps, dtype=f64).unsqueeze(0) * dt  # (1, T)
    s = t / duration
    h, h1, h2 = _smoothstep(s)
    lb, ld = shovel.handle_length, shovel.dipper_length
    psi0, dpsi = uniform(0.25, 0.45), uniform(0.35, 0.6)
    r0, dr = uniform(0.62, 0.7) * lb, uniform(0.12, 0.2) * lb
    wobble, omega = uniform(0.01, 0.03) * lb, 2 * math.pi / duration
    psi = psi0 + dpsi * h
    psi_d = dpsi * h1 / duration
    psi_dd = dpsi * h2 / duration**2
    r = r0 + dr * h + wobble * torch.sin(omega * t)
    r_d = dr * h1 / duration + wobble * omega * torch.cos(omega * t)
    r_dd = dr * h2 / duration**2 - wobble * omega**2 * torch.sin(omega * t)
    q = torch.stack([psi, r], -1)
    qd = torch.stack([psi_d, r_d], -1)
    qdd = torch.stack([psi_dd, r_dd], -1)
    depth_max = uniform(0.15, 0.3) * ld
    depth = depth_max * torch.sin(math.pi * (s - 0.1) / 0.7).clamp(min=0.0)
    depth = torch.where((s > 0.1) & (s < 0.8), depth, torch.zeros_like(depth))
    speed = kinematics.tip_velocity(psi, r, psi_d, r_d, ld).norm(dim=-1)
    if load == "smooth":
        full = uniform(0.3, 0.7) * material.density * shovel.dipper_capacity
        m_t, m_t_dot = full * h, full * h1 / duration
    else:
        swept = loading.loaded_mass(
            depth,
            speed,
            dt,
            width=shovel.dipper_width,
            density=material.density,
            capacity=shovel.dipper_capacity,
        )
        m_t, m_t_dot = swept.mass, swept.rate
    f_t = soil.mckyes_resistance(
        depth, speed, material, shovel.dipper_width, gravity=shovel.gravity
    ).total
    kappa = (
        torch.full_like(f_t, normal_ratio)
        if normal_ratio is not None
        else 0.25 + 0.5 * h * uniform(0.5, 1.0)
    )
    f_n = kappa * f_t
    masses = dynamics.ShovelMasses.from_config(shovel, loaded_mass=m_t)
    motor = dynamics.motor_forces_from_motion(
        q, qd, qdd, masses, (shovel.sheave_x, shovel.sheave_y), f_t, f_n, m_d_dot=m_t_dot
    )
    forces = torch.stack([motor.hoist, motor.crowd], -1)
    data = SequenceBatch(
        q=q,
        qd=qd,
        qdd=qdd,
        depth=depth.expand(batch, steps).clone(),
        dt=torch.full((batch,), dt, dtype=f64),
        mask=torch.ones(batch, steps, dtype=torch.bool),
        motor_forces=forces,
        tangential_resistance=f_t,
        normal_resistance=f_n,
        loaded_mass=m_t.expand(batch, steps).clone(),
        clean_motor_forces=forces.clone(),
    )
    return Synthetic(data, m_t_dot.expand(batch, steps).clone(), kappa)

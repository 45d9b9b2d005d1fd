"""Drive friction of the hoist and crowd gear trains (a smooth Coulomb + load + viscous law).

A drive that moves at speed v (m/s, along its own positive force) and carries the load-side
force F (N, what reaches the mechanism) must deliver the motor force F + F_f with

    F_f(v, F) = tanh(v / v_s) · (F_c + μ |F|) + b v                                  (N)

* F_c ≥ 0 (N): Coulomb friction of the gears and bearings, present at any load;
* μ ≥ 0 (dimensionless): load-proportional (gear-mesh) friction, the efficiency loss of a
  gear train: a force F through a train of efficiency η_g costs ≈ F(1/η_g − 1) = μ |F|;
* b ≥ 0 (N·s/m): viscous friction (lubricant, motor windage);
* v_s > 0 (m/s): the width of the smooth sign tanh(v/v_s) that replaces sgn(v) (the
  classical discontinuous Coulomb law is its limit v_s → 0), so the law is differentiable.

The drives' speeds, conventions §2: the hoist's v is the rope take-up rate −ℓ̇ = e·Ṗ_b (the
rope pay-out speed with the sign of the hoist's positive power, :func:`drive_speeds`); the
crowd's v is ṙ. F_f·v ≥ 0 for every F and v (friction only dissipates), F_f is odd in v
at fixed |F| and vanishes at v = 0 (it is a function of the speed, not a static stiction
force: at rest the drive holds the load without friction).

Sources: the static Coulomb + viscous map and its smooth (tanh) regularisation are the
standard friction models reviewed by H. Olsson, K. J. Åström, C. Canudas de Wit, M. Gäfvert
and P. Lischinsky, "Friction models and friction compensation", European Journal of Control
4 (1998) 176–195; a Coulomb part that grows with the transmitted load is the usual model of
gear-train (joint) friction in machine and robot dynamics, B. Armstrong-Hélouvry, *Control of
machines with friction* (Kluwer, 1991).

Pure, batched over leading dimensions, differentiable, float32 and float64.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from hpinn.physics.kinematics import handle_direction, handle_normal, rope_direction

__all__ = ["DriveSpeeds", "drive_friction", "drive_speeds"]

Scalar = float | Tensor


class DriveSpeeds(NamedTuple):
    """Speeds of the drives along their positive forces (m/s), each ``(...)``.

    Attributes:
        hoist: rope take-up rate −ℓ̇ (m/s, > 0 while the hoist winds the rope in).
        crowd: handle speed ṙ (m/s, > 0 while the crowd pushes the handle out).
    """

    hoist: Tensor
    crowd: Tensor


def drive_speeds(q: Tensor, qd: Tensor, sheave: tuple[Scalar, Scalar]) -> DriveSpeeds:
    """Hoist and crowd drive speeds from the joint motion (conventions §2).

    The hoist tension acts along e = (S − P_b)/|S − P_b| at the bail point P_b = r u, so its
    drive moves at e·Ṗ_b = e·(ṙ u + r ψ̇ n) = −ℓ̇ (:func:`hpinn.physics.power.rope_motion`);
    the crowd force acts along u through O, its drive moves at ṙ. With these, F_r·v_h +
    F_h·v_c is the motors' power q̇·Q_M (:func:`hpinn.physics.dynamics.motor_generalized_force`).

    Args:
        q: ``(..., 2)`` [ψ (rad), r (m)]; qd: ``(..., 2)`` [ψ̇ (rad/s), ṙ (m/s)].
        sheave: (S_x, S_y), the boom-point sheave relative to O (m).

    Returns:
        :class:`DriveSpeeds` (m/s).
    """
    psi, r = q[..., 0], q[..., 1]
    psi_dot, r_dot = qd[..., 0], qd[..., 1]
    e = rope_direction(psi, r, sheave[0], sheave[1])
    w = r_dot.unsqueeze(-1) * handle_direction(psi) + (r * psi_dot).unsqueeze(-1) * handle_normal(
        psi
    )
    return DriveSpeeds(hoist=(e * w).sum(-1), crowd=r_dot)


def drive_friction(
    speed: Tensor,
    force: Tensor,
    coulomb: Scalar,
    load: Scalar,
    viscous: Scalar,
    smoothing_speed: float,
) -> Tensor:
    """Friction force of one drive, F_f = tanh(v/v_s)(F_c + μ|F|) + b v (N; module docstring).

    Args:
        speed: v, the drive's speed along its positive force (m/s), ``(...)``.
        force: F, the load-side force the drive transmits (N), ``(...)``.
        coulomb: F_c ≥ 0 (N); load: μ ≥ 0 (dimensionless); viscous: b ≥ 0 (N·s/m). Floats or
            tensors broadcastable to ``speed`` (learned parameters).
        smoothing_speed: v_s > 0 (m/s), width of the smooth sign.

    Returns:
        F_f (N), ``(...)``: what the motor delivers on top of ``force``; F_f·v ≥ 0.

    Raises:
        ValueError: ``smoothing_speed`` not > 0.
    """
    if not smoothing_speed > 0:
        raise ValueError(f"drive_friction: smoothing_speed must be > 0 m/s, got {smoothing_speed}")
    sign = torch.tanh(speed / smoothing_speed)
    return sign * (coulomb + load * force.abs()) + viscous * speed

"""Hoist-rope kinematics and the motor powers of a dig cycle (conventions §2).

Frame of conventions §2 (origin at the crowd-gear axis O, x toward the bank, y up, m). The hoist
rope runs from the fixed boom-point sheave S to the bail point P_b = r u(ψ); its free length is

    ℓ = |S − P_b| = |S − r u(ψ)|                                   (m)

and it is paid out at ℓ̇ (m/s, > 0 while the rope lengthens, < 0 while the hoist pulls in).
The hoist motor delivers P_hoist = F_r·(−ℓ̇) (W): positive while it winds the rope in against
the tension F_r (N). The crowd motor delivers P_crowd = F_h·ṙ (W), F_h (N) the crowd force
along +u and ṙ (m/s) the handle speed. The energy drawn from the drives over a cycle is
E = ∫ max(0, P_hoist + P_crowd) dt (J, no regeneration credited); the net energy leaves the max
out (J, regeneration fully credited).

Every function is pure, batched over leading dimensions, differentiable and works in float32
and float64.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import numpy.typing as npt
import torch
from torch import Tensor

from hpinn.physics._tensor import numpy_path, stack_pair
from hpinn.physics.kinematics import bail_point, handle_direction, handle_normal, rope_direction

__all__ = [
    "CycleEnergy",
    "RopeMotion",
    "crowd_power",
    "cycle_energy",
    "hoist_power",
    "rope_length",
    "rope_motion",
    "rope_payout_speed",
]

Scalar = float | Tensor


class RopeMotion(NamedTuple):
    """Hoist-rope length ℓ (m), pay-out speed ℓ̇ (m/s) and acceleration ℓ̈ (m/s²), ``(...)``."""

    length: Tensor
    speed: Tensor
    accel: Tensor


class CycleEnergy(NamedTuple):
    """Energy drawn ∫ max(0, P) dt (J) and net energy ∫ P dt (J) per sequence, ``(...)``."""

    energy: Tensor
    net_energy: Tensor


def _sheave_minus_bail(psi: Tensor, r: Tensor, sheave_x: Scalar, sheave_y: Scalar) -> Tensor:
    sx = torch.as_tensor(sheave_x, dtype=psi.dtype, device=psi.device)
    sy = torch.as_tensor(sheave_y, dtype=psi.dtype, device=psi.device)
    return stack_pair(sx, sy) - bail_point(psi, r)


def rope_length(psi: Tensor, r: Tensor, sheave_x: Scalar, sheave_y: Scalar) -> Tensor:
    """Free hoist-rope length ℓ = |S − r u(ψ)| (m), sheave S to bail point (conventions §2).

    Args:
        psi: ψ (rad), ``(...)``.
        r: handle extension r (m), ``(...)``.
        sheave_x, sheave_y: S relative to O (m).

    Returns:
        ℓ (m), ``(...)``.
    """
    return torch.linalg.vector_norm(_sheave_minus_bail(psi, r, sheave_x, sheave_y), dim=-1)


def rope_motion(
    psi: Tensor,
    r: Tensor,
    psi_dot: Tensor,
    r_dot: Tensor,
    psi_ddot: Tensor,
    r_ddot: Tensor,
    sheave_x: Scalar,
    sheave_y: Scalar,
) -> RopeMotion:
    """Rope length ℓ and its exact time derivatives from the joint motion.

    With d = S − P_b (m), w = Ṗ_b = ṙ u + r ψ̇ n (m/s) and
    a = P̈_b = (r̈ − r ψ̇²) u + (2 ṙ ψ̇ + r ψ̈) n (m/s², using dn/dψ = −u):

        ℓ = |d|,   ℓ̇ = −d·w / ℓ,   ℓ̈ = (|w|² − d·a − ℓ̇²) / ℓ.

    Args:
        psi, r: ψ (rad), r (m); psi_dot, r_dot: ψ̇ (rad/s), ṙ (m/s);
        psi_ddot, r_ddot: ψ̈ (rad/s²), r̈ (m/s²); all ``(...)``.
        sheave_x, sheave_y: S relative to O (m).

    Returns:
        :class:`RopeMotion` (m, m/s, m/s²).
    """
    d = _sheave_minus_bail(psi, r, sheave_x, sheave_y)
    u, n = handle_direction(psi), handle_normal(psi)
    w = r_dot.unsqueeze(-1) * u + (r * psi_dot).unsqueeze(-1) * n
    a = (r_ddot - r * psi_dot * psi_dot).unsqueeze(-1) * u + (
        2.0 * r_dot * psi_dot + r * psi_ddot
    ).unsqueeze(-1) * n
    length = torch.linalg.vector_norm(d, dim=-1)
    speed = -(d * w).sum(-1) / length
    accel = ((w * w).sum(-1) - (d * a).sum(-1) - speed * speed) / length
    return RopeMotion(length=length, speed=speed, accel=accel)


def hoist_power(hoist_force: Tensor, rope_speed: Tensor) -> Tensor:
    """Hoist motor power P_hoist = F_r·(−ℓ̇) (W).

    Args:
        hoist_force: rope tension F_r (N), ``(...)``.
        rope_speed: pay-out speed ℓ̇ (m/s), ``(...)``; negative while the rope is wound in.

    Returns:
        P_hoist (W), positive while the hoist lifts against the tension.
    """
    return -hoist_force * rope_speed


def crowd_power(crowd_force: Tensor, r_dot: Tensor) -> Tensor:
    """Crowd motor power P_crowd = F_h·ṙ (W).

    Args:
        crowd_force: crowd force F_h along +u (N), ``(...)``.
        r_dot: handle speed ṙ (m/s), ``(...)``.

    Returns:
        P_crowd (W), positive while the crowd pushes the handle out against the load.
    """
    return crowd_force * r_dot


def cycle_energy(power: Tensor, dt: Scalar, mask: Tensor | None = None) -> CycleEnergy:
    """Energy of sampled power series by the trapezoidal rule along the last dimension.

    E = ∫ max(0, P) dt ≈ Σ_k ½ (P⁺_k + P⁺_{k+1}) Δt and E_net = ∫ P dt likewise (J), P⁺ =
    max(0, P). Padded samples (``mask`` False, an end padding) are left out.

    Args:
        power: P (W), ``(..., T)``.
        dt: Δt (s): a float or a tensor broadcastable to ``power.shape[:-1]``.
        mask: optional bool ``(..., T)``, True on real samples (a prefix).

    Returns:
        :class:`CycleEnergy` (J), each ``power.shape[:-1]``.
    """
    positive = torch.clamp(power, min=0.0)
    weight = torch.ones_like(power)
    if mask is not None:
        weight = weight * mask.to(power.dtype)
    # trapezoid: each interval [k, k+1] counts when both ends are real samples
    pair = weight[..., 1:] * weight[..., :-1]
    step = torch.as_tensor(dt, dtype=power.dtype, device=power.device)

    def trapezoid(p: Tensor) -> Tensor:
        return (0.5 * (p[..., 1:] + p[..., :-1]) * pair).sum(-1) * step

    return CycleEnergy(energy=trapezoid(positive), net_energy=trapezoid(power))


def rope_payout_speed(
    psi: Tensor, r: Tensor, psi_dot: Tensor, r_dot: Tensor, sheave_x: float, sheave_y: float
) -> Tensor:
    """Pay-out speed of the hoist rope alone, ℓ̇ = d|S − P_b|/dt = −e·Ṗ_b (m/s; conventions §2).

    :func:`rope_motion`'s ℓ̇ without the length and acceleration: with the bail point
    P_b = r u(ψ), Ṗ_b = ṙ u + r ψ̇ n (n = du/dψ) and the rope direction e = (S − P_b)/|S − P_b|
    (`hpinn.physics.kinematics.rope_direction`), positive while the rope pays out. The
    service's drive-limit check compares its magnitude with the hoist's rope-speed limit.

    Without a graph (``torch.no_grad``/``inference_mode``) on a short CPU input
    (`hpinn.physics._tensor.numpy_path`) the same expression runs in NumPy (eager dispatch
    of the ~20 torch operations outweighs their arithmetic there); the values agree to
    rounding (float64: ~1e-16 relative).

    Args:
        psi: ψ (rad); r: r (m); psi_dot: ψ̇ (rad/s); r_dot: ṙ (m/s); all ``(...)``, one shape.
        sheave_x, sheave_y: boom-point sheave S relative to O (m).

    Returns:
        d|S − P_b|/dt (m/s), ``(...)``.
    """
    if numpy_path(psi, r, psi_dot, r_dot):
        out = _rope_payout_speed_numpy(
            psi.numpy(), r.numpy(), psi_dot.numpy(), r_dot.numpy(), sheave_x, sheave_y
        )
        return torch.from_numpy(out)
    e = rope_direction(psi, r, sheave_x, sheave_y)
    velocity = r_dot.unsqueeze(-1) * handle_direction(psi) + (r * psi_dot).unsqueeze(
        -1
    ) * handle_normal(psi)
    return -(e * velocity).sum(-1)


def _rope_payout_speed_numpy(
    psi: npt.NDArray[np.floating],
    r: npt.NDArray[np.floating],
    psi_dot: npt.NDArray[np.floating],
    r_dot: npt.NDArray[np.floating],
    sx: float,
    sy: float,
) -> npt.NDArray[np.floating]:
    """:func:`rope_payout_speed` in NumPy, term by term as the torch path (x and y apart)."""
    sin, cos = np.sin(psi), np.cos(psi)
    dx = sx - r * sin  # S − P_b, P_b = r u = r (sin ψ, −cos ψ)
    dy = sy - r * -cos
    norm = np.sqrt(dx * dx + dy * dy)
    ex, ey = dx / norm, dy / norm
    radial = r * psi_dot
    vx = r_dot * sin + radial * cos  # Ṗ_b = ṙ u + r ψ̇ n, n = (cos ψ, sin ψ)
    vy = r_dot * -cos + radial * sin
    out: npt.NDArray[np.floating] = -(ex * vx + ey * vy)
    return out

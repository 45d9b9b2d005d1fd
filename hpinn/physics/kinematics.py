"""Planar kinematics of the cable-shovel front end (conventions §2).

Frame: origin at the crowd-gear axis O, x horizontal toward the bank, y up (m).
Joint coordinates q = [ψ, r]: ψ (rad) the angle from the downward vertical to the handle axis,
positive toward the bank; r (m) the handle extension from O to the handle/dipper joint.

* handle direction u(ψ) = (sin ψ, −cos ψ), its normal n(ψ) = du/dψ = (cos ψ, sin ψ);
* bail point (handle/dipper joint, where the hoist rope pulls) P_b = r u;
* teeth (tip) p = (r + L_d) u, with L_d the dipper length (m).

Every function broadcasts over leading dimensions; 2-vectors are the last dimension ``(..., 2)``
ordered ``[x, y]``; joint vectors ``(..., 2)`` are ordered ``[psi, r]``. float32 and float64,
differentiable everywhere except where stated.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from hpinn.physics._tensor import stack_pair

__all__ = [
    "Joints",
    "VelocityFrame",
    "bail_jacobian",
    "bail_point",
    "crowd_jacobian",
    "handle_direction",
    "handle_normal",
    "joints_from_tip",
    "point_generalized_force",
    "point_jacobian",
    "rope_angle",
    "rope_direction",
    "tip_jacobian",
    "tip_position",
    "tip_velocity",
    "velocity_frame",
]

Scalar = float | Tensor

#: Default regulariser of :func:`velocity_frame` (m/s): far below any digging speed.
VELOCITY_EPS = 1e-6


class Joints(NamedTuple):
    """Joint coordinates: ``psi`` (rad) and ``r`` (m), each ``(...)``."""

    psi: Tensor
    r: Tensor


class VelocityFrame(NamedTuple):
    """Unit tip velocity ``v_hat`` and its normal ``n_hat`` (v̂ rotated +90°), each ``(..., 2)``."""

    v_hat: Tensor
    n_hat: Tensor


def handle_direction(psi: Tensor) -> Tensor:
    """Unit vector along the handle, u(ψ) = (sin ψ, −cos ψ) (conventions §2).

    Args:
        psi: ψ (rad), ``(...)``.

    Returns:
        u, ``(..., 2)``, dimensionless.
    """
    return torch.stack([torch.sin(psi), -torch.cos(psi)], dim=-1)


def handle_normal(psi: Tensor) -> Tensor:
    """Unit normal of the handle, n(ψ) = du/dψ = (cos ψ, sin ψ) (conventions §2).

    Args:
        psi: ψ (rad), ``(...)``.

    Returns:
        n, ``(..., 2)``, dimensionless; u rotated by +90°.
    """
    return torch.stack([torch.cos(psi), torch.sin(psi)], dim=-1)


def bail_point(psi: Tensor, r: Tensor) -> Tensor:
    """Bail point (handle/dipper joint) P_b = r u(ψ) (conventions §2).

    Args:
        psi: ψ (rad), ``(...)``.
        r: handle extension r (m), ``(...)``.

    Returns:
        P_b (m), ``(..., 2)``.
    """
    return r.unsqueeze(-1) * handle_direction(psi)


def tip_position(psi: Tensor, r: Tensor, dipper_length: Scalar) -> Tensor:
    """Position of the dipper teeth, p = (r + L_d) u(ψ) (conventions §2).

    Args:
        psi: ψ (rad), ``(...)``.
        r: handle extension r (m), ``(...)``.
        dipper_length: L_d (m), bail point to teeth.

    Returns:
        p (m), ``(..., 2)``.
    """
    return (r + dipper_length).unsqueeze(-1) * handle_direction(psi)


def joints_from_tip(x: Tensor, y: Tensor, dipper_length: Scalar) -> Joints:
    """Inverse kinematics: (ψ, r) that put the teeth at (x, y).

    From p = (r + L_d)(sin ψ, −cos ψ): ψ = atan2(x, −y), r = |p| − L_d. Unique for ψ ∈ (−π, π]
    and r + L_d > 0; singular (gradient undefined) only at p = O.

    Args:
        x: tip x (m), toward the bank, ``(...)``.
        y: tip y (m), up, ``(...)``.
        dipper_length: L_d (m).

    Returns:
        :class:`Joints` (ψ in rad, r in m).
    """
    psi = torch.atan2(x, -y)
    r = torch.sqrt(x * x + y * y) - dipper_length
    return Joints(psi=psi, r=r)


def point_jacobian(psi: Tensor, s: Tensor, ds_dr: Scalar) -> Tensor:
    """Jacobian ∂p_s/∂q of the point p_s = s(r) u(ψ) on the handle axis.

    ∂p_s/∂ψ = s n(ψ), ∂p_s/∂r = (∂s/∂r) u(ψ). Bail point: s = r, ∂s/∂r = 1; tip: s = r + L_d,
    ∂s/∂r = 1; crowd force: it acts on the material point of the handle that is at O at this
    instant, s = 0 but ∂s/∂r = 1 (the point moves with the handle), so its Q is [0, u·F].

    Args:
        psi: ψ (rad), ``(...)``.
        s: distance of the point from O along u (m), ``(...)``.
        ds_dr: ∂s/∂r (dimensionless), scalar or ``(...)``.

    Returns:
        J, ``(..., 2, 2)``, rows [x, y], columns [ψ (m/rad), r (m/m)].
    """
    u = handle_direction(psi)
    n = handle_normal(psi)
    ds = torch.as_tensor(ds_dr, dtype=u.dtype, device=u.device)
    col_psi = s.unsqueeze(-1) * n
    col_r = ds.unsqueeze(-1) * u if ds.ndim > 0 else ds * u
    return torch.stack([col_psi, col_r], dim=-1)


def tip_jacobian(psi: Tensor, r: Tensor, dipper_length: Scalar) -> Tensor:
    """Jacobian of the tip, ∂p/∂q = [(r + L_d) n, u], ``(..., 2, 2)`` (columns ψ, r)."""
    return point_jacobian(psi, r + dipper_length, 1.0)


def bail_jacobian(psi: Tensor, r: Tensor) -> Tensor:
    """Jacobian of the bail point P_b = r u, ∂P_b/∂q = [r n, u], ``(..., 2, 2)`` (columns ψ, r).

    The hoist force's generalised force is its transpose times F_r e (conventions §2).
    """
    return point_jacobian(psi, r, 1.0)


def crowd_jacobian(psi: Tensor) -> Tensor:
    """Jacobian of the crowd force's point of action, [0, u], ``(..., 2, 2)`` (columns ψ, r).

    The crowd force acts along the handle on the material point at O (s = 0, ∂s/∂r = 1): it
    has no lever on ψ, and its generalised force is [0, u·F] (conventions §2).
    """
    return point_jacobian(psi, torch.zeros_like(psi), 1.0)


def tip_velocity(
    psi: Tensor, r: Tensor, psi_dot: Tensor, r_dot: Tensor, dipper_length: Scalar
) -> Tensor:
    """Tip velocity ṗ = ṙ u(ψ) + (r + L_d) ψ̇ n(ψ) (time derivative of p = (r + L_d) u).

    Args:
        psi: ψ (rad); r: r (m); psi_dot: ψ̇ (rad/s); r_dot: ṙ (m/s); all ``(...)``.
        dipper_length: L_d (m).

    Returns:
        ṗ (m/s), ``(..., 2)``.
    """
    u = handle_direction(psi)
    n = handle_normal(psi)
    return r_dot.unsqueeze(-1) * u + ((r + dipper_length) * psi_dot).unsqueeze(-1) * n


def velocity_frame(v: Tensor, eps: float = VELOCITY_EPS) -> VelocityFrame:
    """Unit tip velocity and its normal (conventions §2).

    v̂ = v / √(|v|² + ε²) (a smooth unit vector: exact to O(ε²/|v|²) while moving, → 0 at rest,
    differentiable everywhere), n̂ = v̂ rotated by +90° = (−v̂_y, v̂_x): it points away from the
    bank while the tip climbs the face.

    Args:
        v: tip velocity (m/s), ``(..., 2)``.
        eps: ε (m/s), regulariser; keep it far below the digging speeds.

    Returns:
        :class:`VelocityFrame` (dimensionless, ``(..., 2)`` each).
    """
    norm = torch.sqrt((v * v).sum(dim=-1, keepdim=True) + eps * eps)
    v_hat = v / norm
    n_hat = torch.stack([-v_hat[..., 1], v_hat[..., 0]], dim=-1)
    return VelocityFrame(v_hat=v_hat, n_hat=n_hat)


def _sheave(sheave_x: Scalar, sheave_y: Scalar, like: Tensor) -> Tensor:
    sx = torch.as_tensor(sheave_x, dtype=like.dtype, device=like.device)
    sy = torch.as_tensor(sheave_y, dtype=like.dtype, device=like.device)
    return stack_pair(sx, sy)


def rope_direction(psi: Tensor, r: Tensor, sheave_x: Scalar, sheave_y: Scalar) -> Tensor:
    """Unit direction of the hoist rope at the bail point, e = (S − P_b)/|S − P_b| (conventions §2).

    Args:
        psi: ψ (rad), ``(...)``.
        r: r (m), ``(...)``.
        sheave_x, sheave_y: boom-point sheave S relative to O (m).

    Returns:
        e, ``(..., 2)``, dimensionless; the hoist tension acts on the dipper as F_r e.
    """
    d = _sheave(sheave_x, sheave_y, psi) - bail_point(psi, r)
    return d / torch.linalg.vector_norm(d, dim=-1, keepdim=True)


def rope_angle(psi: Tensor, r: Tensor, sheave_x: Scalar, sheave_y: Scalar) -> Tensor:
    """Rope angle ϑ of the paper's Eq. 17 (rad): the angle from −u (the handle, looking back
    from the bail point toward O) to the rope e, signed positive toward +n.

    ϑ = atan2(n·e, −u·e), so that the hoist's generalised force is exactly Eq. 17's
    [F_r r sin ϑ, −F_r cos ϑ]. |sin ϑ| → 0 where the rope is parallel to the handle: there the
    hoist cannot act on ψ and the motor-force inversion is singular.

    Args:
        psi: ψ (rad); r: r (m); both ``(...)``.
        sheave_x, sheave_y: S relative to O (m).

    Returns:
        ϑ (rad), ``(...)``, in (−π, π].
    """
    e = rope_direction(psi, r, sheave_x, sheave_y)
    u = handle_direction(psi)
    n = handle_normal(psi)
    return torch.atan2((n * e).sum(-1), -(u * e).sum(-1))


def point_generalized_force(psi: Tensor, s: Tensor, ds_dr: Scalar, force: Tensor) -> Tensor:
    """Generalised force of a point force F applied at p_s = s u(ψ) (conventions §2).

    Virtual work δW = F·δp_s = F·(s n δψ + (∂s/∂r) u δr), hence
    Q = [s (n·F), (∂s/∂r)(u·F)] (Q_ψ in N·m, Q_r in N).

    Args:
        psi: ψ (rad), ``(...)``.
        s: distance of the point of action from O along u (m), ``(...)``.
        ds_dr: ∂s/∂r (dimensionless), scalar or ``(...)``.
        force: F (N), ``(..., 2)``.

    Returns:
        Q, ``(..., 2)`` ordered [Q_ψ (N·m), Q_r (N)].
    """
    u = handle_direction(psi)
    n = handle_normal(psi)
    q_psi = s * (n * force).sum(-1)
    q_r = torch.as_tensor(ds_dr, dtype=force.dtype, device=force.device) * (u * force).sum(-1)
    return stack_pair(q_psi, q_r)

"""Rigid-body dynamics of the 2-DOF shovel front end with a growing load (conventions §2, Eq. 17).

One module (over 400 lines): T, V, H, C, g and the force projections are one derivation on one
model and frame, each function the next line of it.

Model (conventions §2): the handle is a uniform rod of mass m_b (kg) and length L_b (m) spanning
[r − L_b, r] along u(ψ); the dipper with its load is a uniform rod of mass m_d = m_0 + m_t (kg)
and length L_d (m) spanning [r, r + L_d]. Gravity (0, −g), g in m/s². Joint vector
q = [ψ (rad), r (m)], q̇ = [ψ̇ (rad/s), ṙ (m/s)], q̈ = [ψ̈ (rad/s²), r̈ (m/s²)].

    T = ½ [(m_b + m_d) ṙ² + I_O(r) ψ̇²]                                           (J)
    I_O = m_b (r² − L_b r + L_b²/3) + m_d (r² + L_d r + L_d²/3)                   (kg·m²)
    I_O′ = ∂I_O/∂r = 2 (m_b + m_d) r − (m_b L_b − m_d L_d)  (erratum 4 fixed)     (kg·m)
    V = −g cos ψ [m_b (r − L_b/2) + m_d (r + L_d/2)]                               (J)

Lagrange with a growing load (material joins the dipper at rest), conventions §2:

    Q = d/dt(∂T/∂q̇) − ∂T/∂q + ∂V/∂q = M q̈ + c(q, q̇) + g(q) + ṁ_d (∂M/∂m_d) q̇

with M = diag(I_O, m_b + m_d) (diagonal: the cross term of T vanishes because ṗ·ṗ of a point on
the handle axis is ṙ² + s² ψ̇²), c = [I_O′ ṙ ψ̇, −½ I_O′ ψ̇²], g = ∂V/∂q =
[g sin ψ (m_b (r − L_b/2) + m_d (r + L_d/2)), −(m_b + m_d) g cos ψ] and
∂M/∂m_d = diag(r² + L_d r + L_d²/3, 1). Q is [Q_ψ (N·m), Q_r (N)].

External forces (conventions §2, erratum 5): hoist tension F_r along the rope e at the bail point
(s = r, ∂s/∂r = 1); crowd F_h along +u through O (Q = [0, F_h]); resistance
F_res = −F_t v̂ + F_n n̂ at the tip (s = r + L_d, ∂s/∂r = 1).

All functions broadcast over leading dims, work in float32/float64 and are differentiable.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import Tensor

from hpinn.physics._tensor import numpy_path, stack_pair
from hpinn.physics.config import ShovelConfig
from hpinn.physics.kinematics import (
    VELOCITY_EPS,
    handle_direction,
    handle_normal,
    point_generalized_force,
    rope_direction,
    tip_velocity,
    velocity_frame,
)

__all__ = [
    "MotionTerms",
    "MotorForces",
    "RigidBodyTerms",
    "ShovelMasses",
    "SingularConfigurationError",
    "coriolis",
    "gravity_torque",
    "inertia_about_o",
    "inertia_derivative",
    "inverse_dynamics",
    "kinetic_energy",
    "load_gain_force",
    "mass_matrix",
    "mass_matrix_load_derivative",
    "motion_terms",
    "motor_forces_from_generalized",
    "motor_forces_from_motion",
    "motor_generalized_force",
    "potential_energy",
    "resistance_generalized_force",
    "rigid_body_terms",
]

Scalar = float | Tensor


class SingularConfigurationError(ValueError):
    """The hoist force is undefined at a configuration (the rope parallel to the handle, or
    r = 0). ``index`` is the first offending position in the batch shape, e.g.
    ``(window, step)`` for ``(B, T)`` inputs."""

    def __init__(self, index: tuple[int, ...], message: str) -> None:
        super().__init__(message)
        self.index = index


@dataclass(frozen=True)
class ShovelMasses:
    """Inertial parameters of the two bodies (conventions §2).

    Attributes:
        handle_mass: m_b (kg).
        handle_length: L_b (m).
        dipper_mass: m_d = m_0 + m_t, total mass of dipper and load (kg); a float or a tensor
            that broadcasts with the joint tensors' leading dims (e.g. ``(B, T)``).
        dipper_length: L_d (m).
        gravity: g (m/s²).
    """

    handle_mass: Scalar
    handle_length: Scalar
    dipper_mass: Scalar
    dipper_length: Scalar
    gravity: Scalar = 9.81

    @classmethod
    def from_config(cls, shovel: ShovelConfig, loaded_mass: Scalar = 0.0) -> ShovelMasses:
        """Masses of ``shovel`` carrying ``loaded_mass`` m_t (kg): m_d = m_0 + m_t."""
        return cls(
            handle_mass=shovel.handle_mass,
            handle_length=shovel.handle_length,
            dipper_mass=shovel.dipper_mass + loaded_mass,
            dipper_length=shovel.dipper_length,
            gravity=shovel.gravity,
        )


class MotorForces(NamedTuple):
    """Hoist-rope tension ``hoist`` (F_r, N) and crowd force ``crowd`` (F_h, N), ``(...)``."""

    hoist: Tensor
    crowd: Tensor


def _split(q: Tensor) -> tuple[Tensor, Tensor]:
    return q[..., 0], q[..., 1]


def inertia_about_o(r: Tensor, m_b: Scalar, L_b: Scalar, m_d: Scalar, L_d: Scalar) -> Tensor:
    """Moment of inertia about O (conventions §2).

    I_O = m_b (r² − L_b r + L_b²/3) + m_d (r² + L_d r + L_d²/3)

    Args:
        r: handle extension (m); m_b, m_d: handle and dipper(+load) masses (kg);
        L_b, L_d: handle and dipper lengths (m).

    Returns:
        I_O (kg·m²), broadcast shape.
    """
    return m_b * (r * r - L_b * r + L_b * L_b / 3.0) + m_d * (r * r + L_d * r + L_d * L_d / 3.0)


def inertia_derivative(r: Tensor, m_b: Scalar, L_b: Scalar, m_d: Scalar, L_d: Scalar) -> Tensor:
    """I_O′ = ∂I_O/∂r = 2(m_b + m_d) r − (m_b L_b − m_d L_d) (kg·m); Eq. 17 with erratum 4."""
    return 2.0 * (m_b + m_d) * r - (m_b * L_b - m_d * L_d)


def mass_matrix(r: Tensor, m_b: Scalar, L_b: Scalar, m_d: Scalar, L_d: Scalar) -> Tensor:
    """Mass matrix M(q) = diag(I_O(r), m_b + m_d) (conventions §2).

    Args:
        r: handle extension (m), ``(...)``; masses in kg, lengths in m.

    Returns:
        M, ``(..., 2, 2)``: M_ψψ in kg·m², M_rr in kg, off-diagonals 0.
    """
    i_o = inertia_about_o(r, m_b, L_b, m_d, L_d)
    m = torch.zeros_like(i_o) + (m_b + m_d)
    zero = torch.zeros_like(i_o)
    return torch.stack([torch.stack([i_o, zero], -1), torch.stack([zero, m], -1)], -2)


def mass_matrix_load_derivative(r: Tensor, L_d: Scalar) -> Tensor:
    """∂M/∂m_d = diag(r² + L_d r + L_d²/3, 1), ``(..., 2, 2)`` (m², 1): the load's share of M."""
    a = r * r + L_d * r + L_d * L_d / 3.0
    zero = torch.zeros_like(a)
    return torch.stack([torch.stack([a, zero], -1), torch.stack([zero, zero + 1.0], -1)], -2)


def coriolis(q: Tensor, qd: Tensor, masses: ShovelMasses) -> Tensor:
    """Coriolis and centripetal term c(q, q̇) = [I_O′ ṙ ψ̇, −½ I_O′ ψ̇²] (conventions §2, Eq. 17).

    Equals Ṁ q̇ − ½ ∂(q̇ᵀ M q̇)/∂q at constant load.

    Args:
        q: ``(..., 2)`` [ψ (rad), r (m)]; qd: ``(..., 2)`` [ψ̇ (rad/s), ṙ (m/s)].

    Returns:
        c, ``(..., 2)`` [N·m, N].
    """
    _, r = _split(q)
    psi_dot, r_dot = _split(qd)
    m = masses
    di = inertia_derivative(r, m.handle_mass, m.handle_length, m.dipper_mass, m.dipper_length)
    return torch.stack([di * r_dot * psi_dot, -0.5 * di * psi_dot * psi_dot], dim=-1)


def gravity_torque(q: Tensor, masses: ShovelMasses) -> Tensor:
    """Gravity term g(q) = ∂V/∂q (conventions §2).

    g = [g sin ψ (m_b (r − L_b/2) + m_d (r + L_d/2)), −(m_b + m_d) g cos ψ].

    Args:
        q: ``(..., 2)`` [ψ (rad), r (m)].

    Returns:
        ``(..., 2)`` [N·m, N].
    """
    psi, r = _split(q)
    m = masses
    moment = m.handle_mass * (r - m.handle_length / 2.0) + m.dipper_mass * (
        r + m.dipper_length / 2.0
    )
    g_psi = m.gravity * torch.sin(psi) * moment
    g_r = -(m.handle_mass + m.dipper_mass) * m.gravity * torch.cos(psi)
    return stack_pair(g_psi, g_r)


def kinetic_energy(q: Tensor, qd: Tensor, masses: ShovelMasses) -> Tensor:
    """T = ½ [(m_b + m_d) ṙ² + I_O(r) ψ̇²] (J) (conventions §2); ``(...)``."""
    _, r = _split(q)
    psi_dot, r_dot = _split(qd)
    m = masses
    i_o = inertia_about_o(r, m.handle_mass, m.handle_length, m.dipper_mass, m.dipper_length)
    return 0.5 * ((m.handle_mass + m.dipper_mass) * r_dot * r_dot + i_o * psi_dot * psi_dot)


def potential_energy(q: Tensor, masses: ShovelMasses) -> Tensor:
    """V = −g cos ψ [m_b (r − L_b/2) + m_d (r + L_d/2)] (J), zero at the height of O
    (conventions §2)."""
    psi, r = _split(q)
    m = masses
    moment = m.handle_mass * (r - m.handle_length / 2.0) + m.dipper_mass * (
        r + m.dipper_length / 2.0
    )
    return -m.gravity * torch.cos(psi) * moment


def load_gain_force(q: Tensor, qd: Tensor, masses: ShovelMasses, m_d_dot: Scalar) -> Tensor:
    """Growing-load term of d/dt(∂T/∂q̇): ṁ_d (∂M/∂m_d) q̇ = ṁ_d [(r² + L_d r + L_d²/3) ψ̇, ṙ].

    Args:
        q, qd: ``(..., 2)`` joint positions and velocities; m_d_dot: ṁ_d = ṁ_t (kg/s).

    Returns:
        ``(..., 2)`` [N·m, N].
    """
    _, r = _split(q)
    psi_dot, r_dot = _split(qd)
    L_d = masses.dipper_length
    a = r * r + L_d * r + L_d * L_d / 3.0
    q_psi = m_d_dot * a * psi_dot
    q_r = m_d_dot * r_dot
    return stack_pair(q_psi, q_r)


def inverse_dynamics(
    q: Tensor, qd: Tensor, qdd: Tensor, masses: ShovelMasses, m_d_dot: Scalar | None = None
) -> Tensor:
    """Generalised force required by a motion (conventions §2, Eq. 17 with errata 4-5).

    Q = M(q) q̈ + c(q, q̇) + g(q) + ṁ_d (∂M/∂m_d) q̇, i.e. d/dt(∂T/∂q̇) − ∂T/∂q + ∂V/∂q with the
    total derivative including the load growth ṁ_d (material joins the dipper at rest).
    Q is the sum of all external generalised forces: motors plus resistance.

    Args:
        q: ``(..., 2)`` [ψ (rad), r (m)]; qd: [ψ̇ (rad/s), ṙ (m/s)]; qdd: [ψ̈ (rad/s²), r̈ (m/s²)].
        masses: :class:`ShovelMasses` with m_d = m_0 + m_t (kg).
        m_d_dot: ṁ_t (kg/s); None or 0 for a constant load.

    Returns:
        Q, ``(..., 2)`` [Q_ψ (N·m), Q_r (N)].
    """
    _, r = _split(q)
    psi_ddot, r_ddot = _split(qdd)
    m = masses
    i_o = inertia_about_o(r, m.handle_mass, m.handle_length, m.dipper_mass, m.dipper_length)
    inertial = stack_pair(i_o * psi_ddot, (m.handle_mass + m.dipper_mass) * r_ddot)
    out = inertial + coriolis(q, qd, masses) + gravity_torque(q, masses)
    if m_d_dot is not None:
        out = out + load_gain_force(q, qd, masses, m_d_dot)
    return out


class RigidBodyTerms(NamedTuple):
    """Q, M, T and V of one motion (:func:`rigid_body_terms`), SI units.

    Attributes:
        generalized_force: ``(..., 2)`` Q [N·m, N]. mass_matrix: ``(..., 2, 2)`` M.
        kinetic_energy: ``(...)`` T (J). potential_energy: ``(...)`` V (J).
    """

    generalized_force: Tensor
    mass_matrix: Tensor
    kinetic_energy: Tensor
    potential_energy: Tensor


def rigid_body_terms(
    q: Tensor, qd: Tensor, qdd: Tensor, masses: ShovelMasses, m_d_dot: Scalar | None = None
) -> RigidBodyTerms:
    """:func:`inverse_dynamics`, :func:`mass_matrix`, :func:`kinetic_energy` and
    :func:`potential_energy` of one motion in one pass, sharing I_O, I_O′ and the moment
    (the same equations, each intermediate computed once):

        I_O = m_b (r² − L_b r + L_b²/3) + m_d (r² + L_d r + L_d²/3),  m = m_b + m_d
        I_O′ = 2 m r − (m_b L_b − m_d L_d),  μ = m_b (r − L_b/2) + m_d (r + L_d/2)
        Q_ψ = I_O ψ̈ + I_O′ ṙ ψ̇ + g μ sin ψ + ṁ_d (r² + L_d r + L_d²/3) ψ̇
        Q_r = m r̈ − ½ I_O′ ψ̇² − m g cos ψ + ṁ_d ṙ
        M = diag(I_O, m),  T = ½ (m ṙ² + I_O ψ̇²),  V = −g μ cos ψ

    Args:
        q, qd, qdd: ``(..., 2)`` [ψ (rad), r (m)] and their first and second time derivatives.
        masses: :class:`ShovelMasses` (m_d may be a tensor broadcasting with ``q[..., 0]``).
        m_d_dot: ṁ_t (kg/s), None for a constant load.
    """
    psi, r = _split(q)
    psi_dot, r_dot = _split(qd)
    psi_ddot, r_ddot = _split(qdd)
    m_b, L_b, m_d, L_d, g = (masses.handle_mass, masses.handle_length, masses.dipper_mass,
                             masses.dipper_length, masses.gravity)  # fmt: skip
    load_share = r * (r + L_d) + L_d * L_d / 3.0  # ∂I_O/∂m_d = r² + L_d r + L_d²/3
    i_o = m_b * (r * (r - L_b) + L_b * L_b / 3.0) + m_d * load_share
    total = m_b + m_d
    di = 2.0 * total * r - (m_b * L_b - m_d * L_d)
    moment = m_b * (r - L_b / 2.0) + m_d * (r + L_d / 2.0)
    sin_psi, cos_psi = torch.sin(psi), torch.cos(psi)
    psi_dot_sq = psi_dot * psi_dot
    q_psi = i_o * psi_ddot + di * r_dot * psi_dot + g * sin_psi * moment
    q_r = total * r_ddot - 0.5 * di * psi_dot_sq - total * g * cos_psi
    if m_d_dot is not None:
        q_psi = q_psi + m_d_dot * load_share * psi_dot
        q_r = q_r + m_d_dot * r_dot
    zero = torch.zeros_like(i_o)
    m_rr = total + zero  # a tensor of the batch shape even for a float m_d
    mass = torch.stack([i_o, zero, zero, m_rr], dim=-1).view(*i_o.shape, 2, 2)
    kinetic = 0.5 * (m_rr * r_dot * r_dot + i_o * psi_dot_sq)
    potential = -g * cos_psi * moment
    return RigidBodyTerms(stack_pair(q_psi, q_r), mass, kinetic, potential)


def resistance_generalized_force(
    q: Tensor,
    qd: Tensor,
    tangential: Tensor,
    normal: Tensor,
    dipper_length: Scalar,
    eps: float = VELOCITY_EPS,
) -> Tensor:
    """Generalised force of the digging resistance F_res = −F_t v̂ + F_n n̂ at the tip
    (conventions §2).

    v̂ is the unit tip velocity, n̂ = v̂ rotated +90°
    (:func:`~hpinn.physics.kinematics.velocity_frame`); the point of action is the tip,
    s = r + L_d, ∂s/∂r = 1, so
    Q_res = [(r + L_d) n·F_res, u·F_res]. Its power Q_res·q̇ = −F_t |v| (F_n does no work).

    Args:
        q, qd: ``(..., 2)`` joint positions and velocities.
        tangential: F_t (N), ``(...)``, ≥ 0 opposes the motion.
        normal: F_n (N), ``(...)``.
        dipper_length: L_d (m).
        eps: velocity regulariser of v̂ (m/s).

    Returns:
        ``(..., 2)`` [N·m, N].
    """
    psi, r = _split(q)
    psi_dot, r_dot = _split(qd)
    v = tip_velocity(psi, r, psi_dot, r_dot, dipper_length)
    frame = velocity_frame(v, eps)
    force = -tangential.unsqueeze(-1) * frame.v_hat + normal.unsqueeze(-1) * frame.n_hat
    return point_generalized_force(psi, r + dipper_length, 1.0, force)


def motor_generalized_force(
    q: Tensor, hoist: Tensor, crowd: Tensor, sheave: tuple[Scalar, Scalar]
) -> Tensor:
    """Generalised force of the hoist and crowd motors (conventions §2).

    Hoist tension F_r acts along e = (S − P_b)/|S − P_b| at the bail point (s = r, ∂s/∂r = 1);
    crowd F_h acts along +u through O (s = 0, ∂s/∂r = 1):

        Q_M = [r (n·e) F_r, (u·e) F_r + F_h] = [F_r r sin ϑ, F_h − F_r cos ϑ]   (Eq. 17)

    Args:
        q: ``(..., 2)`` [ψ (rad), r (m)].
        hoist: F_r (N), ``(...)``; crowd: F_h (N), ``(...)``.
        sheave: (S_x, S_y), the boom-point sheave relative to O (m).

    Returns:
        Q_M, ``(..., 2)`` [N·m, N].
    """
    psi, r = _split(q)
    e = rope_direction(psi, r, sheave[0], sheave[1])
    q_hoist = point_generalized_force(psi, r, 1.0, hoist.unsqueeze(-1) * e)
    u = handle_direction(psi)
    q_crowd = point_generalized_force(psi, torch.zeros_like(r), 1.0, crowd.unsqueeze(-1) * u)
    return q_hoist + q_crowd


def motor_forces_from_generalized(
    q: Tensor,
    q_motor: Tensor,
    sheave: tuple[Scalar, Scalar],
    *,
    min_sin_rope_angle: float = 1e-6,
) -> MotorForces:
    """Invert :func:`motor_generalized_force`: hoist and crowd from Q_M (a 2×2 triangular solve).

    F_r = Q_M,ψ / (r n·e),  F_h = Q_M,r − (u·e) F_r.

    Args:
        q: ``(..., 2)`` [ψ (rad), r (m)].
        q_motor: Q_M = Q − Q_res, ``(..., 2)`` [N·m, N].
        sheave: (S_x, S_y) relative to O (m).
        min_sin_rope_angle: smallest admissible |r n·e| / |r| = |sin ϑ| (dimensionless).

    Returns:
        :class:`MotorForces` (N).

    Raises:
        ValueError: where the rope is (nearly) parallel to the handle (|sin ϑ| below
            ``min_sin_rope_angle``) or r = 0: the hoist then has no lever on ψ and F_r is
            undefined. Keep the motion away from that configuration.
    """
    psi, r = _split(q)
    e = rope_direction(psi, r, sheave[0], sheave[1])
    sin_theta = (handle_normal(psi) * e).sum(-1)
    cos_part = (handle_direction(psi) * e).sum(-1)
    lever = r * sin_theta
    bad = (sin_theta.abs() < min_sin_rope_angle) | (r == 0)
    if bool(bad.any()):
        index = tuple(int(i) for i in torch.nonzero(bad)[0].tolist())
        raise SingularConfigurationError(
            index,
            "motor_forces_from_generalized: the hoist rope is parallel to the handle (|sin ϑ| < "
            f"min_sin_rope_angle={min_sin_rope_angle:g}) or r = 0 at index {index} "
            f"(psi={float(psi[index]):.6g} rad, r={float(r[index]):.6g} m): the hoist force "
            "is undefined there; keep the motion away from the line O-S",
        )
    hoist = q_motor[..., 0] / lever
    crowd = q_motor[..., 1] - cos_part * hoist
    return MotorForces(hoist=hoist, crowd=crowd)


def motor_forces_from_motion(
    q: Tensor,
    qd: Tensor,
    qdd: Tensor,
    masses: ShovelMasses,
    sheave: tuple[Scalar, Scalar],
    tangential: Tensor,
    normal: Tensor,
    m_d_dot: Scalar | None = None,
    *,
    eps: float = VELOCITY_EPS,
) -> MotorForces:
    """Hoist and crowd forces that produce a motion against a resistance (Eq. 17, conventions §2).

    Q_M = inverse_dynamics(q, q̇, q̈) − Q_res(F_t, F_n), then the 2×2 solve of
    :func:`motor_forces_from_generalized`.

    Args:
        q, qd, qdd: ``(..., 2)`` joint positions, velocities, accelerations (SI).
        masses: :class:`ShovelMasses` (m_d may vary along the leading dims).
        sheave: (S_x, S_y) relative to O (m).
        tangential, normal: F_t, F_n (N), ``(...)``.
        m_d_dot: ṁ_t (kg/s), None for a constant load.
        eps: velocity regulariser of v̂ (m/s).

    Returns:
        :class:`MotorForces` (N).
    """
    total = inverse_dynamics(q, qd, qdd, masses, m_d_dot)
    q_res = resistance_generalized_force(q, qd, tangential, normal, masses.dipper_length, eps)
    return motor_forces_from_generalized(q, total - q_res, sheave)


class MotionTerms(NamedTuple):
    """What the rigid body, the resistance and the motors contribute for one motion, as affine
    functions of the load m_t (kg), its rate ṁ_t (kg/s) and the resistance F_t, F_n (N)
    (:func:`motion_terms`). SI units, ``(...)`` or ``(..., 2)`` [ψ, r] each.

    Attributes:
        force: Q of the empty dipper (m_t = ṁ_t = 0) [N·m, N].
        force_per_mass: ∂Q/∂m_t [N·m/kg, N/kg]. force_per_rate: ∂Q/∂ṁ_t [N·m·s/kg, N·s/kg].
        inertia: I_O of the empty dipper (kg·m²). load_share: ∂I_O/∂m_t (m²).
        total_mass: m_b + m_0 of the empty front end (kg), so that M = diag(I_O, m_b + m_0 + m_t).
        kinetic_energy, kinetic_per_mass: T at m_t = 0 (J) and ∂T/∂m_t (J/kg).
        potential_energy, potential_per_mass: V at m_t = 0 (J) and ∂V/∂m_t (J/kg).
        speed: |ṗ|, the tip speed (m/s).
        tangential_force, normal_force: Q_res of a unit F_t and a unit F_n [m, 1]
            (Q_res = F_t · tangential_force + F_n · normal_force).
        lever: r sin ϑ = r (n·e), the hoist rope's lever on ψ (m).
        rope_cos: u·e, the rope's share along the handle (dimensionless).
    """

    force: Tensor
    force_per_mass: Tensor
    force_per_rate: Tensor
    inertia: Tensor
    load_share: Tensor
    total_mass: float
    kinetic_energy: Tensor
    kinetic_per_mass: Tensor
    potential_energy: Tensor
    potential_per_mass: Tensor
    speed: Tensor
    tangential_force: Tensor
    normal_force: Tensor
    lever: Tensor
    rope_cos: Tensor

    def select(self, index: Tensor | slice | list[int]) -> MotionTerms:
        """The terms of the rows ``index`` of the leading dimension."""
        values = [v if isinstance(v, float) else v[index] for v in self]
        return MotionTerms(*values)  # type: ignore[arg-type]

    def arrays(self, names: tuple[str, ...]) -> Any:
        """A ``MotionTerms`` whose fields ``names`` are NumPy views of these CPU tensors (no
        copy; the others as they are; typed ``Any``), for the NumPy paths of short windows:
        :meth:`generalized_force`, :meth:`resistance_force` and :meth:`motor_forces` then take
        and return arrays (given the fields they read)."""
        views: dict[str, Any] = {}
        for name in names:
            v = getattr(self, name)
            views[name] = (
                v if isinstance(v, float) else (v.detach() if v.requires_grad else v).numpy()
            )
        return self._replace(**views)

    def generalized_force(self, loaded_mass: Tensor, mass_rate: Tensor) -> Tensor:
        """Q = force + m_t force_per_mass + ṁ_t force_per_rate, ``(..., 2)`` [N·m, N]."""
        m, rate = loaded_mass[..., None], mass_rate[..., None]
        return self.force + m * self.force_per_mass + rate * self.force_per_rate

    def resistance_force(self, tangential: Tensor, normal: Tensor) -> Tensor:
        """Q_res = F_t tangential_force + F_n normal_force, ``(..., 2)`` [N·m, N]."""
        return tangential[..., None] * self.tangential_force + normal[..., None] * self.normal_force

    def motor_forces(self, q_motor: Tensor) -> MotorForces:
        """F_r = Q_M,ψ / (r n·e), F_h = Q_M,r − (u·e) F_r (:func:`motor_forces_from_generalized`
        without its singularity check; see :func:`motion_terms`)."""
        hoist = q_motor[..., 0] / self.lever
        return MotorForces(hoist=hoist, crowd=q_motor[..., 1] - self.rope_cos * hoist)

    def motor_generalized_force(self, hoist: Tensor, crowd: Tensor) -> Tensor:
        """Q_M = [F_r r sin ϑ, F_r (u·e) + F_h] (:func:`motor_generalized_force`), ``(..., 2)``."""
        return torch.stack([hoist * self.lever, hoist * self.rope_cos + crowd], dim=-1)


class _Ops(NamedTuple):
    """The elementary operations of :func:`motion_terms`, on torch tensors or NumPy arrays."""

    sin: Callable[[Any], Any]
    cos: Callable[[Any], Any]
    rsqrt: Callable[[Any], Any]
    pair: Callable[[Any, Any], Any]  # stacked on a new last dimension
    norm: Callable[[Any, Any], Any]  # √(a² + b²)
    first: Callable[[Any], tuple[int, ...]]  # index of the first True
    terms: Callable[..., MotionTerms]  # MotionTerms of torch tensors


def _numpy_terms(**fields: Any) -> MotionTerms:
    """:class:`MotionTerms` of NumPy arrays as tensors (shared memory, no copy)."""
    tensors: dict[str, Any] = {
        k: v if isinstance(v, float) else torch.from_numpy(np.asarray(v)) for k, v in fields.items()
    }
    return MotionTerms(**tensors)


_TORCH_OPS = _Ops(
    sin=torch.sin,
    cos=torch.cos,
    rsqrt=torch.rsqrt,
    pair=lambda a, b: torch.stack([a, b], dim=-1),
    norm=lambda a, b: torch.linalg.vector_norm(torch.stack([a, b], dim=-1), dim=-1),
    first=lambda bad: tuple(int(i) for i in torch.nonzero(bad)[0].tolist()),
    terms=MotionTerms,
)


def _numpy_pair(a: Any, b: Any) -> Any:
    """``np.stack([a, b], axis=-1)``, a third of its cost for two arrays of one shape and dtype."""
    if a.shape != b.shape or a.dtype != b.dtype:
        return np.stack([a, b], axis=-1)
    out = np.empty((*a.shape, 2), dtype=a.dtype)
    out[..., 0], out[..., 1] = a, b
    return out


_NUMPY_OPS = _Ops(
    sin=np.sin,
    cos=np.cos,
    rsqrt=lambda x: 1.0 / np.sqrt(x),
    pair=_numpy_pair,
    norm=lambda a, b: np.sqrt(a * a + b * b),
    first=lambda bad: tuple(int(i) for i in np.argwhere(bad)[0]),
    terms=_numpy_terms,
)


def motion_terms(
    q: Tensor,
    qd: Tensor,
    qdd: Tensor,
    masses: ShovelMasses,
    sheave: tuple[float, float],
    *,
    eps: float = VELOCITY_EPS,
    min_sin_rope_angle: float = 1e-6,
) -> MotionTerms:
    """Every term of the growing-load dynamics, the resistance and the motor inversion that
    depends on the motion alone (conventions §2), written in the handle frame (u, n) so that
    ψ enters only through sin ψ and cos ψ, each computed once.

    With m_d = m_0 + m_t (``masses.dipper_mass`` is m_0, a float), s = r² + L_d r + L_d²/3 and
    m = m_b + m_0, :func:`rigid_body_terms` is affine in m_t and ṁ_t:

        I_O = m_b (r² − L_b r + L_b²/3) + m_0 s + m_t s
        I_O′ = 2 m r − (m_b L_b − m_0 L_d) + m_t (2r + L_d),  μ = m_b (r − L_b/2) + m_d (r + L_d/2)
        Q_ψ = I_O ψ̈ + I_O′ ṙ ψ̇ + g μ sin ψ + ṁ_t s ψ̇
        Q_r = (m + m_t) r̈ − ½ I_O′ ψ̇² − (m + m_t) g cos ψ + ṁ_t ṙ
        ∂Q/∂m_t = [s ψ̈ + (2r + L_d) ṙ ψ̇ + g (r + L_d/2) sin ψ,  r̈ − ½ (2r + L_d) ψ̇² − g cos ψ]
        ∂Q/∂ṁ_t = [s ψ̇, ṙ],   ∂T/∂m_t = ½ (ṙ² + s ψ̇²),   ∂V/∂m_t = −g cos ψ (r + L_d/2)

    The tip velocity is ṗ = ṙ u + w n with w = (r + L_d) ψ̇ (:func:`tip_velocity`), so with
    N = √(ṙ² + w² + ε²), v̂ = (ṙ u + w n)/N and n̂ = v̂ rotated +90° = (ṙ n − w u)/N, the
    resistance F_res = −F_t v̂ + F_n n̂ at the tip has (:func:`resistance_generalized_force`)

        Q_res = F_t [−(r + L_d) w, −ṙ]/N + F_n [(r + L_d) ṙ, −w]/N.

    The rope from the bail point r u to the sheave S: d = S − r u has d·u = S·u − r and
    d·n = S·n, so with |d| = √((d·u)² + (d·n)²), r sin ϑ = r (d·n)/|d| and u·e = (d·u)/|d|
    (:func:`motor_forces_from_generalized` and :func:`motor_generalized_force`).

    Args:
        q, qd, qdd: ``(..., 2)`` [ψ (rad), r (m)] and their time derivatives.
        masses: :class:`ShovelMasses` of the EMPTY dipper (float m_d = m_0, kg).
        sheave: (S_x, S_y), the boom-point sheave relative to O (m).
        eps: velocity regulariser ε of v̂ (m/s), :func:`velocity_frame`.
        min_sin_rope_angle: smallest admissible |sin ϑ| (see
            :func:`motor_forces_from_generalized`).

    Returns:
        :class:`MotionTerms`.

    Raises:
        SingularConfigurationError: the rope is (nearly) parallel to the handle or r = 0
            somewhere (the hoist force is undefined there).
    """
    ops = _NUMPY_OPS if numpy_path(q, qd, qdd) else _TORCH_OPS  # the same formulas either way
    if ops is _NUMPY_OPS:
        q, qd, qdd = q.numpy(), qd.numpy(), qdd.numpy()  # type: ignore[assignment]
    psi, r = q[..., 0], q[..., 1]
    psi_dot, r_dot = qd[..., 0], qd[..., 1]
    psi_ddot, r_ddot = qdd[..., 0], qdd[..., 1]
    m_b, L_b, m_0, L_d, g = (float(masses.handle_mass), float(masses.handle_length),
                             float(masses.dipper_mass), float(masses.dipper_length),
                             float(masses.gravity))  # fmt: skip
    total = m_b + m_0
    sin_psi, cos_psi = ops.sin(psi), ops.cos(psi)
    tip = r + L_d
    share = r * tip + L_d * L_d / 3.0  # ∂I_O/∂m_t
    inertia = m_b * (r * (r - L_b) + L_b * L_b / 3.0) + m_0 * share
    di_dm = r + tip  # ∂I_O′/∂m_t = 2r + L_d
    di = (2.0 * total) * r - (m_b * L_b - m_0 * L_d)
    arm = r + L_d / 2.0  # ∂μ/∂m_t
    moment = m_b * (r - L_b / 2.0) + m_0 * arm
    psi_dot_sq = psi_dot * psi_dot
    coupled = r_dot * psi_dot
    g_sin, g_cos = g * sin_psi, g * cos_psi
    force = ops.pair(
        inertia * psi_ddot + di * coupled + g_sin * moment,
        total * (r_ddot - g_cos) - 0.5 * di * psi_dot_sq,
    )
    per_mass = ops.pair(
        share * psi_ddot + di_dm * coupled + g_sin * arm,
        r_ddot - 0.5 * di_dm * psi_dot_sq - g_cos,
    )
    per_rate = ops.pair(share * psi_dot, r_dot)
    r_dot_sq = r_dot * r_dot
    kinetic = 0.5 * (total * r_dot_sq + inertia * psi_dot_sq)
    kinetic_per_mass = 0.5 * (r_dot_sq + share * psi_dot_sq)
    potential = -(g_cos * moment)
    potential_per_mass = -(g_cos * arm)
    w = tip * psi_dot  # ṗ·n
    # |ṗ| as a vector norm: its gradient at rest is 0 (a square root's would be infinite)
    speed = ops.norm(r_dot, w)
    inv_norm = ops.rsqrt(r_dot_sq + w * w + eps * eps)
    a, b = r_dot * inv_norm, w * inv_norm  # v̂·u, v̂·n
    tangential = ops.pair(-(tip * b), -a)
    normal = ops.pair(tip * a, -b)
    s_x, s_y = float(sheave[0]), float(sheave[1])
    along = s_x * sin_psi - s_y * cos_psi - r  # d·u
    across = s_x * cos_psi + s_y * sin_psi  # d·n
    inv_dist = ops.rsqrt(along * along + across * across)
    sin_theta = across * inv_dist
    bad = (abs(sin_theta) < min_sin_rope_angle) | (r == 0)
    if bool(bad.any()):
        index = ops.first(bad)
        raise SingularConfigurationError(
            index,
            "motion_terms: the hoist rope is parallel to the handle (|sin ϑ| < "
            f"min_sin_rope_angle={min_sin_rope_angle:g}) or r = 0 at index {index} "
            f"(psi={float(psi[index]):.6g} rad, r={float(r[index]):.6g} m): the hoist force "
            "is undefined there; keep the motion away from the line O-S",
        )
    return ops.terms(
        force=force,
        force_per_mass=per_mass,
        force_per_rate=per_rate,
        inertia=inertia,
        load_share=share,
        total_mass=total,
        kinetic_energy=kinetic,
        kinetic_per_mass=kinetic_per_mass,
        potential_energy=potential,
        potential_per_mass=potential_per_mass,
        speed=speed,
        tangential_force=tangential,
        normal_force=normal,
        lever=r * sin_theta,
        rope_cos=along * inv_dist,
    )

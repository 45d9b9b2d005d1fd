"""Power balance with a growing load (conventions §2; paper Eq. 12 corrected, erratum 7).

With E = T + V (J), Q the total external generalised force (motors plus resistance; N·m, N),
q̇ = [ψ̇ (rad/s), ṙ (m/s)] and m_d = m_0 + m_t the dipper mass growing at ṁ_t (kg/s) by material
that joins at rest:

    dE/dt = Q·q̇ − ½ ṁ_t q̇ᵀ (∂M/∂m_d) q̇ + ṁ_t ∂V/∂m_d                               (W)

∂M/∂m_d = diag(r² + L_d r + L_d²/3, 1) (m²; 1), ∂V/∂m_d = −g cos ψ (r + L_d/2) (J/kg).
Derivation: dot Q = d/dt(∂T/∂q̇) − ∂T/∂q + ∂V/∂q with q̇ and use Euler's theorem (T is
quadratic in q̇). The first ṁ_t term is the kinetic energy lost in the inelastic capture, the
second the potential energy the material brings with it. The paper's Eq. 12 (Ė = τ·q̇) is the
constant-load case. With the resistance split off, Q·q̇ = Q_M·q̇ − F_t |v|: F_n does no work.

dE/dt is taken from the sampled E with :func:`hpinn.physics.differentiate.differentiate`, as
the paper does; the residual is therefore zero up to the differentiator's O(Δt²) error.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from hpinn.physics.differentiate import differentiate
from hpinn.physics.dynamics import ShovelMasses, kinetic_energy, potential_energy

__all__ = ["PowerBalance", "load_gain_power", "mechanical_energy", "power_balance"]

Scalar = float | Tensor


class PowerBalance(NamedTuple):
    """Terms of the power balance, each ``(..., T)`` in W.

    Attributes:
        energy_rate: dE/dt of E = T + V, from the differentiator.
        applied_power: Q·q̇, power of the external generalised forces.
        load_power: −½ ṁ_t q̇ᵀ(∂M/∂m_d)q̇ + ṁ_t ∂V/∂m_d, the growing load's two terms.
        residual: energy_rate − applied_power − load_power (0 for a consistent motion).
    """

    energy_rate: Tensor
    applied_power: Tensor
    load_power: Tensor
    residual: Tensor


def mechanical_energy(q: Tensor, qd: Tensor, masses: ShovelMasses) -> Tensor:
    """E = T + V (J), ``(...)``, of conventions §2 (see :mod:`hpinn.physics.dynamics`)."""
    return kinetic_energy(q, qd, masses) + potential_energy(q, masses)


def load_gain_power(q: Tensor, qd: Tensor, masses: ShovelMasses, m_d_dot: Scalar) -> Tensor:
    """The growing load's power terms −½ ṁ_t q̇ᵀ(∂M/∂m_d)q̇ + ṁ_t ∂V/∂m_d (W) (conventions §2).

    = ṁ_t [−½ ((r² + L_d r + L_d²/3) ψ̇² + ṙ²) − g cos ψ (r + L_d/2)].

    Args:
        q: ``(..., 2)`` [ψ (rad), r (m)]; qd: ``(..., 2)`` [ψ̇ (rad/s), ṙ (m/s)].
        masses: :class:`~hpinn.physics.dynamics.ShovelMasses` (L_d in m, g in m/s²).
        m_d_dot: ṁ_t (kg/s), broadcasting with ``q[..., 0]``.

    Returns:
        ``(...)`` (W).
    """
    psi, r = q[..., 0], q[..., 1]
    psi_dot, r_dot = qd[..., 0], qd[..., 1]
    L_d = masses.dipper_length
    a = r * r + L_d * r + L_d * L_d / 3.0
    kinetic_share = 0.5 * (a * psi_dot * psi_dot + r_dot * r_dot)
    potential_share = -masses.gravity * torch.cos(psi) * (r + L_d / 2.0)
    return m_d_dot * (potential_share - kinetic_share)


def power_balance(
    q: Tensor,
    qd: Tensor,
    generalized_force: Tensor,
    masses: ShovelMasses,
    m_d_dot: Scalar,
    dt: float | Tensor,
    *,
    smooth_window: int | None = None,
    mask: Tensor | None = None,
) -> PowerBalance:
    """Residual of dE/dt = Q·q̇ − ½ ṁ_t q̇ᵀ(∂M/∂m_d)q̇ + ṁ_t ∂V/∂m_d on time series (conventions §2).

    Args:
        q: ``(..., T, 2)`` [ψ (rad), r (m)]; time along dim −2.
        qd: ``(..., T, 2)`` [ψ̇ (rad/s), ṙ (m/s)].
        generalized_force: Q, ``(..., T, 2)`` [N·m, N], all external forces (motors and
            resistance, e.g. ``inverse_dynamics`` or ``motor_generalized_force`` +
            ``resistance_generalized_force``).
        masses: :class:`~hpinn.physics.dynamics.ShovelMasses` with m_d ``(..., T)`` (kg).
        m_d_dot: ṁ_t (kg/s), ``(..., T)`` or a float (0 for a constant load).
        dt: Δt (s), a float or one per sequence, shape ``q.shape[:-2]``.
        smooth_window: optional Savitzky–Golay window of the differentiator (noisy data).
        mask: optional ``(..., T)`` bool, True on each sequence's real prefix; residual 0 on
            the padding.

    Returns:
        :class:`PowerBalance` (W), each ``(..., T)``.
    """
    energy = mechanical_energy(q, qd, masses)
    rate = differentiate(energy, dt, dim=energy.ndim - 1, smooth_window=smooth_window, mask=mask)
    applied = (generalized_force * qd).sum(dim=-1)
    load = load_gain_power(q, qd, masses, m_d_dot) + torch.zeros_like(applied)
    residual = rate - applied - load
    if mask is not None:
        residual = torch.where(mask, residual, torch.zeros_like(residual))
    return PowerBalance(energy_rate=rate, applied_power=applied, load_power=load, residual=residual)

"""The Euler–Lagrange equation for a learned mass matrix H and potential V (paper Eq. 8).

These are the structural equations of a Deep Lagrangian Network, written once for any number of
degrees of freedom ``n`` and shared by the feed-forward DeLaN and the extended (history-dependent)
DeLaN. The rigid-body equations of the shovel itself live in :mod:`hpinn.physics.dynamics`.

With T = ½ q̇ᵀ H q̇ and a potential V, Lagrange's equation gives the generalized force

    τ = H q̈ + c + g,   c = Ḣ q̇ − ½ [q̇ᵀ (∂H/∂q_k) q̇]_k,   g = ∂V/∂q          (paper Eq. 8)

(the paper's ``− ∂V/∂q`` is an extraction error: gravity enters as +∂V/∂q, conventions §2).
For a feed-forward DeLaN, H = H(q) and Ḣ = Σ_k (∂H/∂q_k) q̇_k. For the extended DeLaN, H also
depends on the digging history and Ḣ is the total time derivative taken from the time series
(erratum 6); then H q̈ + Ḣ q̇ = d/dt(H q̇) and τ is the growing-load form of conventions §2,
Q = d/dt(∂T/∂q̇) − ∂T/∂q + ∂V/∂q.

Units: for the shovel q = [ψ (rad), r (m)], H = [[kg·m², kg·m], [kg·m, kg]], V in J,
τ = [N·m, N]; the power q̇·τ is in W.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

__all__ = ["LagrangianTerms", "euler_lagrange", "quadratic_form", "time_derivative_of_mass"]


class LagrangianTerms(NamedTuple):
    """Named terms of the Euler–Lagrange equation, per sample.

    Attributes:
        tau: ``(..., n)`` generalized force τ = H q̈ + c + g.
        H: ``(..., n, n)`` mass matrix (symmetric positive definite).
        c: ``(..., n)`` Coriolis and centripetal force Ḣ q̇ − ½ ∂(q̇ᵀHq̇)/∂q.
        g: ``(..., n)`` conservative (gravity) force ∂V/∂q.
        T: ``(...)`` kinetic energy ½ q̇ᵀ H q̇ (J).
        V: ``(...)`` potential energy (J).
        dEdt: ``(...)`` power of the generalized force q̇·τ (W); equals d(T+V)/dt for a
            feed-forward DeLaN (no history dependence).
    """

    tau: Tensor
    H: Tensor
    c: Tensor
    g: Tensor
    T: Tensor
    V: Tensor
    dEdt: Tensor


def quadratic_form(matrix: Tensor, vector: Tensor) -> Tensor:
    """Return vᵀ A v for ``matrix`` ``(..., n, n)`` and ``vector`` ``(..., n)``."""
    return torch.einsum("...i,...ij,...j->...", vector, matrix, vector)


def time_derivative_of_mass(dH_dq: Tensor, qd: Tensor) -> Tensor:
    """Ḣ = Σ_k (∂H/∂q_k) q̇_k for a configuration-only mass matrix.

    Args:
        dH_dq: ``(..., n, n, n)`` with the last index k the coordinate differentiated.
        qd: ``(..., n)`` joint velocities.
    """
    return torch.einsum("...ijk,...k->...ij", dH_dq, qd)


def euler_lagrange(
    H: Tensor,
    dH_dq: Tensor,
    V: Tensor,
    dV_dq: Tensor,
    qd: Tensor,
    qdd: Tensor,
    H_dot: Tensor | None = None,
) -> LagrangianTerms:
    """Evaluate paper Eq. 8 for a learned H, V.

    Args:
        H: ``(..., n, n)`` mass matrix.
        dH_dq: ``(..., n, n, n)`` partial derivatives ∂H/∂q_k (last index k), at fixed history.
        V: ``(...)`` potential energy.
        dV_dq: ``(..., n)`` its gradient ∂V/∂q.
        qd: ``(..., n)`` velocities q̇.
        qdd: ``(..., n)`` accelerations q̈.
        H_dot: ``(..., n, n)`` total time derivative of H; defaults to Σ_k ∂H/∂q_k q̇_k
            (feed-forward DeLaN). The extended DeLaN passes the central difference of the H
            series (erratum 6).

    Returns:
        :class:`LagrangianTerms`.
    """
    if H_dot is None:
        H_dot = time_derivative_of_mass(dH_dq, qd)
    # ∂(q̇ᵀHq̇)/∂q_k = q̇ᵀ (∂H/∂q_k) q̇                                       (..., n)
    dT2_dq = torch.einsum("...i,...ijk,...j->...k", qd, dH_dq, qd)
    c = torch.einsum("...ij,...j->...i", H_dot, qd) - 0.5 * dT2_dq
    g = dV_dq
    tau = torch.einsum("...ij,...j->...i", H, qdd) + c + g
    T = 0.5 * quadratic_form(H, qd)
    dEdt = (qd * tau).sum(-1)
    return LagrangianTerms(tau=tau, H=H, c=c, g=g, T=T, V=V, dEdt=dEdt)

"""Feed-forward Deep Lagrangian Network for any number of degrees of freedom (Lutter et al. 2019).

Two small networks of the configuration q (paper Eq. 9): one gives the Cholesky factor L(q) of
the mass matrix (lower triangular, diagonal ``softplus + ε`` so H is positive definite), the other
the potential V(q). With fixed scales S = diag(√mass_scale) and normalised coordinates
q̃ = (q − q_mean) / q_scale,

    H(q) = S (L(q̃) L(q̃)ᵀ + ε_H I) S,       V(q) = potential_scale · Ṽ(q̃),

and ∂H/∂q, ∂V/∂q are exact network Jacobians (:class:`~hpinn.models._nets.JacobianMLP`).
Inverse dynamics τ = H q̈ + c + g and forward dynamics q̈ = H⁻¹(τ − c − g) follow from Eq. 8
(:func:`~hpinn.models._lagrangian.euler_lagrange`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import Tensor, nn

from hpinn.models._config import DictConfig
from hpinn.models._lagrangian import LagrangianTerms, euler_lagrange
from hpinn.models._nets import Activation, JacobianMLP, lower_triangular

__all__ = ["DeLaN", "DeLaNConfig"]


@dataclass(frozen=True)
class DeLaNConfig(DictConfig):
    """Architecture of a feed-forward DeLaN.

    Attributes:
        n_dof: number of generalized coordinates n.
        hidden: width of the hidden layers of both networks (64 keeps inference cheap).
        layers: hidden layers per network.
        activation: ``"softplus"`` (smooth, as the DeLaN reference) or ``"tanh"``.
        diagonal_shift: ε added to the softplus diagonal of L (normalised units), so that H
            stays invertible whatever the weights.
        mass_epsilon: ε_H added to L Lᵀ (normalised units) before scaling.
    """

    config_name: ClassVar[str] = "DeLaN config"

    n_dof: int = 2
    hidden: int = 64
    layers: int = 2
    activation: Activation = "softplus"
    diagonal_shift: float = 1e-3
    mass_epsilon: float = 1e-6

    def __post_init__(self) -> None:
        if self.n_dof < 1:
            raise ValueError(f"DeLaNConfig.n_dof must be >= 1, got {self.n_dof}")
        if self.hidden < 1 or self.layers < 1:
            raise ValueError("DeLaNConfig.hidden and DeLaNConfig.layers must be >= 1")
        if self.diagonal_shift <= 0.0 or self.mass_epsilon < 0.0:
            raise ValueError("DeLaNConfig.diagonal_shift must be > 0 and mass_epsilon >= 0")


class DeLaN(nn.Module):
    """Generic n-DOF feed-forward Deep Lagrangian Network.

    Args:
        config: the architecture.
        q_mean, q_scale: ``(n,)`` normalisation of the coordinates (defaults 0 and 1).
        mass_scale: ``(n,)`` typical diagonal of H in physical units (default 1).
        potential_scale: typical magnitude of V in J (default 1).

    The scales are buffers, so a saved state dict is self-contained.
    """

    kind: ClassVar[str] = "delan-core"

    def __init__(
        self,
        config: DeLaNConfig,
        *,
        q_mean: Tensor | None = None,
        q_scale: Tensor | None = None,
        mass_scale: Tensor | None = None,
        potential_scale: float = 1.0,
    ) -> None:
        super().__init__()
        self.config = config
        n = config.n_dof
        self.mass_net = JacobianMLP(
            n,
            config.hidden,
            config.layers,
            n + n * (n - 1) // 2,
            tuple(range(n)),
            config.activation,
        )
        self.potential_net = JacobianMLP(
            n, config.hidden, config.layers, 1, tuple(range(n)), config.activation
        )
        ones = torch.ones(n)
        self.q_mean: Tensor
        self.q_scale: Tensor
        self.mass_scale: Tensor
        self.potential_scale: Tensor
        self.register_buffer("q_mean", torch.zeros(n) if q_mean is None else q_mean.clone())
        self.register_buffer("q_scale", ones.clone() if q_scale is None else q_scale.clone())
        self.register_buffer(
            "mass_scale", ones.clone() if mass_scale is None else mass_scale.clone()
        )
        self.register_buffer("potential_scale", torch.tensor(float(potential_scale)))
        for name in ("q_mean", "q_scale", "mass_scale"):
            if getattr(self, name).shape != (n,):
                raise ValueError(f"DeLaN {name} must have shape ({n},)")
        if bool((self.q_scale <= 0).any()) or bool((self.mass_scale <= 0).any()):
            raise ValueError("DeLaN q_scale and mass_scale must be positive")

    def mass_and_potential(self, q: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Return ``(H, ∂H/∂q, V, ∂V/∂q)`` with shapes ``(...,n,n)``, ``(...,n,n,n)``, ``(...)``,
        ``(...,n)``, in physical units, for ``q`` of shape ``(..., n)``."""
        n = self.config.n_dof
        qn = (q - self.q_mean) / self.q_scale
        raw, raw_j = self.mass_net(qn)
        L, dL = lower_triangular(raw, raw_j, n, self.config.diagonal_shift)
        eye = torch.eye(n, dtype=q.dtype, device=q.device)
        s = self.mass_scale.sqrt()
        outer = s.unsqueeze(-1) * s.unsqueeze(-2)  # S ⊗ S as an elementwise factor (n, n)
        H = (L @ L.transpose(-1, -2) + self.config.mass_epsilon * eye) * outer
        # ∂(L Lᵀ)/∂q̃_k = ∂L_k Lᵀ + L ∂L_kᵀ; then chain rule ∂q̃_k/∂q_k = 1 / q_scale_k.
        dLLt = torch.einsum("...iak,...ja->...ijk", dL, L)
        dH = (dLLt + dLLt.transpose(-2, -3)) * outer.unsqueeze(-1) / self.q_scale
        v, dv = self.potential_net(qn)
        V = self.potential_scale * v.squeeze(-1)
        dV = self.potential_scale * dv.squeeze(-2) / self.q_scale
        return H, dH, V, dV

    def inverse_dynamics(self, q: Tensor, qd: Tensor, qdd: Tensor) -> LagrangianTerms:
        """τ = H q̈ + c + g and the named terms, for ``(..., n)`` joint vectors."""
        H, dH, V, dV = self.mass_and_potential(q)
        return euler_lagrange(H, dH, V, dV, qd, qdd)

    def forward_dynamics(self, q: Tensor, qd: Tensor, tau: Tensor) -> Tensor:
        """q̈ = H⁻¹ (τ − c − g) for ``(..., n)`` joint vectors and generalized forces."""
        H, dH, V, dV = self.mass_and_potential(q)
        bias = euler_lagrange(H, dH, V, dV, qd, torch.zeros_like(qd))  # τ at q̈ = 0: c + g
        return torch.linalg.solve(H, (tau - bias.tau).unsqueeze(-1)).squeeze(-1)

    def forward(self, q: Tensor, qd: Tensor, qdd: Tensor) -> LagrangianTerms:
        """Alias of :meth:`inverse_dynamics`."""
        return self.inverse_dynamics(q, qd, qdd)

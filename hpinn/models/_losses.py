"""Loss terms of the HPINN (paper §3.2, Eqs. 11–15, with conventions §2 / erratum 7), as pure
functions.

Every term is a mean over the *real* samples (``mask`` True); padded steps never contribute,
whatever values they hold (they are selected out with ``torch.where``, not multiplied by zero,
so a NaN in padding cannot leak into the loss or its gradient).

Notation (per sample, generalized coordinates q = [ψ, r]):

* f⁻¹ — the model's inverse dynamics, the generalized force its dynamic part requires,
  Q_dyn = d/dt(H q̇) − ∂T/∂q + ∂V/∂q  (N·m, N);
* τ_M — the external generalized forces: the measured motor forces projected on q plus the
  resistance at the teeth, τ_M = Q_motor(F_r, F_h) + Q_res(F_t, F_n)  (N·m, N);
* s — per-coordinate scales (``Normalisation.generalized_scale``), P — the power scale (W).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, fields

import torch
from torch import Tensor, nn

__all__ = [
    "LossTerms",
    "energy_loss",
    "lagrangian_loss",
    "masked_mean",
    "supervised_force_loss",
    "total_loss",
    "weight_regulariser",
]


@dataclass(frozen=True)
class LossTerms:
    """Named scalar loss terms of one batch. ``total`` is what the optimiser minimises.

    Attributes:
        total: the weighted sum that is minimised.
        data: J_d, the Lagrangian-mechanics (force-balance) loss of Eq. 11, unweighted.
        energy: J_e, the energy (power-balance) loss of Eq. 13 in its corrected form, unweighted.
        regulariser: λ Ω, the weight penalty of Eq. 11 (already multiplied by λ).
        supervised: optional MSE of normalised predicted motor forces (LSTM baseline: the only
            term; HPINN: off by default).
        mass_prior: optional swept-volume loaded-mass prior of the HPINN, unweighted
            (`HPINNConfig.loaded_mass_prior`; off by default).
        correction_prior: optional prior of the learned F_t correction factor k towards 1,
            unweighted (`HPINNConfig.tangential_correction_prior`; off by default).
    """

    total: Tensor
    data: Tensor | None = None
    energy: Tensor | None = None
    regulariser: Tensor | None = None
    supervised: Tensor | None = None
    mass_prior: Tensor | None = None
    correction_prior: Tensor | None = None

    def as_dict(self) -> dict[str, float]:
        """The present terms as Python floats, for logging and progress bars."""
        out: dict[str, float] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if value is not None:
                out[f.name] = float(value.detach())
        return out


def masked_mean(values: Tensor, mask: Tensor) -> Tensor:
    """Mean of ``values`` ``(B, T)`` over the samples where ``mask`` ``(B, T)`` is True.

    Raises:
        ValueError: when the mask selects no sample (an empty batch has no loss).
    """
    count = mask.sum()
    if int(count) == 0:
        raise ValueError("mask selects no sample: the batch has no real time steps")
    return torch.where(mask, values, torch.zeros_like(values)).sum() / count


def lagrangian_loss(
    inverse_dynamics: Tensor,
    external_force: Tensor,
    scale: Tensor,
    mask: Tensor,
    weights: Tensor | None = None,
) -> Tensor:
    """J_d, paper Eq. 11 (without λΩ, see :func:`weight_regulariser`).

        J_d = mean_{i,t} Σ_j ((τ_M,j − f⁻¹_j) / s_j)²

    The paper sums a norm over cycles and steps; a mean keeps the value independent of the
    batch size and sequence length, and the square makes it smooth. Each coordinate is divided
    by its scale s_j (N·m for ψ, N for r), so the ψ and r equations weigh alike.

    Args:
        inverse_dynamics: ``(B, T, 2)`` f⁻¹, the model's Q_dyn (N·m, N).
        external_force: ``(B, T, 2)`` τ_M = Q_motor(measured) + Q_res(F_t, F_n) (N·m, N).
        scale: ``(2,)`` per-coordinate scales s (N·m, N).
        mask: ``(B, T)`` real samples.
        weights: ``(B, T)`` optional per-sample weights w_{i,t} (dimensionless, > 0):
            J_d = mean_{i,t} w_{i,t} Σ_j (…)², the mean still over the real samples
            (`HPINNConfig.out_of_pile_weight`); None: every w = 1.
    """
    residual = (external_force - inverse_dynamics) / scale
    residual = torch.where(mask.unsqueeze(-1), residual, torch.zeros_like(residual))
    squared = residual.square().sum(-1)
    if weights is not None:
        squared = squared * weights
    return masked_mean(squared, mask)


def energy_loss(
    qd: Tensor, inverse_dynamics: Tensor, external_force: Tensor, power_scale: Tensor, mask: Tensor
) -> Tensor:
    """J_e, paper Eq. 13 corrected for a growing load (conventions §2, erratum 7).

        J_e = mean_{i,t} ((q̇ᵀ[d/dt(H q̇) − ½ q̇ᵀ(∂H/∂q) q̇ + ∂V/∂q] − q̇·τ_M) / P)²
            = mean_{i,t} ((q̇·(f⁻¹ − τ_M)) / P)²

    Why this form: the printed Eq. 13, Ṫ + V̇ = τ_M·q̇, holds only at constant load; while the
    dipper fills, d(T+V)/dt also holds −½ṁ_t q̇ᵀ(∂M/∂m_t)q̇ + ṁ_t ∂V/∂m_t (conventions §2), a 38 %
    error on a WK-55 cycle. The Lagrange equation dotted with q̇ is the power balance that stays
    exact with a history-dependent H and V, and it is what this function computes, with
    d/dt(H q̇) taken from the time series by the central difference (inside f⁻¹).
    F_n's power is zero (its generalized force is orthogonal to q̇), so J_e does not depend on
    F_n: it constrains H and V from the measured motor forces and the physics F_t alone,
    and F_n is then what J_d leaves to explain — that is why the latent F_n is recoverable.

    Args:
        qd: ``(B, T, 2)`` joint velocities (rad/s, m/s).
        inverse_dynamics: ``(B, T, 2)`` f⁻¹ = Q_dyn (N·m, N).
        external_force: ``(B, T, 2)`` τ_M (N·m, N).
        power_scale: scalar P (W).
        mask: ``(B, T)`` real samples.
    """
    power = (qd * (inverse_dynamics - external_force)).sum(-1) / power_scale
    power = torch.where(mask, power, torch.zeros_like(power))
    return masked_mean(power.square(), mask)


def supervised_force_loss(
    predicted: Tensor, measured: Tensor, mean: Tensor, scale: Tensor, mask: Tensor
) -> Tensor:
    """MSE of normalised motor forces: mean_{i,t} Σ_j ((F̂_j − F_j) / s_j)², F = [F_r, F_h].

    ``mean`` cancels in the difference and is accepted for symmetry with the normalisation;
    predictions and targets are ``(B, T, 2)`` in N, ``scale`` ``(2,)`` in N.
    """
    residual = ((predicted - mean) - (measured - mean)) / scale
    residual = torch.where(mask.unsqueeze(-1), residual, torch.zeros_like(residual))
    return masked_mean(residual.square().sum(-1), mask)


def weight_regulariser(parameters: Iterable[nn.Parameter], weight: float) -> Tensor:
    """λ Ω with Ω = Σ_ω ω² over every trainable parameter (paper Eq. 11).

    Returns a tensor (never a Python float), so it carries a gradient to every parameter
    when ``weight`` > 0.
    """
    params = [p for p in parameters if p.requires_grad]
    if not params:
        raise ValueError("weight_regulariser got no trainable parameter")
    # one flat vector and one dot product: a few kernels forward and backward instead of
    # two per parameter tensor
    flat = torch.cat([p.reshape(-1) for p in params])
    return weight * torch.dot(flat, flat)


def total_loss(
    data: Tensor, energy: Tensor, regulariser: Tensor, *, alpha: float, eta: float
) -> Tensor:
    """J = α J_d + η J_e + λΩ (paper Eq. 15; λΩ is part of Eq. 11's J_d in the paper)."""
    return alpha * data + eta * energy + regulariser

"""Loaded mass of the dipper from the swept volume (used by the simulator and the baselines).

Volume rate: the teeth, at depth d (m) below the pile surface and moving at speed |v| (m/s),
cut a slice of width ω (m, the dipper width) and thickness d per unit path length, so

    dV/dt = ω d |v|                                                                (m³/s)

and the material entering the dipper, at bulk density γ (kg/m³), would make
M(t) = m_t(0) + γ ∫₀ᵗ ω d |v| dt′ (kg) (cumulative trapezoid rule on the samples). The dipper
holds at most m_max = γ · V_cap (V_cap the dipper capacity, m³); the fill saturates smoothly:

    m_t = m_max · s(M / m_max),   s(x) = x                      for x ≤ 1 − κ
                                  s(x) = 1 − κ exp(−(x − 1 + κ)/κ)  for x > 1 − κ

with κ ∈ [0, 1) the saturation band (fraction of the capacity over which the fill rounds off).
s is continuous with a continuous first derivative, so ṁ_t = γ ω d |v| s′(M/m_max) is
continuous, as the energy balance and the growing-load dynamics need; κ = 0 gives the hard cap
min(M, m_max) with ṁ_t dropping to 0 when the dipper is full. Material never leaves the dipper
during digging (ṁ_t ≥ 0).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

__all__ = ["LoadedMass", "loaded_mass", "saturate", "swept_volume_rate"]

Scalar = float | Tensor

#: Default saturation band κ of :func:`loaded_mass`: the last 10 % of the capacity round off.
DEFAULT_SATURATION = 0.1


class LoadedMass(NamedTuple):
    """Loaded mass m_t (kg) and its rate ṁ_t (kg/s), each of the input's shape."""

    mass: Tensor
    rate: Tensor


def swept_volume_rate(depth: Tensor, speed: Tensor, width: Scalar) -> Tensor:
    """dV/dt = ω d |v| (m³/s): width ω (m) × depth d (m, < 0 treated as 0) × tip speed |v| (m/s)."""
    return width * depth.clamp_min(0.0) * speed.abs()


def saturate(x: Tensor, saturation: float) -> tuple[Tensor, Tensor]:
    """The fill curve s(x) and its derivative s′(x) of the module docstring (κ = ``saturation``).

    Args:
        x: M / m_max, the unsaturated fill fraction (dimensionless, ≥ 0).
        saturation: κ ∈ [0, 1).

    Returns:
        (s(x), s′(x)), both of the shape of ``x``.
    """
    if not 0.0 <= saturation < 1.0:
        raise ValueError(f"saturation must lie in [0, 1), got {saturation!r}")
    knee = 1.0 - saturation
    if saturation == 0.0:
        full = x >= 1.0
        return torch.where(full, torch.ones_like(x), x), torch.where(
            full, torch.zeros_like(x), torch.ones_like(x)
        )
    z = ((x - knee) / saturation).clamp_min(0.0)
    decay = torch.exp(-z)
    below = x <= knee
    value = torch.where(below, x, 1.0 - saturation * decay)
    slope = torch.where(below, torch.ones_like(x), decay)
    return value, slope


def loaded_mass(
    depth: Tensor,
    speed: Tensor,
    dt: float | Tensor,
    *,
    width: Scalar,
    density: Scalar,
    capacity: Scalar,
    initial_mass: Scalar = 0.0,
    saturation: float = DEFAULT_SATURATION,
) -> LoadedMass:
    """Loaded mass m_t and ṁ_t along the last (time) dimension (module docstring).

    Args:
        depth: d (m), ``(..., T)``; padded samples must have depth 0 (or be cut first).
        speed: |v|, tip speed (m/s), ``(..., T)``.
        dt: Δt (s), a float or one per sequence of shape ``depth.shape[:-1]``.
        width: ω, dipper width (m).
        density: γ, bulk density (kg/m³).
        capacity: V_cap, dipper capacity (m³).
        initial_mass: m_t at the first sample (kg).
        saturation: κ, the saturation band (0 for a hard cap).

    Returns:
        :class:`LoadedMass` (kg, kg/s), each ``(..., T)``.
    """
    if depth.ndim < 1:
        raise ValueError("loaded_mass: depth must have a time dimension (..., T)")
    rate_raw = density * swept_volume_rate(depth, speed, width)  # (..., T), kg/s
    dt_t = torch.as_tensor(dt, dtype=rate_raw.dtype, device=rate_raw.device)
    if dt_t.ndim > 0:
        if tuple(dt_t.shape) != tuple(rate_raw.shape[:-1]):
            raise ValueError(
                f"loaded_mass: dt must be a scalar or have shape {tuple(rate_raw.shape[:-1])}, "
                f"got {tuple(dt_t.shape)}"
            )
        dt_t = dt_t.unsqueeze(-1)
    increments = 0.5 * (rate_raw[..., 1:] + rate_raw[..., :-1]) * dt_t
    zero = torch.zeros_like(rate_raw[..., :1])
    unsaturated = initial_mass + torch.cat([zero, increments.cumsum(dim=-1)], dim=-1)
    m_max = density * capacity
    if isinstance(m_max, float) and not (m_max > 0 and math.isfinite(m_max)):
        raise ValueError(f"loaded_mass: density · capacity must be > 0 kg, got {m_max!r}")
    fill, slope = saturate(unsaturated / m_max, saturation)
    return LoadedMass(mass=m_max * fill, rate=rate_raw * slope)

"""The simulator's hidden normal-resistance law (PRIVATE: models must never import this).

The normal resistance F_n is the latent variable the HPINN has to recover from the equations
of motion (the paper's Eq. 6 learns it with an LSTM). For that to be a real test, the synthetic
F_n must not be something a model could guess from the physics it is given: it is not a
constant multiple of F_t (the classical "F_n = k F_t" of the mechanistic models), and it depends
on the digging *history*, not only on the current sample. The law (documented in
docs/physics.md §8.4):

    F_n = F_t (a_0 + a_f f) + a_χ χ ω γ g L_d d                           (N)

    f   = m_t / (γ V_cap)                      fill fraction of the dipper, in [0, 1]
    τ_χ dχ/dt = min(d / (κ L_d), 1) − χ,  χ(0) = 0      compaction state, in [0, 1)
    τ_χ = k_τ √(L_d / g)                                   its lag (s)

Symbols: F_t the McKyes tangential resistance (N); m_t the loaded mass (kg); γ the material
density (kg/m³); V_cap the dipper capacity (m³); d the depth (m); ω the dipper width (m); L_d
the dipper length (m); g gravity (m/s²). Parameters (dimensionless): a_0 = 0.2, a_f = 0.6,
a_χ = 0.5, κ = 0.5, k_τ = 4 (τ_χ = 2.3 s on the WK-55, 0.87 s on the prototype).

Properties, each checked by tests/simulate:

* zero out of the pile (F_t = 0 and d = 0 there);
* F_n ≥ 0 in conventions §2's sign convention (n̂ = v̂ rotated +90°, pointing away from the bank while
  the tip climbs): the compacted material under the dipper's lip pushes it out of the bank;
* F_n / F_t starts near a_0 = 0.2 with an empty dipper and grows as the dipper fills and the
  material under it compacts (to ≈ 1 when full; 0.23–0.76, 5th–95th percentile, on the shipped
  WK-55 dataset, whose dipper fills to at most 44 %): it varies within a cycle and between
  cycles;
* Froude-consistent: f and χ are dimensionless, τ_χ scales with √λ like every time, and
  ω γ g L_d d scales with λ³ like F_t, so F_n scales with λ³;
* χ is the exact zero-order-hold discretisation χ_{k+1} = χ_k + (1 − e^{−Δt/τ_χ})(s_k − χ_k),
  so the law does not depend on the sampling interval beyond the hold of the input.
"""

from __future__ import annotations

import math
from typing import Final

import torch
from torch import Tensor

__all__ = ["normal_resistance"]

A_0: Final = 0.2
A_FILL: Final = 0.6
A_COMPACTION: Final = 0.5
KAPPA: Final = 0.5
K_TAU: Final = 4.0


def normal_resistance(
    tangential: Tensor,
    depth: Tensor,
    loaded_mass: Tensor,
    *,
    dt: float,
    density: float | Tensor,
    capacity: float | Tensor,
    dipper_width: float,
    dipper_length: float,
    gravity: float,
) -> Tensor:
    """The hidden F_n (N), ``(B, T)``, of the module docstring.

    Args:
        tangential: F_t (N), ``(B, T)``.
        depth: d (m), ``(B, T)``.
        loaded_mass: m_t (kg), ``(B, T)``.
        dt: sampling interval Δt (s).
        density: γ (kg/m³); capacity: V_cap (m³) (floats, or ``(B, 1)`` per cycle);
            dipper_width: ω (m);
        dipper_length: L_d (m); gravity: g (m/s²).
    """
    fill = torch.clamp(loaded_mass / (density * capacity), 0.0, 1.0)
    drive = torch.clamp(depth / (KAPPA * dipper_length), max=1.0)
    tau = K_TAU * math.sqrt(dipper_length / gravity)
    gain = 1.0 - math.exp(-dt / tau)
    states = [torch.zeros_like(drive[:, 0])]
    for k in range(drive.shape[1] - 1):
        states.append(states[-1] + gain * (drive[:, k] - states[-1]))
    compaction = torch.stack(states, dim=1)
    bearing = dipper_width * density * gravity * dipper_length * depth
    return tangential * (A_0 + A_FILL * fill) + A_COMPACTION * compaction * bearing

"""Analytic synthetic motions for the physics tests (independent of the simulator).

Joint trajectories are sums of a line and a sine, so that q, q̇, q̈ are exact; the loaded mass
grows along a smooth half-cosine with an exact rate.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

F64 = torch.float64


class Motion(NamedTuple):
    t: Tensor  # (T,) s
    q: Tensor  # (T, 2) [psi (rad), r (m)]
    qd: Tensor  # (T, 2)
    qdd: Tensor  # (T, 2)
    loaded_mass: Tensor  # (T,) kg
    loaded_mass_rate: Tensor  # (T,) kg/s


def _line_sine(t: Tensor, a: float, b: float, c: float, w: float) -> tuple[Tensor, Tensor, Tensor]:
    """x = a + b t + c sin(w t) and its two exact derivatives."""
    x = a + b * t + c * torch.sin(w * t)
    xd = b + c * w * torch.cos(w * t)
    xdd = -c * w * w * torch.sin(w * t)
    return x, xd, xdd


def dig_motion(
    *,
    duration: float,
    steps: int,
    length_scale: float,
    payload: float,
) -> Motion:
    """A dig-like motion of a shovel whose handle extension is about 0.7 … 0.9 × length_scale.

    ψ rises from 0.25 to 1.45 rad, r from 0.68·ℓ to 0.87·ℓ with a wobble, and the load grows
    from 0 to ``payload`` kg as m_t = payload (1 − cos(π t/τ))/2 (τ = ``duration``).
    """
    t = torch.linspace(0.0, duration, steps, dtype=F64)
    w = 2.0 * math.pi / duration
    psi, psi_d, psi_dd = _line_sine(t, 0.25, 1.2 / duration, 0.08, 1.3 * w)
    r, r_d, r_dd = _line_sine(
        t, 0.68 * length_scale, 0.19 * length_scale / duration, 0.03 * length_scale, 0.9 * w
    )
    q = torch.stack([psi, r], dim=-1)
    qd = torch.stack([psi_d, r_d], dim=-1)
    qdd = torch.stack([psi_dd, r_dd], dim=-1)
    phase = math.pi * t / duration
    m = 0.5 * payload * (1.0 - torch.cos(phase))
    m_dot = 0.5 * payload * math.pi / duration * torch.sin(phase)
    return Motion(t, q, qd, qdd, m, m_dot)

"""Measurement noise of the synthetic data (conventions §4, the paper's "±a %").

Each noisy channel value x becomes x (1 + ε) with ε ~ U(−a, a) drawn independently per sample
and per channel. The noisy channels are the joint positions, velocities and accelerations and
the two motor forces (the paper, §4.1); the depth, the latent truths (F_t, F_n, m_t) and the
clean force copies are never noisy. ``a`` is a fraction: 0.10 means ±10 %.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Final

import torch
from torch import Tensor

__all__ = ["NOISY_COLUMNS", "apply_noise"]

#: The channels that carry measurement noise, in the order their noise is drawn.
NOISY_COLUMNS: Final = (
    "psi",
    "r",
    "psi_dot",
    "r_dot",
    "psi_ddot",
    "r_ddot",
    "hoist_force",
    "crowd_force",
)


def apply_noise(
    channels: Mapping[str, Tensor], amplitude: float, generator: torch.Generator
) -> dict[str, Tensor]:
    """Multiplicative uniform noise x (1 + ε), ε ~ U(−a, a), on every given channel.

    Args:
        channels: the clean channels, each ``(B, T)``; drawn in the order of `NOISY_COLUMNS`
            (other names after them, in the mapping's order).
        amplitude: a, a fraction in [0, 1).
        generator: the random generator (the caller seeds it).

    Returns:
        New tensors with the same keys; unchanged copies when ``amplitude`` is 0.
    """
    if not 0.0 <= amplitude < 1.0:
        raise ValueError(f"apply_noise: amplitude is a fraction in [0, 1), got {amplitude}")
    order = [c for c in NOISY_COLUMNS if c in channels] + [
        c for c in channels if c not in NOISY_COLUMNS
    ]
    out: dict[str, Tensor] = {}
    for name in order:
        x = channels[name]
        if amplitude == 0.0:
            out[name] = x.clone()
            continue
        u = torch.rand(x.shape, generator=generator, dtype=x.dtype)
        out[name] = x * (1.0 + amplitude * (2.0 * u - 1.0))
    return out

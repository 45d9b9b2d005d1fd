"""A bounded multiplicative correction of the McKyes tangential resistance.

Where the material varies along the face (density, cohesion, fragments: the ``field``
scenario, `hpinn.simulate.field`), the McKyes F_t of one nominal material (Eqs. 2–5,
:mod:`hpinn.physics.soil`) is wrong by a factor that depends on the cut. A learned model can
replace it by

    F̃_t = k · F_t^McKyes,    k = 1 + b · tanh(z)                                     (N)

with z any real number (a network's output), so that k stays within [1 − b, 1 + b]
(0 ≤ b < 1: k > 0, the corrected force still opposes the motion and is 0 out of the pile,
where F_t^McKyes is) and z = 0 gives the nominal force exactly. The weight of the prior that
keeps k near 1 is the user's (:func:`correction_prior`).

Source: the bounded-deviation form of a hybrid (grey-box) model, a physical law times a
learned factor that cannot leave a physical range: M. A. Kramer, M. L. Thompson and
P. M. Bhagat, "Embedding theoretical models in neural networks", Proc. American Control
Conference 1992, 475–479 (a network that corrects a first-principles model); here the McKyes
force of Fu et al.'s HPINN (paper §3.1) is the law.

Pure, batched over leading dimensions, differentiable, float32 and float64.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["bounded_factor", "corrected_tangential", "correction_prior"]


def bounded_factor(z: Tensor, bound: float) -> Tensor:
    """k = 1 + b · tanh(z) (dimensionless), ``z``'s shape; k ∈ (1 − b, 1 + b).

    Args:
        z: the unbounded correction (dimensionless), any shape.
        bound: b, the largest relative change, in [0, 1).

    Raises:
        ValueError: ``bound`` outside [0, 1).
    """
    if not 0.0 <= bound < 1.0:
        raise ValueError(f"bounded_factor: bound must be in [0, 1), got {bound}")
    return 1.0 + bound * torch.tanh(z)


def corrected_tangential(tangential: Tensor, factor: Tensor) -> Tensor:
    """F̃_t = k · F_t (N): the McKyes force ``tangential`` (N) times the factor k, same shape."""
    return tangential * factor


def correction_prior(factor: Tensor, depth: Tensor, mask: Tensor) -> Tensor:
    """mean over the samples in the pile of (k − 1)², a scalar (0 when none is in the pile).

    Out of the pile (d = 0) F_t = 0 whatever k is, so those samples do not count.

    Args:
        factor: k, ``(B, T)``.
        depth: d (m), ``(B, T)``.
        mask: ``(B, T)`` bool, True on real samples.
    """
    used = mask & (depth > 0)
    count = used.sum().clamp(min=1)
    return torch.where(used, (factor - 1.0).square(), torch.zeros_like(factor)).sum() / count

"""Small tensor helpers shared by the physics modules (private)."""

from __future__ import annotations

import torch
from torch import Tensor


def stack_pair(a: Tensor, b: Tensor) -> Tensor:
    """Broadcast ``a`` and ``b`` to one shape and stack them on a new last dim, ``(..., 2)``."""
    shape = (a + b).shape  # the broadcast shape (torch.broadcast_shapes is untyped)
    return torch.stack([a.expand(shape), b.expand(shape)], dim=-1)

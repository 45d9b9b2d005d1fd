"""Small tensor helpers shared by the physics modules (private)."""

from __future__ import annotations

import torch
from torch import Tensor


def stack_pair(a: Tensor, b: Tensor) -> Tensor:
    """Broadcast ``a`` and ``b`` to one shape and stack them on a new last dim, ``(..., 2)``."""
    shape = (a + b).shape  # the broadcast shape (torch.broadcast_shapes is untyped)
    return torch.stack([a.expand(shape), b.expand(shape)], dim=-1)


NUMPY_MAX_ELEMENTS = 1024
"""Largest no-gradient CPU input (elements) whose inference-only physics runs in NumPy: eager
dispatch (~3-10 µs a torch op) outweighs the arithmetic on a short window, NumPy costs ~1-2 µs
a call there; measured faster up to ~2000 elements (McKyes), slower at 4096."""


def numpy_path(*tensors: Tensor, elements: int | None = None) -> bool:
    """Whether a physics function may run its NumPy twin on ``tensors``: no graph wanted
    (``torch.no_grad``/``inference_mode``), none needs a gradient, all on the CPU in float32 or
    float64, and at most `NUMPY_MAX_ELEMENTS` elements in the first (or ``elements``, when
    given: e.g. the number of time steps B·T of a network's ``(B, T, hidden)`` output)."""
    if torch.is_grad_enabled():
        return False
    if (tensors[0].numel() if elements is None else elements) > NUMPY_MAX_ELEMENTS:
        return False
    for t in tensors:  # a loop, not all(generator): this runs a dozen times per window
        if t.requires_grad or t.dtype not in _NUMPY_DTYPES or t.device.type != "cpu":
            return False
    return True


_NUMPY_DTYPES = (torch.float32, torch.float64)

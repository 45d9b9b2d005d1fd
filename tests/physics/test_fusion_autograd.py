"""The motion fusion carries gradients for batches of any size (the trajectory optimiser)."""

from __future__ import annotations

import torch

from hpinn.physics.fusion import DENSE_WORK, fuse_motion


def test_a_large_batch_is_differentiable_and_equals_the_banded_solve() -> None:
    steps, batch = 121, 8
    assert 2 * batch * steps**3 > DENSE_WORK  # without gradients this batch takes the loop
    gen = torch.Generator().manual_seed(0)
    t = torch.linspace(0.0, 12.0, steps, dtype=torch.float64)
    base = torch.stack([0.3 + 0.05 * t, 9.0 + 0.1 * t], dim=-1).expand(batch, -1, -1)
    x = (base + 1e-3 * torch.randn(batch, steps, 2, generator=gen, dtype=torch.float64)).clone()
    v = torch.gradient(x, spacing=0.1, dim=1)[0]
    a = torch.gradient(v, spacing=0.1, dim=1)[0]
    dt = torch.full((batch,), 0.1, dtype=torch.float64)
    with torch.no_grad():
        plain = fuse_motion(x, v, a, dt, window=21)
    leaf = x.clone().requires_grad_(True)
    fused = fuse_motion(leaf, v, a, dt, window=21)
    assert torch.allclose(fused.position, plain.position, atol=1e-9)
    fused.position.sum().backward()  # type: ignore[no-untyped-call]
    assert leaf.grad is not None and bool(torch.isfinite(leaf.grad).all())
    assert bool(leaf.grad.abs().sum() > 0)

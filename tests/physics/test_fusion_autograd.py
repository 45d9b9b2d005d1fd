"""The motion fusion carries gradients (the trajectory optimiser differentiates through it):
the banded solve's adjoint equals autograd through a dense solve of the same system."""

from __future__ import annotations

import torch

from hpinn.physics.fusion import _BandedSolve, fuse_motion


def _dense(band: torch.Tensor) -> torch.Tensor:
    """The full symmetric matrices ``(N, T, T)`` of lower bands ``(N, p + 1, T)``."""
    n, width, steps = band.shape
    out = torch.zeros(n, steps, steps, dtype=band.dtype)
    idx = torch.arange(steps)
    for k in range(width):
        rows, cols = idx[k:], idx[: steps - k]
        out[:, rows, cols] = band[:, k, : steps - k]
        out[:, cols, rows] = band[:, k, : steps - k]
    return out


def test_banded_solve_gradients_equal_a_dense_solve() -> None:
    gen = torch.Generator().manual_seed(0)
    n, width, steps = 3, 3, 12
    band = 0.1 * torch.rand(n, width, steps, generator=gen, dtype=torch.float64)
    band[:, 0] += 2.0  # diagonally dominant: SPD
    for k in range(1, width):
        band[:, k, steps - k :] = 0.0
    rhs = torch.randn(n, steps, generator=gen, dtype=torch.float64)
    weights = torch.randn(n, steps, generator=gen, dtype=torch.float64)

    b1, r1 = band.clone().requires_grad_(True), rhs.clone().requires_grad_(True)
    x1 = _BandedSolve.apply(b1, r1)
    (x1 * weights).sum().backward()  # type: ignore[no-untyped-call]

    b2, r2 = band.clone().requires_grad_(True), rhs.clone().requires_grad_(True)
    x2 = torch.linalg.solve(_dense(b2), r2.unsqueeze(-1)).squeeze(-1)
    (x2 * weights).sum().backward()  # type: ignore[no-untyped-call]

    assert torch.allclose(x1, x2, atol=1e-12)
    assert r1.grad is not None and r2.grad is not None
    assert torch.allclose(r1.grad, r2.grad, atol=1e-12)
    assert b1.grad is not None and b2.grad is not None
    mask = torch.ones_like(band, dtype=torch.bool)
    for k in range(1, width):
        mask[:, k, steps - k :] = False
    assert torch.allclose(b1.grad[mask], b2.grad[mask], atol=1e-12)


def test_a_large_batch_is_differentiable_and_equals_the_plain_solve() -> None:
    steps, batch = 121, 8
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

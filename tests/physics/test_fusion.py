"""Least-squares fusion of measured q, q̇, q̈ (`hpinn.physics.fusion`), float64."""

from __future__ import annotations

import math

import pytest
import torch

from hpinn.physics import fusion
from hpinn.physics.differentiate import smooth
from hpinn.physics.fusion import _banded_cholesky_solve, fuse_motion, noise_variance, savgol_gain

F64 = torch.float64


def _motion(batch: int, steps: int, dt: float, seed: int = 0) -> tuple[torch.Tensor, ...]:
    """Smooth non-polynomial motion (sums of sines) with exact derivatives, ``(B, T, 2)``."""
    g = torch.Generator().manual_seed(seed)
    t = (torch.arange(steps, dtype=F64) * dt).view(1, -1, 1)
    amp = 0.2 + torch.rand(batch, 1, 2, generator=g, dtype=F64)
    omega = 2 * math.pi / (steps * dt) * (1 + torch.rand(batch, 1, 2, generator=g, dtype=F64))
    offset = torch.tensor([0.5, 10.0], dtype=F64).view(1, 1, 2)
    x = offset + amp * torch.sin(omega * t)
    return x, amp * omega * torch.cos(omega * t), -amp * omega**2 * torch.sin(omega * t)


def _noisy(x: torch.Tensor, a: float, g: torch.Generator) -> torch.Tensor:
    """conventions §4 noise: x·(1 + ε), ε ~ U(−a, a) per sample."""
    return x * (1 + a * (2 * torch.rand(x.shape, generator=g, dtype=F64) - 1))


def test_savgol_gain_matches_the_closed_form() -> None:
    for h in (2, 7, 15):
        closed = 3 * (3 * h**2 + 3 * h - 1) / ((2 * h - 1) * (2 * h + 1) * (2 * h + 3))
        assert savgol_gain(2 * h + 1) == pytest.approx(closed, rel=1e-12)


def test_noise_variance_of_white_noise_on_a_smooth_signal() -> None:
    x, _, _ = _motion(64, 200, 0.1)
    g = torch.Generator().manual_seed(1)
    noisy = x + 0.01 * torch.randn(x.shape, generator=g, dtype=F64)
    est = noise_variance(noisy, window=21)
    assert float(est.mean()) == pytest.approx(1e-4, rel=0.05)
    assert bool((noise_variance(x, window=21) < 1e-6).all())  # clean: the fit's bias only
    assert bool((noise_variance(x, window=21) > 0).all())


def test_banded_solver_matches_the_dense_solve() -> None:
    g = torch.Generator().manual_seed(2)
    n, steps, p = 4, 40, 3
    dense = torch.zeros(n, steps, steps, dtype=F64)
    for k in range(1, p + 1):
        off = torch.randn(n, steps - k, generator=g, dtype=F64)
        dense += torch.diag_embed(off, offset=-k) + torch.diag_embed(off, offset=k)
    dense += torch.diag_embed(torch.full((n, steps), 2.0 * p * 3, dtype=F64))  # SPD
    band = torch.stack(
        [torch.nn.functional.pad(torch.diagonal(dense, -k, 1, 2), (0, k)) for k in range(p + 1)],
        dim=1,
    )
    rhs = torch.randn(n, steps, generator=g, dtype=F64)
    expected = torch.linalg.solve(dense, rhs.unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(_banded_cholesky_solve(band, rhs), expected, rtol=1e-10, atol=1e-12)


def test_clean_motion_stays_put() -> None:
    x, v, a = _motion(3, 120, 0.1)
    fused = fuse_motion(x, v, a, torch.full((3,), 0.1, dtype=F64), window=31)
    torch.testing.assert_close(fused.position, x, rtol=0, atol=1e-4 * float(x.abs().max()))
    # the velocity is D₁x̂: one-sided at the ends
    torch.testing.assert_close(fused.velocity, v, rtol=0, atol=5e-3 * float(v.abs().max()))


def test_fusion_beats_smoothing_each_channel_alone() -> None:
    x, v, a = _motion(200, 121, 0.1, seed=3)
    g = torch.Generator().manual_seed(4)
    xn, vn, an = (_noisy(s, 0.1, g) for s in (x, v, a))
    fused = fuse_motion(xn, vn, an, torch.full((200,), 0.1, dtype=F64), window=31)

    def rms(e: torch.Tensor) -> float:
        return float(e.square().mean().sqrt())

    raw, sg = rms(xn - x), rms(smooth(xn, dim=1, window=31) - x)
    assert rms(fused.position - x) < 0.5 * sg < 0.5 * raw
    assert rms(fused.velocity - v) < 0.8 * rms(smooth(vn, dim=1, window=31) - v)
    assert rms(fused.acceleration - a) < 0.5 * rms(an - a)


def test_masked_sequences_are_independent_and_padding_untouched() -> None:
    x, v, a = _motion(3, 90, 0.05, seed=5)
    g = torch.Generator().manual_seed(6)
    xn, vn, an = (_noisy(s, 0.05, g) for s in (x, v, a))
    mask = torch.ones(3, 90, dtype=torch.bool)
    mask[1, 40:] = False
    dt = torch.tensor([0.05, 0.05, 0.05], dtype=F64)
    together = fuse_motion(xn, vn, an, dt, window=11, mask=mask)
    alone = fuse_motion(xn[1:2, :40], vn[1:2, :40], an[1:2, :40], dt[1:2], window=11)
    torch.testing.assert_close(together.position[1, :40], alone.position[0], rtol=1e-12, atol=0)
    assert torch.equal(together.position[1, 40:], xn[1, 40:])


def test_long_sequences_are_linear_in_time_and_sampling_rate_free() -> None:
    x, v, a = _motion(1, 3000, 0.01, seed=7)
    g = torch.Generator().manual_seed(8)
    xn, vn, an = (_noisy(s, 0.1, g) for s in (x, v, a))
    fused = fuse_motion(xn, vn, an, torch.tensor([0.01], dtype=F64), window=301)
    assert float((fused.position - x).square().mean()) < 0.1 * float((xn - x).square().mean())


def _dense(band: torch.Tensor) -> torch.Tensor:
    """The symmetric matrices ``(N, T, T)`` of lower bands ``(N, p + 1, T)``."""
    steps = band.shape[-1]
    dense = torch.diag_embed(band[:, 0])
    for k in range(1, band.shape[1]):
        off = torch.diag_embed(band[:, k, : steps - k], offset=-k)
        dense = dense + off + off.transpose(-1, -2)
    return dense


def test_fusion_equals_the_dense_solve_of_its_normal_equations() -> None:
    """The banded LAPACK solve of many systems at once equals a dense solve of each system."""
    x, v, a = _motion(7, 150, 0.1, seed=9)
    g = torch.Generator().manual_seed(10)
    xn, vn, an = (_noisy(s, 0.1, g) for s in (x, v, a))
    h = 0.1
    ratios = (torch.rand(14, generator=g, dtype=F64) * 10, torch.rand(14, generator=g, dtype=F64))
    flat = [t.permute(0, 2, 1).reshape(-1, 150) for t in (xn, vn * h, an * h * h)]
    got = fusion._solve(flat[0], flat[1], flat[2], ratios)
    k1, k2 = fusion._gram_bands(150)
    band = ratios[0].view(-1, 1, 1) * k1 + ratios[1].view(-1, 1, 1) * k2
    band[:, 0] += 1.0
    d1, d2 = fusion._operator(150, 1), fusion._operator(150, 2)
    rhs = flat[0] + ratios[0][:, None] * d1.transpose_apply(flat[1])
    rhs = rhs + ratios[1][:, None] * d2.transpose_apply(flat[2])
    expected = torch.linalg.solve(_dense(band), rhs.unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(got, expected, rtol=1e-10, atol=1e-12)
    # and the stacked solve equals each system solved on its own
    one = fusion._solve(flat[0][3:4], flat[1][3:4], flat[2][3:4], (ratios[0][3:4], ratios[1][3:4]))
    torch.testing.assert_close(got[3:4], one, rtol=1e-12, atol=0)


def test_a_system_that_is_not_positive_definite_names_its_row() -> None:
    band = torch.zeros(3, 4, 30, dtype=F64)
    band[:, 0] = 2.0
    band[:, 1, :29] = -0.5
    band[2, 0, 17] = -1.0  # row 2 loses definiteness at sample 17
    with pytest.raises(fusion.FusionError) as err:
        _banded_cholesky_solve(band, torch.ones(3, 30, dtype=F64))
    assert (err.value.system, err.value.step) == (2, 17)


def test_overflowing_motion_is_a_value_error_naming_the_window() -> None:
    x, v, a = _motion(3, 120, 0.1, seed=11)
    x, v = x.clone(), v.clone()
    # r = ṙ = 1e300: both variances overflow, their ratio and the normal equations are NaN
    x[1, 50, 1] = v[1, 50, 1] = 1e300
    with pytest.raises(fusion.FusionError, match=r"at index \(1, \d+\)") as err:
        fuse_motion(x, v, a, torch.full((3,), 0.1, dtype=F64), window=21)
    assert err.value.system == 1
    fine = fuse_motion(x[[0, 2]], v[[0, 2]], a[[0, 2]], torch.full((2,), 0.1, dtype=F64), window=21)
    assert bool(torch.isfinite(fine.position).all())


@pytest.mark.parametrize("noise", [0.0, 0.05])
def test_dense_fast_path_equals_the_tensor_path(noise: float) -> None:
    """Short unpadded series without a gradient take the NumPy path of dense operators; the
    tensor path (taken when a gradient is needed) gives the same fusion to float64 rounding."""
    x, v, a = _motion(3, 120, 0.1, seed=21)
    g = torch.Generator().manual_seed(22)
    xn, vn, an = (_noisy(s, noise, g) if noise else s for s in (x, v, a))
    dt = torch.tensor([0.1, 0.1, 0.1], dtype=F64)
    with torch.no_grad():
        fast = fuse_motion(xn, vn, an, dt, window=21)
    with torch.enable_grad():
        slow = fuse_motion(xn.clone().requires_grad_(True), vn, an, dt, window=21)
    # noise-free: 1e-9 of the largest value; noisy: the variance ratios (up to 1e12) amplify
    # the last-bit differences of the two paths' sums to ~1e-8 (the float32 model sees none)
    tol = 1e-9 if noise == 0 else 5e-8
    for got, want in zip(fast, slow, strict=True):
        assert not got.requires_grad
        scale = float(want.detach().abs().max())
        torch.testing.assert_close(got, want.detach(), rtol=0, atol=tol * scale)
    one = fuse_motion(xn[1:2], vn[1:2], an[1:2], dt[1:2], window=21)  # alone = in the batch
    torch.testing.assert_close(one.position, fast.position[1:2], rtol=0, atol=1e-12)

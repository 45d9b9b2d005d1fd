"""Savitzky–Golay smoothing (`hpinn.physics.differentiate.smooth`): exactness and noise gain."""

from __future__ import annotations

import pytest
import torch

from hpinn.physics.differentiate import smooth


def test_exact_on_cubics_ends_included() -> None:
    t = torch.linspace(-1.0, 2.0, 40, dtype=torch.float64)
    x = 0.3 - 1.2 * t + 0.7 * t**2 - 0.4 * t**3
    torch.testing.assert_close(smooth(x, dim=0, window=11), x, rtol=0, atol=1e-12)


def test_white_noise_variance_follows_the_savitzky_golay_gain() -> None:
    g = torch.Generator().manual_seed(0)
    noise = torch.randn(4000, 61, generator=g, dtype=torch.float64)
    h = 7  # W = 15
    out = smooth(noise, dim=1, window=2 * h + 1)
    expected = 3 * (3 * h**2 + 3 * h - 1) / ((2 * h - 1) * (2 * h + 1) * (2 * h + 3))
    interior = out[:, h:-h].var()
    assert float(interior) == pytest.approx(expected, rel=0.05)


def test_masked_sequences_use_their_own_end_and_keep_padding() -> None:
    t = torch.arange(30, dtype=torch.float64)
    x = torch.stack([t**2, t**3 - t])  # (2, 30)
    mask = torch.ones(2, 30, dtype=torch.bool)
    mask[1, 20:] = False
    padded = x.clone()
    padded[1, 20:] = 1e9  # garbage in the padding must not leak into real samples
    out = smooth(padded, dim=1, window=9, mask=mask)
    torch.testing.assert_close(out[0], x[0], rtol=0, atol=1e-8)
    torch.testing.assert_close(out[1, :20], x[1, :20], rtol=0, atol=1e-8)
    assert bool((out[1, 20:] == 1e9).all())


def test_bad_window_is_named() -> None:
    with pytest.raises(ValueError, match="smooth_window must be an odd integer"):
        smooth(torch.zeros(10), dim=0, window=4)
    with pytest.raises(ValueError, match="needs at least 9"):
        smooth(torch.zeros(5), dim=0, window=9)

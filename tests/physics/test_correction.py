"""The bounded multiplicative correction of the McKyes F_t (hpinn.physics.correction)."""

from __future__ import annotations

import pytest
import torch

from hpinn.physics.correction import bounded_factor, corrected_tangential, correction_prior


def test_bounded_factor_is_one_at_zero_and_stays_inside_the_bound() -> None:
    z = torch.linspace(-50.0, 50.0, 201, dtype=torch.float64)
    k = bounded_factor(z, 0.3)
    assert float(bounded_factor(torch.zeros(()), 0.3)) == 1.0
    assert bool((k > 0.7 - 1e-12).all()) and bool((k < 1.3 + 1e-12).all())
    assert float(k.min()) == pytest.approx(0.7) and float(k.max()) == pytest.approx(1.3)
    torch.testing.assert_close(k, 1.0 + 0.3 * torch.tanh(z))
    assert bool((bounded_factor(z, 0.0) == 1.0).all())  # b = 0: the McKyes force
    for bad in (-0.1, 1.0, 2.0):
        with pytest.raises(ValueError, match="bound must be in"):
            bounded_factor(z, bad)


def test_the_corrected_force_is_zero_where_mckyes_is_and_scales_with_the_factor() -> None:
    f_t = torch.tensor([[0.0, 1.0e5, 2.0e5]], dtype=torch.float64)
    k = torch.tensor([[1.4, 0.8, 1.1]], dtype=torch.float64)
    out = corrected_tangential(f_t, k)
    torch.testing.assert_close(out, torch.tensor([[0.0, 0.8e5, 2.2e5]], dtype=torch.float64))


def test_the_prior_counts_only_real_samples_in_the_pile() -> None:
    k = torch.tensor([[1.5, 1.2, 0.9, 3.0]], dtype=torch.float64)
    depth = torch.tensor([[0.0, 0.5, 0.2, 0.4]], dtype=torch.float64)
    mask = torch.tensor([[True, True, True, False]])
    # samples 1 and 2 only: ((0.2)² + (0.1)²) / 2
    assert float(correction_prior(k, depth, mask)) == pytest.approx(0.025)
    assert float(correction_prior(k, torch.zeros_like(depth), mask)) == 0.0

"""The first-order sensor lag (hpinn.physics.sensor) against the exact solutions."""

from __future__ import annotations

import pytest
import torch

from hpinn.physics.sensor import first_order_lag

F64 = torch.float64


def test_step_response_is_exact() -> None:
    tau, h = 0.3, 0.1
    t = torch.arange(150, dtype=F64) * h
    y = first_order_lag(torch.ones(2, 150, dtype=F64), tau, h, initial=torch.zeros(2, dtype=F64))
    torch.testing.assert_close(y, (1 - torch.exp(-t / tau)).expand(2, 150), rtol=0, atol=1e-14)


def test_ramp_response_is_exact_for_every_block_size() -> None:
    tau, h, c = 0.25, 0.05, 3.0
    t = torch.arange(200, dtype=F64) * h
    exact = c * (t - tau * (1 - torch.exp(-t / tau)))  # τ ẏ + y = c t, y(0) = 0
    for block in (1, 7, 64, 500):
        y = first_order_lag((c * t).unsqueeze(0), tau, h, block=block)
        torch.testing.assert_close(y[0], exact, rtol=0, atol=1e-12)


def test_channels_and_sequences_have_their_own_tau_and_dt() -> None:
    torch.manual_seed(0)
    u = torch.randn(3, 90, 2, dtype=F64)
    tau = torch.tensor([0.2, 0.5], dtype=F64)
    dt = torch.tensor([0.1, 0.05, 0.2], dtype=F64)
    y = first_order_lag(u, tau, dt, block=16)
    for i in range(3):
        for j in range(2):
            alone = first_order_lag(u[i : i + 1, :, j], float(tau[j]), float(dt[i]))
            torch.testing.assert_close(y[i, :, j], alone[0], rtol=0, atol=1e-13)
    torch.testing.assert_close(first_order_lag(u, 0.0, dt), u, rtol=0, atol=1e-15)  # τ = 0
    const = first_order_lag(torch.full((1, 50), 4.0, dtype=F64), 0.7, 0.1)
    torch.testing.assert_close(const, torch.full((1, 50), 4.0, dtype=F64))  # unit gain


def test_padding_is_untouched_and_never_reaches_a_real_step() -> None:
    torch.manual_seed(1)
    u = torch.randn(2, 40, 2, dtype=F64)
    mask = torch.ones(2, 40, dtype=torch.bool)
    mask[1, 25:] = False
    padded = u.clone()
    padded[1, 25:] = float("nan")
    y = first_order_lag(padded, 0.2, 0.1, mask, block=8)
    ref = first_order_lag(u[1:, :25], 0.2, 0.1)
    torch.testing.assert_close(y[1, :25], ref[0], rtol=0, atol=1e-14)
    assert bool(torch.isnan(y[1, 25:]).all())  # returned as given
    tau = torch.tensor(0.2, dtype=F64, requires_grad=True)
    first_order_lag(padded, tau, 0.1, mask).nan_to_num().sum().backward()
    assert tau.grad is not None and bool(torch.isfinite(tau.grad)) and float(tau.grad) != 0


def test_bad_shapes_are_refused() -> None:
    with pytest.raises(ValueError, match=r"\(B, T\) or \(B, T, C\)"):
        first_order_lag(torch.zeros(5, dtype=F64), 0.1, 0.1)
    with pytest.raises(ValueError, match="block must be >= 1"):
        first_order_lag(torch.zeros(1, 5, dtype=F64), 0.1, 0.1, block=0)


def test_one_tau_for_every_channel_without_gradient_equals_the_general_path() -> None:
    # one h/τ everywhere and no gradient (a given lag on many regressor columns) takes the
    # shared-powers path; it must equal the per-(B, C) path (taken when τ needs a gradient)
    # and the step response e^{−kh/τ} of (2)
    gen = torch.Generator().manual_seed(0)
    u = torch.randn(5, 150, 12, generator=gen, dtype=torch.float64)
    dt = torch.full((5,), 0.1, dtype=torch.float64)
    shared = first_order_lag(u, 0.2, dt, block=16)
    tau = torch.tensor(0.2, dtype=torch.float64, requires_grad=True)
    general = first_order_lag(u, tau, dt, block=16)
    assert general.requires_grad
    assert torch.allclose(shared, general.detach(), rtol=0, atol=1e-13)
    step = torch.ones(2, 40, dtype=torch.float64)
    step[:, 0] = 0.0
    y = first_order_lag(step, 0.25, 0.05, initial=torch.zeros(2, dtype=torch.float64))
    k = torch.arange(40, dtype=torch.float64)
    # from rest, a unit step held from sample 1 on: 1 − a^k (k ≥ 1) with the hold's ramp first
    a = torch.exp(torch.tensor(-0.05 / 0.25, dtype=torch.float64))
    c = (0.25 / 0.05) * (1 - a)
    expected = torch.where(k >= 1, 1 - c * a ** (k - 1), torch.zeros_like(k))
    assert torch.allclose(y[0], expected, rtol=0, atol=1e-14)

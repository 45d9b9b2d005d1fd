"""Loaded mass from the swept volume: integration, smooth and hard caps, consistency of ṁ_t."""

from __future__ import annotations

import pytest
import torch

from hpinn.physics.differentiate import differentiate
from hpinn.physics.loading import loaded_mass, saturate, swept_volume_rate

F64 = torch.float64


def test_constant_cut_fills_linearly_until_the_knee() -> None:
    dt = 0.1
    steps = 50
    depth = torch.full((steps,), 0.5, dtype=F64)
    speed = torch.full((steps,), 1.2, dtype=F64)
    width, density, capacity = 4.0, 1800.0, 1000.0  # capacity never reached
    out = loaded_mass(depth, speed, dt, width=width, density=density, capacity=capacity)
    t = torch.arange(steps, dtype=F64) * dt
    rate = density * width * 0.5 * 1.2
    torch.testing.assert_close(out.mass, rate * t)
    torch.testing.assert_close(out.rate, torch.full_like(t, rate))
    assert float(swept_volume_rate(torch.tensor(-1.0), torch.tensor(2.0), 3.0)) == 0.0


@pytest.mark.parametrize("saturation", [0.0, 0.1, 0.3])
def test_cap_is_respected_and_rate_is_the_derivative_of_mass(saturation: float) -> None:
    dt = 0.01
    t = torch.arange(1201, dtype=F64) * dt
    depth = 1.5 * torch.sin(torch.pi * t / 12.0) ** 2
    speed = 1.0 + 0.3 * torch.cos(t)
    width, density, capacity = 4.34, 1800.0, 30.0
    out = loaded_mass(
        depth, speed, dt, width=width, density=density, capacity=capacity, saturation=saturation
    )
    m_max = density * capacity
    assert float(out.mass.max()) <= m_max * (1 + 1e-12)
    assert float(out.mass[-1]) > 0.95 * m_max  # this cut overfills the dipper
    assert bool((out.rate >= 0).all()) and bool((out.mass.diff() >= -1e-9).all())
    numeric = differentiate(out.mass, dt, dim=0)
    err = (numeric - out.rate).abs()
    scale = float(out.rate.max())
    if saturation > 0:  # C¹ fill: ṁ is the derivative of m everywhere (m̈ jumps at the knee)
        assert float(err.max()) < 5e-3 * scale
        assert float(err.sort().values[-5]) < 2e-4 * scale
    else:  # hard cap: consistent except at the kink
        assert float(err.sort().values[-3]) < 2e-4 * scale


def test_saturation_curve_is_c1() -> None:
    for kappa in (0.05, 0.1, 0.5):
        knee = 1 - kappa
        x = torch.tensor([knee - 1e-9, knee + 1e-9], dtype=F64)
        value, slope = saturate(x, kappa)
        assert float(value[1] - value[0]) == pytest.approx(2e-9, rel=1e-6)
        assert float(slope[1] - slope[0]) == pytest.approx(0.0, abs=1e-6)
        far = saturate(torch.tensor([50.0], dtype=F64), kappa)
        assert float(far[0]) == pytest.approx(1.0, abs=1e-12)
        assert float(far[1]) == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(ValueError, match="saturation"):
        saturate(torch.ones(1), 1.0)


def test_batched_per_sequence_dt_and_initial_mass() -> None:
    depth = torch.ones(2, 5, dtype=F64)
    speed = torch.ones(2, 5, dtype=F64)
    dt = torch.tensor([0.1, 0.2], dtype=F64)
    out = loaded_mass(depth, speed, dt, width=1.0, density=1.0, capacity=1e6, initial_mass=3.0)
    torch.testing.assert_close(out.mass[:, -1], torch.tensor([3.4, 3.8], dtype=F64))
    with pytest.raises(ValueError, match="dt must be a scalar or have shape"):
        loaded_mass(depth, speed, torch.ones(3), width=1.0, density=1.0, capacity=1.0)

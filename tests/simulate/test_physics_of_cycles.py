"""Physical properties of simulated cycles: energy balance, limits, depth, load, consistency."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from hpinn.data import Dataset
from hpinn.physics import loading
from hpinn.physics.config import MaterialConfig, ShovelConfig, load_material, load_shovel
from hpinn.physics.dynamics import (
    ShovelMasses,
    motor_forces_from_motion,
    motor_generalized_force,
    resistance_generalized_force,
)
from hpinn.physics.energy import power_balance
from hpinn.physics.kinematics import (
    handle_direction,
    handle_normal,
    rope_direction,
    tip_velocity,
)
from hpinn.physics.soil import mckyes_resistance
from hpinn.simulate import (
    CycleBlock,
    SimulationConfig,
    SimulationError,
    SimulationResult,
    block_generator,
    simulate,
    simulate_block,
)
from tests.simulate.conftest import SEED


def _series(data: Dataset, name: str) -> torch.Tensor:
    """(B, T) float64 of a column (every simulated cycle has the same length)."""
    lengths = data.cycle_lengths()
    return torch.from_numpy(data.column(name).reshape(data.n_cycles, int(lengths[0])).copy())


def _balance(
    block: CycleBlock, shovel: ShovelConfig, dt: float, *, with_load: bool
) -> tuple[float, float]:
    """Max and RMS of |dE/dt − P_applied − P_load| relative to each cycle's peak |P_applied|."""
    f = block.feasible
    q = torch.stack([block.psi, block.r], -1)[f]
    qd = torch.stack([block.psi_dot, block.r_dot], -1)[f]
    sheave = (shovel.sheave_x, shovel.sheave_y)
    generalized = motor_generalized_force(
        q, block.hoist_force[f], block.crowd_force[f], sheave
    ) + resistance_generalized_force(
        q, qd, block.tangential_resistance[f], block.normal_resistance[f], shovel.dipper_length
    )
    masses = ShovelMasses.from_config(shovel, loaded_mass=block.loaded_mass[f])
    rate = block.loaded_mass_rate[f] if with_load else 0.0
    pb = power_balance(q, qd, generalized, masses, rate, dt)
    residual = pb.residual  # with rate = 0 the load terms vanish: the paper's Eq. 12
    relative = residual.abs() / pb.applied_power.abs().amax(dim=1, keepdim=True)
    return float(relative.max()), float(relative.pow(2).mean().sqrt())


def test_energy_balance_closes_on_simulated_cycles(wk55: ShovelConfig, ore: MaterialConfig) -> None:
    """dE/dt (differentiated) = motor + resistance power + the growing load's two terms.

    The residual is the differentiator's error: at most about 1 % of the peak power at
    Δt = 0.1 s (at the kinks of the depth, where the pile is entered and the crest passed) and
    its RMS falls about 4× when Δt halves (second order); without the ṁ_t terms (the paper's
    Eq. 12) the balance is off by ~100 % of the peak power.
    """
    rms = []
    for dt in (0.1, 0.05):
        config = SimulationConfig(shovel=wk55, material=ore, n_cycles=1, dt=dt)
        block = simulate_block(config, block_generator(SEED, 0, 0), n=24)
        assert int(block.feasible.sum()) >= 8
        worst, typical = _balance(block, wk55, dt, with_load=True)
        assert worst < 0.03
        rms.append(typical)
        if dt == 0.1:
            assert _balance(block, wk55, dt, with_load=False)[0] > 0.3
    assert rms[0] < 3e-3
    assert rms[1] < rms[0] / 2.5


def test_normal_resistance_does_no_work(wk55_block: CycleBlock, wk55: ShovelConfig) -> None:
    f = wk55_block.feasible
    q = torch.stack([wk55_block.psi, wk55_block.r], -1)[f]
    qd = torch.stack([wk55_block.psi_dot, wk55_block.r_dot], -1)[f]
    f_n = wk55_block.normal_resistance[f]
    power = (resistance_generalized_force(q, qd, torch.zeros_like(f_n), f_n, wk55.dipper_length)
             * qd).sum(-1)  # fmt: skip
    assert float(power.abs().max()) <= 1e-9 * float(f_n.abs().max() * wk55_block.speed.max())
    assert float(f_n.abs().max()) > 1e4


def test_kept_wk55_cycles_respect_every_drive_limit(
    wk55_clean: SimulationResult, wk55: ShovelConfig
) -> None:
    data = wk55_clean.dataset
    hoist = data.column("hoist_force_clean")
    crowd = data.column("crowd_force_clean")
    assert wk55.hoist_force_max is not None and wk55.crowd_force_max is not None
    assert hoist.min() >= 0.0
    assert hoist.max() <= wk55.hoist_force_max
    assert np.abs(crowd).max() <= wk55.crowd_force_max
    assert wk55.crowd_speed_max is not None and wk55.crowd_accel_max is not None
    assert np.abs(data.column("r_dot")).max() <= wk55.crowd_speed_max
    assert np.abs(data.column("r_ddot")).max() <= wk55.crowd_accel_max
    # rope speed recomputed from the saved joints: dℓ/dt = −e · dP_b/dt, P_b = r u(ψ)
    psi, r = _series(data, "psi"), _series(data, "r")
    psi_dot, r_dot = _series(data, "psi_dot"), _series(data, "r_dot")
    e = rope_direction(psi, r, wk55.sheave_x, wk55.sheave_y)
    bail_velocity = r_dot.unsqueeze(-1) * handle_direction(psi) + (r * psi_dot).unsqueeze(
        -1
    ) * handle_normal(psi)
    rope_speed = -(e * bail_velocity).sum(-1)
    assert wk55.hoist_speed_max is not None
    assert float(rope_speed.abs().max()) <= wk55.hoist_speed_max
    peaks = wk55_clean.report.peak_values()
    for name, limit in wk55_clean.report.limit_values().items():
        assert limit is not None
        assert peaks[name] <= limit, name
    assert math.isclose(peaks["hoist_speed"], float(rope_speed.abs().max()), rel_tol=1e-9)


def test_infeasible_draws_are_resampled_and_counted(
    wk55: ShovelConfig, ore: MaterialConfig, wk55_clean: SimulationResult
) -> None:
    tight = replace(wk55, hoist_force_max=1.7e6)
    result = simulate(SimulationConfig(shovel=tight, material=ore, n_cycles=20, seed=SEED))
    assert result.resamples == result.candidates - 20
    assert result.resamples > 0
    assert result.report.rejections()["hoist_force"] > 0
    assert result.dataset.column("hoist_force_clean").max() <= 1.7e6
    assert result.dataset.meta.extra["resamples"] == result.resamples
    # tighter limit -> a larger share of draws rejected than with the published limits
    assert result.resample_rate > wk55_clean.resample_rate


def test_unreachable_limits_raise_with_the_failing_limit(
    wk55: ShovelConfig, ore: MaterialConfig
) -> None:
    impossible = replace(wk55, hoist_force_max=1e3)
    config = SimulationConfig(
        shovel=impossible, material=ore, n_cycles=2, seed=SEED, max_candidates_per_cycle=1
    )
    with pytest.raises(SimulationError, match=r"only 0 of 2 cycles feasible.*hoist_force"):
        simulate(config)


def test_depth_is_nonnegative_and_zero_outside_the_pile(wk55_block: CycleBlock) -> None:
    b = wk55_block
    assert float(b.depth.min()) >= 0.0
    outside = b.y >= b.surface_y
    assert bool(outside.any()) and bool((~outside).any())
    assert torch.all(b.depth[outside] == 0.0)
    torch.testing.assert_close(b.depth[~outside], (b.surface_y - b.y)[~outside])
    # the path starts at the toe and leaves the pile at C, both on the surface
    assert float(b.depth[:, 0].abs().max()) == 0.0
    assert float(b.depth[:, -1].abs().max()) < 1e-9


def test_loaded_mass_is_monotone_and_within_capacity(
    wk55_block: CycleBlock, wk55: ShovelConfig, ore: MaterialConfig
) -> None:
    m = wk55_block.loaded_mass
    assert float(m[:, 0].abs().max()) == 0.0
    assert float(torch.diff(m, dim=1).min()) >= 0.0
    assert float(m.max()) <= wk55.dipper_capacity * ore.density
    assert float(m[:, -1].max()) > 0.2 * wk55.dipper_capacity * ore.density


def test_saved_columns_reproduce_the_forces_independently(
    wk55_clean: SimulationResult, wk55: ShovelConfig, ore: MaterialConfig
) -> None:
    """F_t, m_t and the motor forces recomputed from the file's columns match the saved ones."""
    data = wk55_clean.dataset
    q = torch.stack([_series(data, "psi"), _series(data, "r")], -1)
    qd = torch.stack([_series(data, "psi_dot"), _series(data, "r_dot")], -1)
    qdd = torch.stack([_series(data, "psi_ddot"), _series(data, "r_ddot")], -1)
    depth = _series(data, "depth")
    v = tip_velocity(q[..., 0], q[..., 1], qd[..., 0], qd[..., 1], wk55.dipper_length)
    speed = torch.linalg.vector_norm(v, dim=-1)
    f_t = mckyes_resistance(depth, speed, ore, wk55.dipper_width, gravity=wk55.gravity).total
    torch.testing.assert_close(f_t, _series(data, "tangential_resistance"), rtol=1e-9, atol=1e-6)
    load = loading.loaded_mass(
        depth,
        speed,
        float(data.meta.dt or 0.0),
        width=wk55.dipper_width,
        density=ore.density,
        capacity=wk55.dipper_capacity,
    )
    torch.testing.assert_close(load.mass, _series(data, "loaded_mass"), rtol=1e-9, atol=1e-6)
    masses = ShovelMasses.from_config(wk55, loaded_mass=load.mass)
    forces = motor_forces_from_motion(
        q,
        qd,
        qdd,
        masses,
        (wk55.sheave_x, wk55.sheave_y),
        f_t,
        _series(data, "normal_resistance"),
        load.rate,
    )
    torch.testing.assert_close(
        forces.hoist, _series(data, "hoist_force_clean"), rtol=1e-9, atol=1e-3
    )
    torch.testing.assert_close(
        forces.crowd, _series(data, "crowd_force_clean"), rtol=1e-9, atol=1e-3
    )
    # noise 0: the "measured" forces are the clean ones
    np.testing.assert_array_equal(data.column("hoist_force"), data.column("hoist_force_clean"))


def test_simulator_is_froude_consistent() -> None:
    """A shovel scaled by λ (with its material and Froude time) gives every force × λ³."""
    lam = 7.0
    small = load_shovel("prototype")
    small_ore = load_material("ore-1to7")
    big = small.froude_scaled(lam, name="big")
    big_ore = small_ore.froude_scaled(lam)
    root = math.sqrt(lam)
    cfg_small = SimulationConfig(
        shovel=small, material=small_ore, n_cycles=1, duration=12.0 / root, dt=0.1 / root
    )
    cfg_big = SimulationConfig(shovel=big, material=big_ore, n_cycles=1, duration=12.0, dt=0.1)
    a = simulate_block(cfg_small, block_generator(5, 0, 0), n=16)
    b = simulate_block(cfg_big, block_generator(5, 0, 0), n=16)
    ok = a.feasible | b.feasible  # forces are defined for both on these
    ok &= torch.isfinite(a.hoist_force).all(1) & torch.isfinite(b.hoist_force).all(1)
    assert int(ok.sum()) >= 8
    for name, power in (
        ("depth", 1.0),
        ("r", 1.0),
        ("psi", 0.0),
        ("speed", 0.5),
        ("tangential_resistance", 3.0),
        ("normal_resistance", 3.0),
        ("loaded_mass", 3.0),
        ("hoist_force", 3.0),
        ("crowd_force", 3.0),
    ):
        small_v = getattr(a, name)[ok] * lam**power
        big_v = getattr(b, name)[ok]
        torch.testing.assert_close(big_v, small_v, rtol=1e-7, atol=1e-9 * float(big_v.abs().max()))
    assert torch.equal(a.feasible, b.feasible)


def test_loaded_mass_accumulates_up_to_the_dipper_capacity(
    wk55: ShovelConfig, ore: MaterialConfig
) -> None:
    """A customer shovel with a small dipper fills it: m_t rises to γ V_cap and stops there.

    (The shipped WK-55 never fills its 99 t dipper within the hoist rating, docs/physics.md
    §8.4; a 10 m³ dipper on the same machine does.)
    """
    small = replace(wk55, name="small-dipper", dipper_capacity=10.0)
    config = SimulationConfig(shovel=small, material=ore, n_cycles=1)
    block = simulate_block(config, block_generator(SEED, 0, 0), n=64)
    f = block.feasible
    assert int(f.sum()) >= 16
    cap = ore.density * small.dipper_capacity
    m, rate = block.loaded_mass[f], block.loaded_mass_rate[f]
    full = m[:, -1] >= 0.99 * cap
    assert int(full.sum()) >= 8
    assert float(m.max()) <= cap
    assert float(torch.diff(m, dim=1).min()) >= 0.0
    # once full, no more material enters although the teeth are still in the pile
    unsaturated = ore.density * loading.swept_volume_rate(
        block.depth[f], block.speed[f], small.dipper_width
    )
    brimful = (m >= 0.999 * cap) & (unsaturated > 0.0)
    assert bool(brimful.any())
    assert float((rate[brimful] / unsaturated[brimful]).max()) < 0.02
    # below the saturation band the rate is exactly the swept volume rate
    filling = m < 0.8 * cap
    torch.testing.assert_close(rate[filling], unsaturated[filling], rtol=1e-12, atol=1e-9)


def test_a_shovel_without_drive_limits_skips_those_checks_only(
    wk55: ShovelConfig, ore: MaterialConfig
) -> None:
    unrated = replace(
        wk55,
        name="unrated",
        hoist_force_max=None,
        crowd_force_max=None,
        hoist_speed_max=None,
        crowd_speed_max=None,
        hoist_accel_max=None,
        crowd_accel_max=None,
    )
    config = SimulationConfig(shovel=unrated, material=ore, n_cycles=1)
    free = simulate_block(config, block_generator(SEED, 0, 0), n=64)
    rated = simulate_block(replace(config, shovel=wk55), block_generator(SEED, 0, 0), n=64)
    assert free.report.limits == (None,) * 6
    rejected = free.report.rejections()
    assert all(rejected[name] == 0 for name in free.report.limit_values())
    # the same draws: the geometric checks still reject, the force limits no longer do
    assert torch.equal(free.report.failed[:, :4], rated.report.failed[:, :4])
    assert int(free.feasible.sum()) > int(rated.feasible.sum())
    assert bool((free.feasible & ~rated.feasible).any())
    assert float(free.hoist_force[free.feasible].max()) > float(wk55.hoist_force_max or 0.0)

"""Shared simulated data for the simulator tests (simulated once per session, float64)."""

from __future__ import annotations

import pytest
import torch

from hpinn.physics.config import MaterialConfig, ShovelConfig, load_material, load_shovel
from hpinn.simulate import (
    CycleBlock,
    SimulationConfig,
    SimulationResult,
    block_generator,
    simulate,
    simulate_block,
)

SEED = 11
N_CYCLES = 40


@pytest.fixture(scope="session")
def wk55() -> ShovelConfig:
    return load_shovel("wk55")


@pytest.fixture(scope="session")
def ore() -> MaterialConfig:
    return load_material("ore")


@pytest.fixture(scope="session")
def wk55_clean(wk55: ShovelConfig, ore: MaterialConfig) -> SimulationResult:
    """40 clean WK-55 cycles."""
    torch.set_num_threads(1)
    return simulate(SimulationConfig(shovel=wk55, material=ore, n_cycles=N_CYCLES, seed=SEED))


@pytest.fixture(scope="session")
def wk55_noisy(wk55: ShovelConfig, ore: MaterialConfig) -> SimulationResult:
    """The same 40 cycles with ±10 % noise."""
    return simulate(
        SimulationConfig(shovel=wk55, material=ore, n_cycles=N_CYCLES, seed=SEED, noise=0.10)
    )


@pytest.fixture(scope="session")
def wk55_block(wk55: ShovelConfig, ore: MaterialConfig) -> CycleBlock:
    """64 raw candidates (feasible or not) with every intermediate channel."""
    config = SimulationConfig(shovel=wk55, material=ore, n_cycles=1)
    return simulate_block(config, block_generator(SEED, 0, 0), n=64)

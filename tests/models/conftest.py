"""Fixtures of the model tests: shipped configs and a synthetic batch (see _synthetic.py)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import torch

from hpinn.physics.config import MaterialConfig, ShovelConfig, load_material, load_shovel
from tests.models._synthetic import Synthetic, make_cycles


@pytest.fixture(scope="session")
def wk55() -> ShovelConfig:
    return load_shovel("wk55")


@pytest.fixture(scope="session")
def prototype() -> ShovelConfig:
    return load_shovel("prototype")


@pytest.fixture(scope="session")
def ore() -> MaterialConfig:
    return load_material("ore")


@pytest.fixture(scope="session")
def ore_small() -> MaterialConfig:
    return load_material("ore-1to7")


@pytest.fixture(scope="session")
def cycles(wk55: ShovelConfig, ore: MaterialConfig) -> Synthetic:
    return make_cycles(wk55, ore)


@pytest.fixture(autouse=True)
def _one_thread() -> Iterator[None]:
    """Small tensors: one intra-op thread is faster, and the CI machine is shared."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)

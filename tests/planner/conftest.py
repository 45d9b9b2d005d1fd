"""Fixtures of the planner tests: the shipped model, its shovel and material, a pile."""

from __future__ import annotations

import math

import pytest

from hpinn.checkpoint import default_checkpoint_path
from hpinn.inference import Predictor
from hpinn.physics.config import MaterialConfig, ShovelConfig
from hpinn.planner import ProfileSurface


@pytest.fixture(scope="session")
def predictor() -> Predictor:
    return Predictor.from_checkpoint(default_checkpoint_path())


@pytest.fixture(scope="session")
def shovel(predictor: Predictor) -> ShovelConfig:
    return ShovelConfig.from_dict(predictor.manifest.shovel)


@pytest.fixture(scope="session")
def material(predictor: Predictor) -> MaterialConfig:
    return MaterialConfig.from_dict(predictor.manifest.material)


def bank(
    toe: float = 5.5, floor: float = -11.6, height: float = 4.5, angle_deg: float = 37.0
) -> ProfileSurface:
    """A bank: floor, a face at the angle of repose from the toe, a flat crest."""
    crest = toe + height / math.tan(math.radians(angle_deg))
    return ProfileSurface.from_points(
        [0.0, toe, crest, 30.0], [floor, floor, floor + height, floor + height]
    )

"""Fixtures of the hpinn.data tests."""

from __future__ import annotations

import numpy as np
import pytest

from hpinn.data import DatasetMeta, Split
from hpinn.physics.config import load_material, load_shovel
from tests.data._tables import make_columns


@pytest.fixture
def meta() -> DatasetMeta:
    return DatasetMeta(
        shovel=load_shovel("wk55"),
        material=load_material("ore"),
        dt=None,
        noise=0.05,
        seed=7,
        generator_version="tests",
        split=Split(train=("0", "2"), test=("1",)),
        extra={"note": "hand-made"},
    )


@pytest.fixture
def columns() -> dict[str, np.ndarray]:
    return make_columns()

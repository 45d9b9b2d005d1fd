"""Names that several layers share, each written once (and importable without torch).

* `OUTPUT_NAMES` – the per-step outputs of a load model, in `hpinn.types.LoadPrediction`'s
  field order: the two motor forces, the two digging resistances, the two energies and the
  loaded mass (SI units: N, N, N, N, J, J, kg).
* `TRAINABLE_KINDS` – the model kinds `hpinn.train.fit` trains (``hpinn train --model``, the
  service's training jobs). ``delan``, the generic n-DOF core, is a model kind
  (`hpinn.models.MODEL_FACTORIES`) but not one of these.
* `LR_SCHEDULES` – the learning-rate schedules of `hpinn.train.TrainConfig`.
* `SELECTIONS` – what `hpinn.train.TrainConfig.selection` scores the validation forces on.

The command line reads these for its choices, so this module imports nothing heavy.
"""

from __future__ import annotations

from typing import Literal, get_args

__all__ = [
    "IDENTIFY_MODES",
    "LR_SCHEDULES",
    "OUTPUT_NAMES",
    "SELECTIONS",
    "TEST_SPLITS",
    "TRAINABLE_KINDS",
    "Identify",
    "LrSchedule",
    "OutputName",
    "Selection",
    "TestSplit",
    "TrainableKind",
]

OutputName = Literal[
    "hoist_force",
    "crowd_force",
    "tangential_resistance",
    "normal_resistance",
    "kinetic_energy",
    "potential_energy",
    "loaded_mass",
]
OUTPUT_NAMES: tuple[OutputName, ...] = get_args(OutputName)

TrainableKind = Literal["hpinn", "lstm", "analytical"]
TRAINABLE_KINDS: tuple[TrainableKind, ...] = get_args(TrainableKind)

LrSchedule = Literal["constant", "cosine", "step"]
LR_SCHEDULES: tuple[LrSchedule, ...] = get_args(LrSchedule)

Selection = Literal["motor", "sensed"]
SELECTIONS: tuple[Selection, ...] = get_args(Selection)

TestSplit = Literal["auto", "recorded", "none"]
"""Where the test cycles of a training run come from: ``auto`` (the file's recorded split, else
a drawn test fraction), ``recorded`` (error without one) or ``none`` (train on every cycle)."""
TEST_SPLITS: tuple[TestSplit, ...] = get_args(TestSplit)

Identify = Literal["shovel", "shovel+material"]
"""`TrainConfig.identify` beyond a bool: the rigid body, or the rigid body then the material."""
IDENTIFY_MODES: tuple[Identify, ...] = ("shovel", "shovel+material")

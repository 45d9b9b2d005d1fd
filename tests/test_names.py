"""hpinn.names: each shared name list agrees with the code that uses it."""

from __future__ import annotations

import dataclasses

import pytest

from hpinn.models import MODEL_FACTORIES
from hpinn.names import LR_SCHEDULES, OUTPUT_NAMES, TRAINABLE_KINDS
from hpinn.train import TrainConfig
from hpinn.types import LoadPrediction


def test_output_names_are_the_prediction_fields_in_order() -> None:
    assert tuple(f.name for f in dataclasses.fields(LoadPrediction)) == OUTPUT_NAMES


def test_trainable_kinds_are_model_kinds_that_train_accepts() -> None:
    assert set(TRAINABLE_KINDS) < set(MODEL_FACTORIES)  # delan is a kind, not trainable
    for kind in TRAINABLE_KINDS:
        assert TrainConfig(model_kind=kind).model_kind == kind
    for other in set(MODEL_FACTORIES) - set(TRAINABLE_KINDS):
        with pytest.raises(ValueError, match="model_kind"):
            TrainConfig(model_kind=other)


def test_lr_schedules_are_what_train_accepts() -> None:
    for schedule in LR_SCHEDULES:
        assert TrainConfig(lr_schedule=schedule).lr_schedule == schedule
    with pytest.raises(ValueError, match="lr_schedule"):
        TrainConfig(lr_schedule="linear")  # type: ignore[arg-type]


def test_every_model_kind_has_its_config_class() -> None:
    from hpinn.models import MODEL_CONFIGS

    assert set(MODEL_CONFIGS) == set(MODEL_FACTORIES)
    for kind, config_cls in MODEL_CONFIGS.items():
        config = config_cls()
        assert config_cls.from_dict(config.to_dict()) == config
        with pytest.raises(ValueError, match=f"{config_cls.config_name}: unknown key"):
            config_cls.from_dict({"no_such_option": 1})
        assert kind in config_cls.config_name.lower()

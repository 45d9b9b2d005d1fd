"""Build a model from its manifest entries, and the inverse (for checkpoints)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from hpinn.models._analytical import AnalyticalConfig, AnalyticalModel
from hpinn.models._base import LoadModel
from hpinn.models._config import DictConfig
from hpinn.models._delan_model import DeLaNLoadModel, DeLaNLoadModelConfig
from hpinn.models._hpinn import HPINN, HPINNConfig
from hpinn.models._lstm import LSTMConfig, LSTMForceModel
from hpinn.models._normalisation import Normalisation
from hpinn.physics.config import MaterialConfig, ShovelConfig

__all__ = ["MODEL_CONFIGS", "MODEL_FACTORIES", "build_model", "model_config_dict"]

_Factory = Callable[[dict[str, Any], ShovelConfig, MaterialConfig, Normalisation], LoadModel]


def _hpinn(c: dict[str, Any], s: ShovelConfig, m: MaterialConfig, n: Normalisation) -> LoadModel:
    return HPINN(HPINNConfig.from_dict(c), s, m, n)


def _lstm(c: dict[str, Any], s: ShovelConfig, m: MaterialConfig, n: Normalisation) -> LoadModel:
    return LSTMForceModel(LSTMConfig.from_dict(c), s, m, n)


def _analytical(
    c: dict[str, Any], s: ShovelConfig, m: MaterialConfig, n: Normalisation
) -> LoadModel:
    return AnalyticalModel(AnalyticalConfig.from_dict(c), s, m, n)


def _delan(c: dict[str, Any], s: ShovelConfig, m: MaterialConfig, n: Normalisation) -> LoadModel:
    return DeLaNLoadModel(DeLaNLoadModelConfig.from_dict(c), s, m, n)


#: Every model kind and the factory that builds it from a config dict.
MODEL_FACTORIES: dict[str, _Factory] = {
    HPINN.kind: _hpinn,
    LSTMForceModel.kind: _lstm,
    AnalyticalModel.kind: _analytical,
    DeLaNLoadModel.kind: _delan,
}


#: Every model kind and its config dataclass (``config_cls.from_dict`` / ``config_cls(**options)``).
MODEL_CONFIGS: dict[str, type[DictConfig]] = {
    HPINN.kind: HPINNConfig,
    LSTMForceModel.kind: LSTMConfig,
    AnalyticalModel.kind: AnalyticalConfig,
    DeLaNLoadModel.kind: DeLaNLoadModelConfig,
}


def build_model(
    kind: str,
    config: dict[str, Any],
    shovel: ShovelConfig,
    material: MaterialConfig,
    normalisation: dict[str, Any] | Normalisation,
) -> LoadModel:
    """Construct a model of ``kind`` (untrained weights; load a state dict into it after).

    Args:
        kind: one of :data:`MODEL_FACTORIES` (``"hpinn"``, ``"lstm"``, ``"analytical"``,
            ``"delan"``).
        config: the model's config dict (``model_config_dict`` / the manifest's
            ``architecture``); missing keys take the defaults, unknown keys raise.
        shovel, material: the configurations the model was built for.
        normalisation: a :class:`Normalisation` or its dict (the manifest's ``normalisation``).

    Raises:
        ValueError: unknown ``kind``, or an invalid ``config`` / ``normalisation`` (the message
            names the key).
    """
    if kind not in MODEL_FACTORIES:
        raise ValueError(f"unknown model kind {kind!r}; expected one of {sorted(MODEL_FACTORIES)}")
    norm = (
        normalisation
        if isinstance(normalisation, Normalisation)
        else Normalisation.from_dict(normalisation)
    )
    return MODEL_FACTORIES[kind](config, shovel, material, norm)


def model_config_dict(model: LoadModel) -> dict[str, Any]:
    """The dict that :func:`build_model` takes back as ``config`` for this model."""
    return model.config_dict()

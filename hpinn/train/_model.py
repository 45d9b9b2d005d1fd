"""The model side of a training run: how it is built, and its loss on a batch.

`ModelFactory` builds the model of a run (the default, `DefaultFactory`, uses
``hpinn.models``; tests inject small models). `model_loss` is the model's ``loss(batch)``,
optionally on a batch that is already the model's prepared view (`prepared_view`: the
motion fusion of the whole training set, computed once per run).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, Protocol, cast

import torch
from torch import nn

from hpinn.physics.config import MaterialConfig, ShovelConfig
from hpinn.types import SequenceBatch

__all__ = [
    "DefaultFactory",
    "LossTerms",
    "ModelFactory",
    "as_prepared",
    "model_loss",
    "prepared_view",
]


class LossTerms(Protocol):
    """What a model's ``loss(batch)`` returns (``hpinn.models.LossTerms``)."""

    @property
    def total(self) -> torch.Tensor: ...

    def as_dict(self) -> dict[str, float]: ...


def model_loss(model: nn.Module, batch: SequenceBatch, *, prepared: bool = False) -> LossTerms:
    """The model's loss on ``batch``; ``prepared``: the batch is already the model's view
    (:func:`prepared_view`), so the model's own ``prepared`` is skipped for this call."""
    fn = cast(Callable[[SequenceBatch], LossTerms], model.loss)
    if not prepared:
        return fn(batch)
    with as_prepared(model):
        return fn(batch)


@contextmanager
def as_prepared(model: nn.Module) -> Iterator[None]:
    """Within the block, ``model`` takes every batch as its own prepared view (the batch
    must come from :func:`prepared_view`): its ``prepared`` step is skipped."""
    setattr(model, "prepared", _already_prepared)  # noqa: B010 (shadows the method)
    try:
        yield
    finally:
        del model.prepared


def _already_prepared(batch: SequenceBatch) -> SequenceBatch:
    return batch


def prepared_view(model: nn.Module, batch: SequenceBatch) -> SequenceBatch | None:
    """The model's view of the whole training ``batch`` (held padding, denoised motion:
    ``model.prepared``), computed once per dataset, or None for a model without a motion
    denoiser (``motion_smoothing`` 0: nothing worth caching).

    The fusion of a cycle depends on that cycle alone (its own Δt, length and noise
    estimate), so ``prepared(batch).select(rows)`` equals ``prepared(batch.select(rows))``:
    the minibatches of every epoch are cut from this one view instead of fusing the motion
    of every minibatch again.
    """
    prepare = getattr(model, "prepared", None)
    if not callable(prepare) or float(getattr(model, "motion_smoothing", 0.0)) <= 0:
        return None
    with torch.no_grad():
        return cast(SequenceBatch, prepare(batch))


class ModelFactory(Protocol):
    """Builds the model of a run; the default uses ``hpinn.models``.

    ``normalisation(batch, shovel, material)`` returns the statistics dict of the training
    batch; ``build(kind, config, shovel, material, normalisation)`` the model. The manifest
    records ``architecture(model)`` so that ``hpinn.models.build_model`` rebuilds it.
    """

    def normalisation(
        self, batch: SequenceBatch, shovel: ShovelConfig, material: MaterialConfig
    ) -> dict[str, Any]: ...

    def build(
        self,
        kind: str,
        config: dict[str, Any],
        shovel: ShovelConfig,
        material: MaterialConfig,
        normalisation: dict[str, Any],
    ) -> nn.Module: ...

    def architecture(self, model: nn.Module) -> dict[str, Any]: ...


class DefaultFactory:
    def normalisation(
        self, batch: SequenceBatch, shovel: ShovelConfig, material: MaterialConfig
    ) -> dict[str, Any]:
        from hpinn.models import Normalisation

        result: dict[str, Any] = Normalisation.from_batch(batch, shovel, material).to_dict()
        return result

    def build(
        self,
        kind: str,
        config: dict[str, Any],
        shovel: ShovelConfig,
        material: MaterialConfig,
        normalisation: dict[str, Any],
    ) -> nn.Module:
        from hpinn.models import build_model

        model: nn.Module = build_model(kind, config, shovel, material, normalisation)
        return model

    def architecture(self, model: nn.Module) -> dict[str, Any]:
        from hpinn.models import LoadModel, model_config_dict

        if not isinstance(model, LoadModel):
            raise TypeError(f"expected an hpinn.models.LoadModel, got {type(model).__name__}")
        result: dict[str, Any] = model_config_dict(model)
        return result

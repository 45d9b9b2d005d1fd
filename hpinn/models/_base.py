"""Base class of the load models: configuration, normalisation buffers, the shared contract."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor, nn

from hpinn.models._features import hold_padding, input_features, smooth_motion
from hpinn.models._losses import LossTerms
from hpinn.models._normalisation import Normalisation
from hpinn.physics._tensor import numpy_path
from hpinn.physics.config import MaterialConfig, ShovelConfig
from hpinn.types import LoadPrediction, SequenceBatch

__all__ = ["LoadModel", "zero_padding"]


class LoadModel(nn.Module, ABC):
    """A load model of the shovel: SI sequences in, :class:`~hpinn.types.LoadPrediction` out.

    Subclasses set ``kind``, hold a frozen config dataclass in ``self.config`` (with
    ``to_dict``) and implement :meth:`forward` and :meth:`loss`. The normalisation statistics
    are registered buffers (``norm_<field>``), so the weights file alone reproduces the model.

    Class attributes:
        kind: the manifest's model kind.
        requires_training: False for a model fitted in closed form (``fit(batch)``), not by a
            gradient-based loop.
    """

    kind: ClassVar[str]
    requires_training: ClassVar[bool] = True

    config: Any
    norm_input_mean: Tensor
    norm_input_scale: Tensor
    norm_force_mean: Tensor
    norm_force_scale: Tensor
    norm_generalized_scale: Tensor
    norm_power_scale: Tensor
    norm_resistance_scale: Tensor
    norm_mass_scale: Tensor

    def __init__(
        self, shovel: ShovelConfig, material: MaterialConfig, normalisation: Normalisation
    ) -> None:
        super().__init__()
        self.shovel = shovel
        self.material = material
        self.normalisation = normalisation
        for name, value in normalisation.tensors().items():
            self.register_buffer(f"norm_{name}", value)

    @property
    def sheave(self) -> tuple[float, float]:
        """Boom-point sheave S = (S_x, S_y) relative to O (m)."""
        return (self.shovel.sheave_x, self.shovel.sheave_y)

    @property
    def motion_smoothing(self) -> float:
        """Window (s) of the motion denoiser applied to q, q̇, q̈ before the physics (0: none)."""
        return float(getattr(self.config, "motion_smoothing", 0.0))

    def prepared(self, batch: SequenceBatch) -> SequenceBatch:
        """``batch`` with held padding and, when configured, smoothed motion (the model's view).

        See :func:`hpinn.models._features.smooth_motion`; every output of a model is computed
        from this view, so training and inference treat the measured motion alike.
        """
        return smooth_motion(hold_padding(batch), self.motion_smoothing)

    def normalised_inputs(self, batch: SequenceBatch) -> Tensor:
        """x̃ = (x − mean) / scale for x = [ψ, r, ψ̇, ṙ, ψ̈, r̈, d], ``(B, T, 7)``."""
        mean, scale = self.norm_input_mean, self.norm_input_scale
        q, qd, qdd, depth = batch.q, batch.qd, batch.qdd, batch.depth
        one_dtype = q.dtype == qd.dtype == qdd.dtype == depth.dtype == scale.dtype == mean.dtype
        if one_dtype and numpy_path(depth, q, qd, qdd, mean, scale):
            # a short window without a graph: the same three operations in NumPy
            x = np.concatenate([q.numpy(), qd.numpy(), qdd.numpy(), depth.numpy()[..., None]], -1)
            x -= mean.numpy()
            x /= scale.numpy()
            return torch.from_numpy(x)
        return (input_features(batch) - mean) / scale

    @staticmethod
    def _check_batch(batch: SequenceBatch, *, need_forces: bool) -> None:
        if need_forces and batch.motor_forces is None:
            raise ValueError(
                "loss(batch) needs batch.motor_forces (measured hoist and crowd forces)"
            )

    @abstractmethod
    def forward(
        self, batch: SequenceBatch, material: MaterialConfig | None = None
    ) -> LoadPrediction:
        """Predict the loads of every step (padded steps are zero).

        Args:
            batch: SI sequences; ``motor_forces`` are not needed.
            material: overrides the model's McKyes material at inference (ignored by models
                without a resistance model).
        """

    @abstractmethod
    def loss(self, batch: SequenceBatch) -> LossTerms:
        """Named loss terms of a training batch (needs ``batch.motor_forces``)."""

    def config_dict(self) -> dict[str, Any]:
        """The architecture/config dict of the manifest."""
        result: dict[str, Any] = self.config.to_dict()
        return result


def zero_padding(x: Tensor, mask: Tensor) -> Tensor:
    """Set the padded steps of a ``(B, T)`` output to zero (``x`` itself when none is padded)."""
    if bool(mask.all()):
        return x
    return torch.where(mask, x, torch.zeros_like(x))

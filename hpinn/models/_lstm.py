"""The pure data-driven baseline (paper §5.1): two LSTM layers + a linear layer -> hoist, crowd."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from torch import nn

from hpinn.models._base import LoadModel, zero_padding
from hpinn.models._config import DictConfig
from hpinn.models._features import FEATURE_NAMES, hold_padding
from hpinn.models._losses import LossTerms, supervised_force_loss, weight_regulariser
from hpinn.models._nets import lstm_outputs
from hpinn.models._normalisation import Normalisation
from hpinn.physics.config import MaterialConfig, ShovelConfig
from hpinn.types import LoadPrediction, SequenceBatch

__all__ = ["LSTMConfig", "LSTMForceModel"]


@dataclass(frozen=True)
class LSTMConfig(DictConfig):
    """Architecture and loss of the LSTM baseline.

    Attributes:
        hidden: LSTM width (64: small enough for the service's latency budget).
        layers: stacked LSTM layers (2, as the paper's baseline).
        regulariser: λ of the weight penalty λΣw² (0: plain MSE as the paper).
    """

    config_name: ClassVar[str] = "lstm config"

    hidden: int = 64
    layers: int = 2
    regulariser: float = 0.0

    def __post_init__(self) -> None:
        if self.hidden < 1 or self.layers < 1:
            raise ValueError("LSTMConfig.hidden and LSTMConfig.layers must be >= 1")
        if self.regulariser < 0:
            raise ValueError(f"LSTMConfig.regulariser must be >= 0, got {self.regulariser}")


class LSTMForceModel(LoadModel):
    """F̂ = force_mean + force_scale · Linear(LSTM(x̃)), x̃ the normalised [ψ, r, ψ̇, ṙ, ψ̈, r̈, d].

    Trained by the MSE of the normalised hoist and crowd forces. It has no physics and cannot
    estimate the latent F_t, F_n, energies or loaded mass (those outputs are None).
    """

    kind: ClassVar[str] = "lstm"

    def __init__(
        self,
        config: LSTMConfig,
        shovel: ShovelConfig,
        material: MaterialConfig,
        normalisation: Normalisation,
    ) -> None:
        super().__init__(shovel, material, normalisation)
        self.config = config
        self.lstm = nn.LSTM(len(FEATURE_NAMES), config.hidden, config.layers, batch_first=True)
        self.head = nn.Linear(config.hidden, 2)

    def forward(
        self, batch: SequenceBatch, material: MaterialConfig | None = None
    ) -> LoadPrediction:
        """Hoist and crowd forces (N), ``(B, T)`` each; ``material`` is ignored (no physics)."""
        held = hold_padding(batch)
        h = lstm_outputs(self.lstm, self.normalised_inputs(held))  # (B, T, hidden)
        forces = self.norm_force_mean + self.norm_force_scale * self.head(h)  # (B, T, 2)
        return LoadPrediction(
            hoist_force=zero_padding(forces[..., 0], batch.mask),
            crowd_force=zero_padding(forces[..., 1], batch.mask),
        )

    def loss(self, batch: SequenceBatch) -> LossTerms:
        """MSE of the normalised motor forces (+ λΣw² when configured)."""
        self._check_batch(batch, need_forces=True)
        held = hold_padding(batch)
        assert held.motor_forces is not None
        pred = self.forward(held).motor_forces
        mse = supervised_force_loss(
            pred, held.motor_forces, self.norm_force_mean, self.norm_force_scale, batch.mask
        )
        reg = weight_regulariser(self.parameters(), self.config.regulariser)
        return LossTerms(total=mse + reg, supervised=mse, regulariser=reg)

"""Kind ``"delan"``: the feed-forward DeLaN of Lutter et al. used as a shovel load model.

The dynamic part is a configuration-only :class:`~hpinn.models._delan.DeLaN` (no history: it
cannot see the load growing), the tangential resistance is the physics McKyes F_t and there is
no F_n network (F_n = 0). It is the ablation that separates what the history-dependent mass
matrix and the F_n network of the HPINN bring:

    Q_motor = τ_DeLaN(q, q̇, q̈) − Q_res(F_t, 0),    [F_r, F_h] from Q_motor (Eq. 17 inverted)

trained with the same J_d and J_e as the HPINN (:mod:`hpinn.models._losses`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch

from hpinn.models._base import LoadModel, zero_padding
from hpinn.models._config import DictConfig
from hpinn.models._delan import DeLaN, DeLaNConfig
from hpinn.models._features import hold_padding
from hpinn.models._losses import (
    LossTerms,
    energy_loss,
    lagrangian_loss,
    total_loss,
    weight_regulariser,
)
from hpinn.models._nets import Activation
from hpinn.models._normalisation import Normalisation
from hpinn.models._tangential import TangentialResistance
from hpinn.physics import dynamics, kinematics
from hpinn.physics.config import MaterialConfig, ShovelConfig
from hpinn.types import LoadPrediction, SequenceBatch

__all__ = ["DeLaNLoadModel", "DeLaNLoadModelConfig"]


@dataclass(frozen=True)
class DeLaNLoadModelConfig(DictConfig):
    """Architecture and loss weights of the ``"delan"`` load model.

    Attributes:
        hidden, layers, activation, diagonal_shift: of the two DeLaN networks.
        alpha, eta, regulariser: weights of J_d, J_e and λ of λΣw² (Eqs. 11, 15).
    """

    config_name: ClassVar[str] = "delan config"

    hidden: int = 64
    layers: int = 2
    activation: Activation = "softplus"
    diagonal_shift: float = 1e-3
    alpha: float = 1.0
    eta: float = 1.0
    regulariser: float = 1e-7

    def __post_init__(self) -> None:
        DeLaNConfig(hidden=self.hidden, layers=self.layers, diagonal_shift=self.diagonal_shift)
        for name in ("alpha", "eta", "regulariser"):
            if getattr(self, name) < 0:
                raise ValueError(f"DeLaNLoadModelConfig.{name} must be >= 0")


class DeLaNLoadModel(LoadModel):
    """Feed-forward DeLaN + McKyes F_t for the shovel (see the module docstring)."""

    kind: ClassVar[str] = "delan"

    def __init__(
        self,
        config: DeLaNLoadModelConfig,
        shovel: ShovelConfig,
        material: MaterialConfig,
        normalisation: Normalisation,
    ) -> None:
        super().__init__(shovel, material, normalisation)
        self.config = config
        self.delan = DeLaN(
            DeLaNConfig(
                n_dof=2,
                hidden=config.hidden,
                layers=config.layers,
                activation=config.activation,
                diagonal_shift=config.diagonal_shift,
            ),
            q_mean=torch.tensor(normalisation.input_mean[:2]),
            q_scale=torch.tensor(normalisation.input_scale[:2]),
            mass_scale=torch.tensor(normalisation.mass_scale),
            potential_scale=normalisation.generalized_scale[0],
        )
        self.tangential = TangentialResistance(material, shovel, learnable=False, bound=0.5)

    def forward(
        self, batch: SequenceBatch, material: MaterialConfig | None = None
    ) -> LoadPrediction:
        """Hoist, crowd, F_t (F_n = 0), T and V per step (padded steps are zero)."""
        held = hold_padding(batch)
        q, qd = held.q, held.qd
        terms = self.delan.inverse_dynamics(q, qd, held.qdd)
        f_t = self._tangential(held, material)
        q_res = dynamics.resistance_generalized_force(
            q, qd, f_t, torch.zeros_like(f_t), self.shovel.dipper_length
        )
        motor = dynamics.motor_forces_from_generalized(q, terms.tau - q_res, self.sheave)
        m = batch.mask
        return LoadPrediction(
            hoist_force=zero_padding(motor.hoist, m),
            crowd_force=zero_padding(motor.crowd, m),
            tangential_resistance=zero_padding(f_t, m),
            normal_resistance=torch.zeros_like(f_t),
            kinetic_energy=zero_padding(terms.T, m),
            potential_energy=zero_padding(terms.V, m),
        )

    def _tangential(self, held: SequenceBatch, material: MaterialConfig | None) -> torch.Tensor:
        q, qd = held.q, held.qd
        speed = kinematics.tip_velocity(
            q[..., 0], q[..., 1], qd[..., 0], qd[..., 1], self.shovel.dipper_length
        ).norm(dim=-1)
        result: torch.Tensor = self.tangential(held.depth, speed, material)
        return result

    def loss(self, batch: SequenceBatch) -> LossTerms:
        """J = α J_d + η J_e + λΩ with τ_M = Q_motor(measured) + Q_res(F_t, 0)."""
        self._check_batch(batch, need_forces=True)
        held = hold_padding(batch)
        assert held.motor_forces is not None
        q, qd = held.q, held.qd
        terms = self.delan.inverse_dynamics(q, qd, held.qdd)
        f_t = self._tangential(held, None)
        q_res = dynamics.resistance_generalized_force(
            q, qd, f_t, torch.zeros_like(f_t), self.shovel.dipper_length
        )
        f = held.motor_forces
        tau_m = dynamics.motor_generalized_force(q, f[..., 0], f[..., 1], self.sheave) + q_res
        mask = batch.mask
        j_d = lagrangian_loss(terms.tau, tau_m, self.norm_generalized_scale, mask)
        j_e = energy_loss(qd, terms.tau, tau_m, self.norm_power_scale, mask)
        reg = weight_regulariser(self.parameters(), self.config.regulariser)
        total = total_loss(j_d, j_e, reg, alpha=self.config.alpha, eta=self.config.eta)
        return LossTerms(total=total, data=j_d, energy=j_e, regulariser=reg)

"""The classical analytical method (paper §5): nominal rigid body, swept-volume load, F_n = k F_t.

Per step (conventions §2, §3):

    m_t, ṁ_t = swept-volume loaded mass (hpinn.physics.loading: dV/dt = ω d |v|, capped)
    Q        = rigid-body inverse dynamics with m_d = m_0 + m_t and ṁ_t (hpinn.physics.dynamics)
    F_t      = McKyes(d, |v|; material)          (hpinn.physics.soil)
    F_n      = k F_t                             (the classical proportionality)
    Q_motor  = Q − Q_res(F_t, k F_t),  [F_r, F_h] from Q_motor (Eq. 17 inverted)

k is the only fitted number: :meth:`AnalyticalModel.fit` solves the least-squares problem
min_k mean Σ_j ((Q_motor,j(k) − Q_meas,j) / s_j)² in closed form (Q_motor is affine in k), with
s the per-coordinate scales of the normalisation. No gradient training.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import torch
from torch import Tensor

from hpinn.models._base import LoadModel, zero_padding
from hpinn.models._config import DictConfig
from hpinn.models._losses import LossTerms, lagrangian_loss
from hpinn.models._normalisation import Normalisation
from hpinn.models._tangential import MODEL_WEDGE_SEARCH
from hpinn.physics import dynamics, kinematics, loading, soil
from hpinn.physics.config import MaterialConfig, ShovelConfig
from hpinn.types import LoadPrediction, SequenceBatch

__all__ = ["AnalyticalConfig", "AnalyticalFit", "AnalyticalModel"]


@dataclass(frozen=True)
class AnalyticalConfig(DictConfig):
    """Settings of the analytical method.

    Attributes:
        normal_ratio: k of F_n = k F_t before :meth:`AnalyticalModel.fit` (0.3: a common
            rule-of-thumb value); ``fit`` replaces it (the fitted k is a buffer in the weights).
        motion_smoothing: window (s) of the motion denoiser applied before the physics
            (default 2 s; 0: off), as the HPINN's option of the same name.
    """

    config_name: ClassVar[str] = "analytical config"

    normal_ratio: float = 0.3
    motion_smoothing: float = 2.0

    def __post_init__(self) -> None:
        if self.motion_smoothing < 0:
            raise ValueError(
                f"AnalyticalConfig.motion_smoothing must be >= 0, got {self.motion_smoothing}"
            )


class AnalyticalFit(NamedTuple):
    """Result of :meth:`AnalyticalModel.fit`.

    Attributes:
        normal_ratio: the fitted k (dimensionless).
        samples: number of real samples used.
        data_loss: J_d of the fitted model on the fitting batch (dimensionless).
    """

    normal_ratio: float
    samples: int
    data_loss: float


class _Terms(NamedTuple):
    q_rigid: Tensor  # (B, T, 2) rigid-body Q with the swept-volume load
    q_tangential: Tensor  # (B, T, 2) Q_res(F_t, 0)
    q_normal_unit: Tensor  # (B, T, 2) Q_res(0, F_t): the generalized force per unit k
    f_t: Tensor
    loaded_mass: Tensor
    kinetic: Tensor
    potential: Tensor


class AnalyticalModel(LoadModel):
    """The classical analytical method (see the module docstring)."""

    kind: ClassVar[str] = "analytical"
    requires_training: ClassVar[bool] = False
    normal_ratio: Tensor

    def __init__(
        self,
        config: AnalyticalConfig,
        shovel: ShovelConfig,
        material: MaterialConfig,
        normalisation: Normalisation,
    ) -> None:
        super().__init__(shovel, material, normalisation)
        self.config = config
        self.register_buffer("normal_ratio", torch.tensor(float(config.normal_ratio)))

    def _terms(self, held: SequenceBatch, material: MaterialConfig | None) -> _Terms:
        used = material if material is not None else self.material
        s = self.shovel
        q, qd = held.q, held.qd
        speed = kinematics.tip_velocity(
            q[..., 0], q[..., 1], qd[..., 0], qd[..., 1], s.dipper_length
        ).norm(dim=-1)
        f_t = soil.mckyes_resistance(
            held.depth, speed, used, s.dipper_width, gravity=s.gravity, search=MODEL_WEDGE_SEARCH
        ).total
        load = loading.loaded_mass(
            held.depth, speed, held.dt, width=s.dipper_width, density=used.density,
            capacity=s.dipper_capacity,
        )  # fmt: skip
        masses = dynamics.ShovelMasses.from_config(s, loaded_mass=load.mass)
        q_rigid = dynamics.inverse_dynamics(q, qd, held.qdd, masses, m_d_dot=load.rate)
        zero = torch.zeros_like(f_t)
        return _Terms(
            q_rigid=q_rigid,
            q_tangential=dynamics.resistance_generalized_force(q, qd, f_t, zero, s.dipper_length),
            q_normal_unit=dynamics.resistance_generalized_force(q, qd, zero, f_t, s.dipper_length),
            f_t=f_t,
            loaded_mass=load.mass,
            kinetic=dynamics.kinetic_energy(q, qd, masses),
            potential=dynamics.potential_energy(q, masses),
        )

    def _motor(self, terms: _Terms) -> Tensor:
        return terms.q_rigid - terms.q_tangential - self.normal_ratio * terms.q_normal_unit

    def fit(self, batch: SequenceBatch) -> AnalyticalFit:
        """Fit k by least squares on a training batch (closed form) and store it.

        With R = Q − Q_res(F_t, 0) − Q_meas and G = Q_res(0, F_t), Q_motor(k) − Q_meas = R − k G,
        so k = Σ (R/s)·(G/s) / Σ |G/s|² over the real samples.

        Raises:
            ValueError: when the batch has no motor forces, or no sample in the pile (G = 0).
        """
        self._check_batch(batch, need_forces=True)
        held = self.prepared(batch)
        assert held.motor_forces is not None
        with torch.no_grad():
            terms = self._terms(held, None)
            f = held.motor_forces
            q_meas = dynamics.motor_generalized_force(held.q, f[..., 0], f[..., 1], self.sheave)
            scale = self.norm_generalized_scale
            residual = ((terms.q_rigid - terms.q_tangential - q_meas) / scale)[batch.mask]
            unit = (terms.q_normal_unit / scale)[batch.mask]
            denominator = unit.square().sum()
            if float(denominator) == 0.0:
                raise ValueError(
                    "AnalyticalModel.fit: no sample of the batch is in the pile (depth > 0 with "
                    "the tip moving), so F_n = k F_t leaves k undetermined; fit on digging data"
                )
            k = (residual * unit).sum() / denominator
            self.normal_ratio.copy_(k.to(self.normal_ratio.dtype))
            data_loss = float(self.loss(batch).total)
        return AnalyticalFit(float(k), int(batch.mask.sum()), data_loss)

    def forward(
        self, batch: SequenceBatch, material: MaterialConfig | None = None
    ) -> LoadPrediction:
        """Hoist, crowd, F_t, F_n = k F_t, T, V and the swept-volume loaded mass per step."""
        held = self.prepared(batch)
        terms = self._terms(held, material)
        motor = dynamics.motor_forces_from_generalized(held.q, self._motor(terms), self.sheave)
        m = batch.mask
        return LoadPrediction(
            hoist_force=zero_padding(motor.hoist, m),
            crowd_force=zero_padding(motor.crowd, m),
            tangential_resistance=zero_padding(terms.f_t, m),
            normal_resistance=zero_padding(self.normal_ratio * terms.f_t, m),
            kinetic_energy=zero_padding(terms.kinetic, m),
            potential_energy=zero_padding(terms.potential, m),
            loaded_mass=zero_padding(terms.loaded_mass, m),
        )

    def loss(self, batch: SequenceBatch) -> LossTerms:
        """J_d of the current k (no trainable parameter: ``total`` carries no gradient)."""
        self._check_batch(batch, need_forces=True)
        held = self.prepared(batch)
        assert held.motor_forces is not None
        terms = self._terms(held, None)
        f = held.motor_forces
        q_meas = dynamics.motor_generalized_force(held.q, f[..., 0], f[..., 1], self.sheave)
        j_d = lagrangian_loss(self._motor(terms), q_meas, self.norm_generalized_scale, batch.mask)
        return LossTerms(total=j_d, data=j_d)

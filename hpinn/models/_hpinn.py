"""The HPINN inverse model (paper §3, Fig. 7): extended DeLaN + McKyes F_t + F_n network.

Per step, with q = [ψ, r] (conventions §2):

    Q_dyn   = f⁻¹(x₀ … x_t)                      extended DeLaN (growing-load Lagrange form)
    F_t     = McKyes(d, |v_tip|; material)        hpinn.physics.soil (Eqs. 2–5, errata 1–3)
    F_n     = f_θ(x₀ … x_t)                       LSTM network, physically constrained
    Q_res   = [(r + L_d) n·F_res, u·F_res],  F_res = −F_t v̂ + F_n n̂    (conventions §2, erratum 5)
    Q_motor = Q_dyn − Q_res                       (the motors supply what the load does not)
    [F_r, F_h] = motor_forces_from_generalized(q, Q_motor)                  (Eq. 17 inverted)

Training minimises J = α J_d + η J_e + λΩ (Eq. 15) with τ_M = Q_motor(measured F_r, F_h) +
Q_res(F_t, F_n); see :mod:`hpinn.models._losses` for each term. An optional weak supervised
term (MSE of the normalised predicted motor forces) is off by default.

Two optional learned drive effects (``drive_friction``, ``sensor_lag``; off by default,
:mod:`hpinn.models._drives`): the motors deliver [F_r, F_h] + F_f (gear-train friction), and
the loss compares the first-order lag of the predicted motor forces with the measured ones.
An optional learned factor on the McKyes force (``tangential_correction``, off by default,
:mod:`hpinn.models._tangential_correction`): F_t = (1 + b tanh z) McKyes(d, |v_tip|), z from
the cut inputs' history.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar, Literal, NamedTuple

import torch
from torch import Tensor

from hpinn.models._base import LoadModel, zero_padding
from hpinn.models._config import DictConfig
from hpinn.models._drives import DriveEffects
from hpinn.models._extended_delan import DynamicsStructure, ExtendedDeLaN
from hpinn.models._features import FEATURE_NAMES, PreparedBatch
from hpinn.models._losses import (
    LossTerms,
    energy_loss,
    lagrangian_loss,
    masked_mean,
    supervised_force_loss,
    total_loss,
    weight_regulariser,
)
from hpinn.models._nets import Activation
from hpinn.models._normal import NORMAL_FORMS, NormalForm, NormalResistanceNet, NormalSign
from hpinn.models._normalisation import Normalisation
from hpinn.models._tangential import TangentialResistance
from hpinn.models._tangential_correction import TangentialCorrectionNet
from hpinn.physics import dynamics
from hpinn.physics._tensor import numpy_path
from hpinn.physics.config import MaterialConfig, ShovelConfig
from hpinn.physics.correction import corrected_tangential, correction_prior
from hpinn.physics.loading import loaded_mass
from hpinn.types import LoadPrediction, SequenceBatch

__all__ = ["HPINN", "HPINNConfig", "HPINNOutput"]


NormalInputs = Literal["motion", "cut"]
"""What the F_n network reads (`HPINNConfig.normal_inputs`)."""


@dataclass(frozen=True)
class HPINNConfig(DictConfig):
    """Architecture and loss weights of the HPINN.

    Attributes:
        hidden: width of every LSTM and head layer (64 keeps a 256-window batch in budget).
        delan_lstm_layers: LSTM layers of the extended DeLaN's history encoder.
        head_layers: hidden layers of the mass-matrix and potential heads.
        head_activation: heads' non-linearity (smooth: their Jacobian enters the equations).
        diagonal_shift: ε added to the softplus diagonal of L (H positive definite).
        structure: the extended DeLaN's structure, ``"rigid-load"`` (default: rigid body with a
            learned loaded mass), ``"rigid+delan"`` or ``"delan"`` (see
            :mod:`hpinn.models._extended_delan`).
        normal_lstm_layers: LSTM layers of the F_n network (2, paper §4.3).
        normal_sign: ``"nonnegative"`` (F_n ≥ 0 along n̂, conventions §2) or ``"free"``.
        normal_form: ``"ratio"`` (F_n = F_t · k(history), the default), ``"scaled"`` (F_n =
            F_scale · gate(d) · net, the paper's direct form) or ``"ratio+bearing"`` (F_n =
            F_t · k₀ + ω γ g L_d d · k₁, a cutting part and a bearing part that does not scale
            with F_t; docs/model.md, "Normal resistance"); see
            :class:`hpinn.models._normal.NormalResistanceNet`.
        gate_depth: d₀ of the F_n contact gate tanh(d/d₀), as a fraction of the dipper length.
        motion_smoothing: window (s) of the motion denoiser applied to the measured ψ, r and
            their derivatives before every physics term (default 2 s; 0: off): least-squares
            fusion of q, q̇, q̈ (:func:`hpinn.physics.fusion.fuse_motion`); it keeps the
            sensors' per-sample noise out of the gravity, inertia and McKyes terms
            (:func:`hpinn.models._features.smooth_motion`).
        learn_material: learn the McKyes material within bounds (else fixed from the data).
        material_bound: relative half-width of the learnable bounds (0.5: nominal ×[0.5, 1.5]).
        alpha: α, weight of J_d (Eq. 15).
        eta: η, weight of J_e (Eq. 15).
        regulariser: λ of λΣw² (Eq. 11).
        supervised: weight of the optional supervised motor-force MSE (0: off, the default).
        drive_friction: learn a friction law per drive, F_f = tanh(v/v_s)(F_c + μ|F|) + b v
            (:mod:`hpinn.models._drives`); the predicted motor forces include it.
        sensor_lag: learn a first-order lag τ per drive of the measured motor forces; the
            loss compares the lagged predictions with the measurements, the predictions
            themselves stay un-lagged.
        friction_speed: v_s (m/s) of the friction's smooth sign tanh(v/v_s).
        friction_viscous: learn the viscous part b v of the drive friction (True, the
            default); False: b = 0, F_f = tanh(v/v_s)(F_c + μ|F|) — a Coulomb + gear-mesh law
            without the viscous term that can take over load-proportional friction while the
            hoist winds in at a near-constant speed (docs/model.md, "Drive friction and sensor
            lag"; docs/results.md, "Field-like scenario", fifth round).
        normal_inputs: what the F_n network reads: ``"motion"`` (default: the whole x̃ =
            [ψ, r, ψ̇, ṙ, ψ̈, r̈, d]) or ``"cut"`` (x̃ without the joint positions ψ, r: the
            contact force then depends on the cut, its depth, speed and their history, not on
            where the handle is). Under heavy noise the fused positions keep a per-cycle offset
            (the mean of the noisy samples, σ/√N) that the velocities cannot remove; ``"cut"``
            keeps it out of F_n (docs/results.md, "25 % noise").
        out_of_pile_weight: w_o, weight of the samples out of the pile (d = 0) in J_d
            relative to those in it (1, the default: J_d as in Eq. 11). Out of the pile F_t =
            F_n = 0, so those samples see the rigid body, the drive friction and the lag
            without the resistance: w_o > 1 lets them separate the load-proportional friction
            from the loaded mass (docs/model.md, "Out-of-pile weight").
        loaded_mass_prior: ε, weight of a prior of the learned loaded mass on the swept-volume
            mass of the nominal material (0, the default: off): ε · mean_{i,t}((m̂_t −
            m_t^swept)/(γ V_cap))², m_t^swept = :func:`hpinn.physics.loading.loaded_mass`
            (ω d |v| γ integrated, capped at γ V_cap), as the analytical method's load
            (docs/model.md, "Loaded-mass prior").
        loaded_mass_prior_efficiency: e_p ∈ (0, 1], the share of the swept material that the
            prior assumes stays in the dipper (1, the default: all of it): m_t^swept is then
            the swept-volume mass at density e_p γ, capped at γ V_cap as before. A dipper
            spills part of what it cuts (fill efficiency, a handbook figure of the material
            and the shovel), so e_p = 1 makes the prior, and with it the loaded mass, heavy by
            1/e (docs/results.md, "Field-like scenario", fifth round).
        tangential_correction: b, the bound of a learned correction of the McKyes F_t (0, the
            default: off): F̃_t = k F_t^McKyes, k = 1 + b tanh(z) ∈ (1 − b, 1 + b) from a causal
            LSTM over the cut inputs [ψ̇, ṙ, ψ̈, r̈, d] that starts at k = 1
            (:mod:`hpinn.models._tangential_correction`,
            :func:`hpinn.physics.correction.bounded_factor`); in [0, 1). The model's F_t, the
            base of the ``"ratio"`` F_n and Q_res all use F̃_t (docs/model.md, "Tangential
            correction").
        tangential_correction_prior: weight of ε_k · mean_{d>0}((k − 1)²) in J, which keeps the
            factor near 1 where the data do not ask for more (0, the default).
    """

    config_name: ClassVar[str] = "hpinn config"

    hidden: int = 64
    delan_lstm_layers: int = 1
    head_layers: int = 2
    head_activation: Activation = "tanh"
    diagonal_shift: float = 1e-3
    structure: DynamicsStructure = "rigid-load"
    normal_lstm_layers: int = 2
    normal_sign: NormalSign = "nonnegative"
    normal_form: NormalForm = "ratio"
    gate_depth: float = 0.05
    motion_smoothing: float = 2.0
    learn_material: bool = False
    material_bound: float = 0.5
    alpha: float = 1.0
    eta: float = 1.0
    regulariser: float = 1e-7
    supervised: float = 0.0
    drive_friction: bool = False
    sensor_lag: bool = False
    friction_speed: float = 0.02
    friction_viscous: bool = True
    normal_inputs: NormalInputs = "motion"
    out_of_pile_weight: float = 1.0
    loaded_mass_prior: float = 0.0
    loaded_mass_prior_efficiency: float = 1.0
    tangential_correction: float = 0.0  # off: F_t is the McKyes force of the material
    tangential_correction_prior: float = 0.0

    def __post_init__(self) -> None:
        for name in ("hidden", "delan_lstm_layers", "head_layers", "normal_lstm_layers"):
            if getattr(self, name) < 1:
                raise ValueError(f"HPINNConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("diagonal_shift", "gate_depth", "friction_speed", "out_of_pile_weight"):
            if not getattr(self, name) > 0 or not math.isfinite(getattr(self, name)):
                raise ValueError(f"HPINNConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("alpha", "eta", "regulariser", "supervised", "motion_smoothing",
                     "loaded_mass_prior", "tangential_correction_prior"):  # fmt: skip
            if not getattr(self, name) >= 0 or not math.isfinite(getattr(self, name)):
                raise ValueError(f"HPINNConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.normal_inputs not in ("motion", "cut"):
            raise ValueError(
                f"HPINNConfig.normal_inputs must be 'motion' or 'cut', got {self.normal_inputs!r}"
            )
        if self.normal_form not in NORMAL_FORMS:
            raise ValueError(
                f"HPINNConfig.normal_form must be one of {', '.join(NORMAL_FORMS)}, "
                f"got {self.normal_form!r}"
            )
        if not 0.0 < self.loaded_mass_prior_efficiency <= 1.0:
            raise ValueError(
                "HPINNConfig.loaded_mass_prior_efficiency must be in (0, 1], got "
                f"{self.loaded_mass_prior_efficiency}"
            )
        if not 0.0 <= self.tangential_correction < 1.0:
            raise ValueError(
                "HPINNConfig.tangential_correction must be in [0, 1), got "
                f"{self.tangential_correction}"
            )
        if not 0.0 < self.material_bound < 1.0:
            raise ValueError(
                f"HPINNConfig.material_bound must be in (0, 1), got {self.material_bound}"
            )


class HPINNOutput(NamedTuple):
    """Every per-step quantity of the HPINN (SI units; padded steps hold meaningless values).

    Attributes:
        dynamic_force: ``(B, T, 2)`` Q_dyn [N·m, N].
        resistance_force: ``(B, T, 2)`` Q_res [N·m, N].
        motor_force: ``(B, T, 2)`` Q_motor = Q_dyn − Q_res [N·m, N].
        hoist_force, crowd_force: ``(B, T)`` F_r, F_h (N).
        tangential_resistance, normal_resistance: ``(B, T)`` F_t, F_n (N).
        kinetic_energy, potential_energy: ``(B, T)`` T, V (J).
        loaded_mass: ``(B, T)`` m_t estimate (kg).
        drive_friction: ``(B, T, 2)`` F_f of the hoist and crowd drives (N), included in
            ``hoist_force``/``crowd_force`` (not in ``motor_force``, the mechanism's side);
            None without the ``drive_friction`` option.
        tangential_factor: ``(B, T)`` k of the learned F_t correction (F_t = k F_t^McKyes);
            None without the ``tangential_correction`` option.
    """

    dynamic_force: Tensor
    resistance_force: Tensor
    motor_force: Tensor
    hoist_force: Tensor
    crowd_force: Tensor
    tangential_resistance: Tensor
    normal_resistance: Tensor
    kinetic_energy: Tensor
    potential_energy: Tensor
    loaded_mass: Tensor
    drive_friction: Tensor | None = None
    tangential_factor: Tensor | None = None


class HPINN(LoadModel):
    """Hybrid physics-informed network of Fu et al. (see the module docstring)."""

    kind: ClassVar[str] = "hpinn"

    def __init__(
        self,
        config: HPINNConfig,
        shovel: ShovelConfig,
        material: MaterialConfig,
        normalisation: Normalisation,
    ) -> None:
        super().__init__(shovel, material, normalisation)
        self.config = config
        n_in = len(FEATURE_NAMES)
        self.delan = ExtendedDeLaN(
            n_in,
            config.hidden,
            config.delan_lstm_layers,
            config.head_layers,
            config.head_activation,
            config.diagonal_shift,
            config.structure,
        )
        self.normal = NormalResistanceNet(
            n_in - (2 if config.normal_inputs == "cut" else 0),
            config.hidden,
            config.normal_lstm_layers,
            config.normal_sign,
            config.normal_form,
        )
        self.tangential = TangentialResistance(
            material, shovel, learnable=config.learn_material, bound=config.material_bound
        )
        self.tangential_correction: TangentialCorrectionNet | None = None
        if config.tangential_correction > 0:
            self.tangential_correction = TangentialCorrectionNet(
                n_in - 2, config.hidden, config.tangential_correction
            )
        self.drives: DriveEffects | None = None
        if config.drive_friction or config.sensor_lag:
            self.drives = DriveEffects(
                friction=config.drive_friction,
                lag=config.sensor_lag,
                smoothing_speed=config.friction_speed,
                viscous=config.friction_viscous,
            )

    def evaluate(self, batch: SequenceBatch, material: MaterialConfig | None = None) -> HPINNOutput:
        """All per-step quantities of ``batch`` (held padding; see :class:`HPINNOutput`)."""
        if material is None:
            return self._evaluate(self.prepared(batch), material)
        # a material override: the view's F_t of the model's own material would be wasted
        held = batch if isinstance(batch, PreparedBatch) else self._view(batch, tangential=False)
        return self._evaluate(held, material)

    def prepared(self, batch: SequenceBatch) -> PreparedBatch:
        """The model's view of ``batch`` (:meth:`LoadModel.prepared`) with what depends on
        its motion alone attached: the rigid-body, resistance and motor terms
        (:func:`hpinn.physics.dynamics.motion_terms`) and, for a fixed material, the McKyes
        F_t — a training run computes them once for the whole dataset."""
        return self._view(batch, tangential=True)

    def _view(self, batch: SequenceBatch, *, tangential: bool) -> PreparedBatch:
        held = super().prepared(batch)
        terms = self._motion_terms(held)
        f_t = None
        if tangential and not self.tangential.learnable:
            f_t = self.tangential(held.depth, terms.speed)
        return PreparedBatch.of(held, terms, f_t)

    def _motion_terms(self, held: SequenceBatch) -> dynamics.MotionTerms:
        masses = dynamics.ShovelMasses.from_config(self.shovel)  # the empty dipper
        return dynamics.motion_terms(held.q, held.qd, held.qdd, masses, self.sheave)

    def _evaluate(self, held: SequenceBatch, material: MaterialConfig | None) -> HPINNOutput:
        """:meth:`evaluate` of a batch already :meth:`prepared`."""
        terms, f_t = None, None
        if isinstance(held, PreparedBatch):
            terms, f_t = held.terms, held.tangential
        if terms is None:
            terms = self._motion_terms(held)
        x = self.normalised_inputs(held)
        q, qd = held.q, held.qd
        dyn = self.delan(
            x,
            q,
            qd,
            held.qdd,
            held.dt,
            held.mask,
            self.shovel,
            self.norm_input_scale[:2],
            self.norm_mass_scale,
            self.norm_generalized_scale[0],
            self.material.density * self.shovel.dipper_capacity,
            terms,
        )
        if f_t is None or material is not None:
            f_t = self.tangential(held.depth, terms.speed, material)
        factor = None
        if self.tangential_correction is not None:  # F̃_t = k F_t^McKyes, k from the cut
            factor = self.tangential_correction(x[..., 2:])
            f_t = corrected_tangential(f_t, factor)
        bearing = None
        if self.config.normal_form == "ratio+bearing":  # P_b = ω γ g L_d d (N)
            s = self.shovel
            column = s.dipper_width * float(self.material.density) * s.gravity * s.dipper_length
            bearing = column * held.depth.clamp(min=0.0)
        f_n = self.normal(
            x[..., 2:] if self.config.normal_inputs == "cut" else x,
            held.depth,
            self.norm_resistance_scale,
            self.config.gate_depth * self.shovel.dipper_length,
            f_t,
            bearing,
        )
        if numpy_path(f_t, f_n, dyn.generalized_force):  # a short window: the tail in NumPy
            arrays = terms.arrays(("tangential_force", "normal_force", "lever", "rope_cos"))
            q_res_np = arrays.resistance_force(f_t.numpy(), f_n.numpy())
            q_motor_np = dyn.generalized_force.numpy() - q_res_np
            motor_np = arrays.motor_forces(q_motor_np)
            q_res, q_motor = torch.from_numpy(q_res_np), torch.from_numpy(q_motor_np)
            motor = dynamics.MotorForces(*(torch.from_numpy(f) for f in motor_np))
        else:
            q_res = terms.resistance_force(f_t, f_n)
            q_motor = dyn.generalized_force - q_res
            motor = terms.motor_forces(q_motor)
        friction = None
        if self.drives is not None and self.drives.has_friction:
            friction = self.drives.friction(
                q, qd, motor.hoist, motor.crowd, self.sheave, self.norm_force_scale
            )
            motor = dynamics.MotorForces(
                motor.hoist + friction[..., 0], motor.crowd + friction[..., 1]
            )
        return HPINNOutput(
            dynamic_force=dyn.generalized_force,
            resistance_force=q_res,
            motor_force=q_motor,
            hoist_force=motor.hoist,
            crowd_force=motor.crowd,
            tangential_resistance=f_t,
            normal_resistance=f_n,
            kinetic_energy=dyn.kinetic_energy,
            potential_energy=dyn.potential_energy,
            loaded_mass=dyn.loaded_mass,
            drive_friction=friction,
            tangential_factor=factor,
        )

    def forward(
        self, batch: SequenceBatch, material: MaterialConfig | None = None
    ) -> LoadPrediction:
        """Hoist, crowd, F_t, F_n, T, V and loaded mass per step (padded steps are zero)."""
        return self._prediction(self.evaluate(batch, material), batch.mask)

    @staticmethod
    def _prediction(out: HPINNOutput, m: Tensor) -> LoadPrediction:
        if bool(m.all()):  # nothing padded: the outputs as they are (one check, not seven)
            return LoadPrediction(
                hoist_force=out.hoist_force,
                crowd_force=out.crowd_force,
                tangential_resistance=out.tangential_resistance,
                normal_resistance=out.normal_resistance,
                kinetic_energy=out.kinetic_energy,
                potential_energy=out.potential_energy,
                loaded_mass=out.loaded_mass,
            )
        return LoadPrediction(
            hoist_force=zero_padding(out.hoist_force, m),
            crowd_force=zero_padding(out.crowd_force, m),
            tangential_resistance=zero_padding(out.tangential_resistance, m),
            normal_resistance=zero_padding(out.normal_resistance, m),
            kinetic_energy=zero_padding(out.kinetic_energy, m),
            potential_energy=zero_padding(out.potential_energy, m),
            loaded_mass=zero_padding(out.loaded_mass, m),
        )

    def loss(self, batch: SequenceBatch) -> LossTerms:
        """J = α J_d + η J_e + λΩ (+ optional supervised term), each term named."""
        return self.loss_and_prediction(batch)[0]

    def loss_and_prediction(self, batch: SequenceBatch) -> tuple[LossTerms, LoadPrediction]:
        """:meth:`loss` and :meth:`forward` of ``batch`` from one evaluation of the model."""
        self._check_batch(batch, need_forces=True)
        held = self.prepared(batch)
        assert held.motor_forces is not None
        out = self._evaluate(held, None)
        return self._loss_terms(batch, held, out), self._prediction(out, batch.mask)

    def _loss_terms(self, batch: SequenceBatch, held: SequenceBatch, out: HPINNOutput) -> LossTerms:
        assert held.motor_forces is not None
        measured = held.motor_forces
        terms = held.terms if isinstance(held, PreparedBatch) else None
        if terms is None:
            terms = self._motion_terms(held)
        q_measured = terms.motor_generalized_force(measured[..., 0], measured[..., 1])
        tau_m = q_measured + out.resistance_force  # τ_M of Eq. 11
        sensed = None
        if self.drives is not None:  # drive effects: τ_M − G(q)·(lag(F_motor) − F_load)
            motors = LoadPrediction(out.hoist_force, out.crowd_force).motor_forces
            load = motors if out.drive_friction is None else motors - out.drive_friction
            sensed = motors
            if self.drives.has_lag:
                sensed = self.drives.lagged(motors, held.dt, batch.mask)
            gap = sensed - load
            tau_m = tau_m - terms.motor_generalized_force(gap[..., 0], gap[..., 1])
        mask = batch.mask
        weights = None
        if self.config.out_of_pile_weight != 1.0:  # w_o on d = 0, 1 in the pile
            out_of_pile = batch.depth <= 0
            w_o = torch.tensor(self.config.out_of_pile_weight, dtype=tau_m.dtype)
            weights = torch.where(out_of_pile, w_o, torch.ones_like(w_o))
        j_d = lagrangian_loss(
            out.dynamic_force, tau_m, self.norm_generalized_scale, mask, weights=weights
        )
        j_e = energy_loss(held.qd, out.dynamic_force, tau_m, self.norm_power_scale, mask)
        reg = weight_regulariser(self.parameters(), self.config.regulariser)
        total = total_loss(j_d, j_e, reg, alpha=self.config.alpha, eta=self.config.eta)
        supervised = None
        if self.config.supervised > 0:
            predicted = LoadPrediction(out.hoist_force, out.crowd_force).motor_forces
            predicted = predicted if sensed is None else sensed
            supervised = supervised_force_loss(
                predicted, measured, self.norm_force_mean, self.norm_force_scale, mask
            )
            total = total + self.config.supervised * supervised
        prior = None
        if self.config.loaded_mass_prior > 0:
            prior = self._mass_prior(held, terms.speed, out.loaded_mass, mask)
            total = total + self.config.loaded_mass_prior * prior
        correction = None
        if out.tangential_factor is not None and self.config.tangential_correction_prior > 0:
            correction = correction_prior(out.tangential_factor, batch.depth, mask)
            total = total + self.config.tangential_correction_prior * correction
        return LossTerms(total=total, data=j_d, energy=j_e, regulariser=reg,
                         supervised=supervised, mass_prior=prior,
                         correction_prior=correction)  # fmt: skip

    def _mass_prior(self, held: SequenceBatch, speed: Tensor, mass: Tensor, mask: Tensor) -> Tensor:
        """mean_{i,t}((m̂_t − m_t^swept)/(γ V_cap))² (`HPINNConfig.loaded_mass_prior`), with
        m_t^swept (kg) the swept-volume mass of the nominal material (γ kg/m³, ω m, V_cap m³)
        at the fill efficiency e_p (`loaded_mass_prior_efficiency`: density e_p γ, capacity
        V_cap / e_p, so the cap stays γ V_cap)."""
        s = self.shovel
        density = float(self.material.density)
        e_p = self.config.loaded_mass_prior_efficiency
        depth = torch.where(mask, held.depth, torch.zeros_like(held.depth))
        swept = loaded_mass(depth, speed, held.dt, width=s.dipper_width, density=e_p * density,
                            capacity=s.dipper_capacity / e_p).mass  # fmt: skip
        return masked_mean(((mass - swept) / (density * s.dipper_capacity)).square(), mask)

"""Normalisation statistics stored inside every model (so checkpoints are self-contained)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from hpinn.models._config import config_from_dict, config_to_dict
from hpinn.models._features import FEATURE_NAMES, hold_padding, input_features
from hpinn.physics import dynamics, kinematics, soil
from hpinn.physics.config import MaterialConfig, ShovelConfig
from hpinn.types import SequenceBatch

__all__ = ["Normalisation"]

_TINY = 1e-12


def _masked_mean_std(x: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
    """Mean and standard deviation over the real samples of ``x`` ``(B, T, C)`` -> ``(C,)``."""
    sel = x[mask]  # (N, C)
    mean = sel.mean(0)
    std = sel.std(0, unbiased=False)
    return mean, std


def _rms(x: Tensor) -> float:
    return float(x.square().mean().sqrt()) if x.numel() else 0.0


def _positive(value: float, fallback: float) -> float:
    """``value`` when it is a usable positive scale, else ``fallback``."""
    return value if math.isfinite(value) and value > _TINY else fallback


@dataclass(frozen=True)
class Normalisation:
    """Scales that make the networks' inputs and the loss terms dimensionless.

    Computed once from the training batch by :meth:`from_batch`, stored in the checkpoint
    manifest (:meth:`to_dict`) and as buffers in the model.

    Attributes:
        input_mean: mean of x = [ψ (rad), r (m), ψ̇ (rad/s), ṙ (m/s), ψ̈ (rad/s²), r̈ (m/s²), d (m)].
        input_scale: standard deviation of x (a constant channel gets 1).
        force_mean: mean measured [hoist, crowd] force (N).
        force_scale: standard deviation of the measured [hoist, crowd] force (N).
        generalized_scale: RMS of the measured motor generalized force Q_motor = [Q_ψ (N·m),
            Q_r (N)]; the per-coordinate scale s of J_d.
        power_scale: RMS of the motor power q̇·Q_motor (W); the scale P of J_e.
        resistance_scale: RMS of the McKyes F_t over the in-pile samples (N); the scale of the
            F_n network's output.
        mass_scale: diagonal of the empty rigid-body mass matrix at the mean r,
            [I_O (kg·m²), m_b + m_0 (kg)]; the scale of the learned mass matrix.
    """

    input_mean: tuple[float, ...]
    input_scale: tuple[float, ...]
    force_mean: tuple[float, float]
    force_scale: tuple[float, float]
    generalized_scale: tuple[float, float]
    power_scale: float
    resistance_scale: float
    mass_scale: tuple[float, float]

    def __post_init__(self) -> None:
        n = len(FEATURE_NAMES)
        lengths = {
            "input_mean": (self.input_mean, n),
            "input_scale": (self.input_scale, n),
            "force_mean": (self.force_mean, 2),
            "force_scale": (self.force_scale, 2),
            "generalized_scale": (self.generalized_scale, 2),
            "mass_scale": (self.mass_scale, 2),
        }
        for name, (value, size) in lengths.items():
            if len(value) != size:
                raise ValueError(f"Normalisation.{name} must have {size} entries, got {len(value)}")
            if not all(math.isfinite(float(v)) for v in value):
                raise ValueError(f"Normalisation.{name} must be finite, got {value}")
        for name in ("input_scale", "force_scale", "generalized_scale", "mass_scale"):
            if any(float(v) <= 0 for v in getattr(self, name)):
                raise ValueError(
                    f"Normalisation.{name} must be positive, got {getattr(self, name)}"
                )
        for name in ("power_scale", "resistance_scale"):
            number = float(getattr(self, name))
            if not (math.isfinite(number) and number > 0):
                raise ValueError(f"Normalisation.{name} must be positive and finite, got {number}")

    @classmethod
    def from_batch(
        cls, batch: SequenceBatch, shovel: ShovelConfig, material: MaterialConfig
    ) -> Normalisation:
        """Statistics of a training batch (real samples only).

        Args:
            batch: training sequences with measured ``motor_forces``.
            shovel: the shovel the data was recorded on (for the force projection and the
                rigid-body mass scale).
            material: the dataset's material (for the McKyes F_t scale).

        Raises:
            ValueError: naming ``batch.motor_forces`` when the batch carries no forces.
        """
        if batch.motor_forces is None:
            raise ValueError(
                "Normalisation.from_batch needs batch.motor_forces (measured hoist and crowd "
                "forces); load the training data with its force columns"
            )
        b = hold_padding(batch.to(torch.float64))
        mask = b.mask
        assert b.motor_forces is not None
        x = input_features(b)
        in_mean, in_std = _masked_mean_std(x, mask)
        f_mean, f_std = _masked_mean_std(b.motor_forces, mask)
        q, qd = b.q, b.qd
        q_motor = dynamics.motor_generalized_force(
            q, b.motor_forces[..., 0], b.motor_forces[..., 1], (shovel.sheave_x, shovel.sheave_y)
        )[mask]  # (N, 2)
        power = (qd[mask] * q_motor).sum(-1)
        speed = kinematics.tip_velocity(
            q[..., 0], q[..., 1], qd[..., 0], qd[..., 1], shovel.dipper_length
        ).norm(dim=-1)
        f_t = soil.mckyes_resistance(
            b.depth, speed, material, shovel.dipper_width, gravity=shovel.gravity
        ).total[mask & (b.depth > 0)]
        force_rms = _rms(b.motor_forces[mask])
        r_mean = in_mean[1].reshape(1)
        h_empty = dynamics.mass_matrix(
            r_mean,
            shovel.handle_mass,
            shovel.handle_length,
            torch.tensor([shovel.dipper_mass], dtype=torch.float64),
            shovel.dipper_length,
        )[0]
        gen = tuple(_positive(_rms(q_motor[:, j]), 1.0) for j in range(2))
        return cls(
            input_mean=tuple(float(v) for v in in_mean),
            input_scale=tuple(_positive(float(v), 1.0) for v in in_std),
            force_mean=(float(f_mean[0]), float(f_mean[1])),
            force_scale=(_positive(float(f_std[0]), 1.0), _positive(float(f_std[1]), 1.0)),
            generalized_scale=(gen[0], gen[1]),
            power_scale=_positive(_rms(power), 1.0),
            # No in-pile sample: fall back to a tenth of the motor-force RMS (only the initial
            # magnitude of F_n depends on it).
            resistance_scale=_positive(_rms(f_t), _positive(0.1 * force_rms, 1.0)),
            mass_scale=(float(h_empty[0, 0]), float(h_empty[1, 1])),
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (for the checkpoint manifest)."""
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Normalisation:
        """Inverse of :meth:`to_dict`; unknown or missing keys raise ``ValueError``."""
        missing = sorted({f for f in cls.__dataclass_fields__} - set(data))
        if missing:
            raise ValueError(f"normalisation: missing key(s) {missing}")
        return config_from_dict(cls, data, what="normalisation")

    def tensors(self) -> dict[str, Tensor]:
        """The statistics as float tensors, for ``register_buffer``."""
        return {
            "input_mean": torch.tensor(self.input_mean),
            "input_scale": torch.tensor(self.input_scale),
            "force_mean": torch.tensor(self.force_mean),
            "force_scale": torch.tensor(self.force_scale),
            "generalized_scale": torch.tensor(self.generalized_scale),
            "power_scale": torch.tensor(self.power_scale),
            "resistance_scale": torch.tensor(self.resistance_scale),
            "mass_scale": torch.tensor(self.mass_scale),
        }

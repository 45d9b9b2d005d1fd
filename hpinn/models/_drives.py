"""Learned drive effects of the HPINN: gear-train friction and the force sensors' lag.

Two options of :class:`hpinn.models.HPINNConfig` (both off by default, so a model without
them has no such parameter and predicts exactly as before):

* ``drive_friction``: per drive (hoist, crowd) the motor delivers F + F_f with
  F_f = tanh(v/v_s)(F_c + μ|F|) + b v (:func:`hpinn.physics.friction.drive_friction`), F the
  load-side force of the Lagrange equations and v the drive's speed
  (:func:`hpinn.physics.friction.drive_speeds`). F_c, μ, b ≥ 0 are learned, per drive.
* ``sensor_lag``: the measured motor forces are the first-order lag τ ḟ_m + f_m = f of the
  motor forces (:func:`hpinn.physics.sensor.first_order_lag`), τ ≥ 0 learned per drive; the
  lag is applied to the predicted forces inside the loss only (the model predicts the true,
  un-lagged motor forces).

Parametrisation: every value is ``scale · softplus(GAIN · θ)`` with θ a raw parameter
initialised at ``INIT / GAIN``, so each starts at softplus(−5) ≈ 0.7 % of its scale (a model
practically without friction or lag) and stays ≥ 0. The GAIN makes Adam's steps of ≈ lr in θ
steps of ≈ GAIN·lr in softplus' argument, so a few hundred steps can reach any plausible
value. Scales: F_c — the normalisation's motor-force scale of the drive (N); μ — 1; b — that
force scale per m/s (N·s/m); τ — 1 s. None of them is a value of any simulator.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor, nn
from torch.nn.functional import softplus

from hpinn.physics.friction import drive_friction, drive_speeds
from hpinn.physics.sensor import first_order_lag

__all__ = ["DriveEffects", "DriveParameters"]

GAIN = 50.0
"""Speed-up of the raw parameters (see the module docstring)."""

INIT = -5.0
"""softplus argument of every parameter at initialisation (softplus(−5) ≈ 0.0067)."""


class DriveParameters(NamedTuple):
    """The learned drive parameters in SI units, each ``(2,)`` ordered [hoist, crowd].

    Attributes:
        coulomb: F_c (N); load: μ (dimensionless); viscous: b (N·s/m); lag: τ (s).
        None where the option is off.
    """

    coulomb: Tensor | None
    load: Tensor | None
    viscous: Tensor | None
    lag: Tensor | None


def _raw() -> nn.Parameter:
    return nn.Parameter(torch.full((2,), INIT / GAIN))


class DriveEffects(nn.Module):
    """Learned friction of the two drives and lag of their force sensors (module docstring).

    Args:
        friction: learn the drive friction (parameters ``friction_coulomb``,
            ``friction_load``, ``friction_viscous``).
        lag: learn the sensors' time constants (parameter ``sensor_lag``).
        smoothing_speed: v_s (m/s) of the friction's smooth sign.
        viscous: learn the viscous part b (True, the default); False: b = 0, the law is
            tanh(v/v_s)(F_c + μ|F|) and there is no ``friction_viscous`` parameter.
    """

    def __init__(
        self, *, friction: bool, lag: bool, smoothing_speed: float, viscous: bool = True
    ) -> None:
        super().__init__()
        if not smoothing_speed > 0:
            raise ValueError(f"DriveEffects: smoothing_speed must be > 0, got {smoothing_speed}")
        self.has_friction = friction
        self.has_lag = lag
        self.has_viscous = friction and viscous
        self.smoothing_speed = smoothing_speed
        if friction:
            self.friction_coulomb = _raw()
            self.friction_load = _raw()
            if viscous:
                self.friction_viscous = _raw()
        if lag:
            self.sensor_lag = _raw()

    @staticmethod
    def _value(raw: Tensor) -> Tensor:
        return softplus(GAIN * raw)

    def parameters_si(self, force_scale: Tensor) -> DriveParameters:
        """F_c, μ, b, τ in SI units; ``force_scale`` ``(2,)`` (N) is the models' motor-force
        normalisation scale [hoist, crowd]."""
        if not self.has_friction:
            coulomb = load = viscous = None
        else:
            coulomb = force_scale * self._value(self.friction_coulomb)
            load = self._value(self.friction_load)
            viscous = (
                force_scale * self._value(self.friction_viscous)  # per 1 m/s
                if self.has_viscous
                else torch.zeros_like(coulomb)
            )
        lag = self._value(self.sensor_lag) if self.has_lag else None
        return DriveParameters(coulomb=coulomb, load=load, viscous=viscous, lag=lag)

    def set_parameters(
        self,
        force_scale: Tensor,
        *,
        coulomb: Tensor | None = None,
        load: Tensor | None = None,
        viscous: Tensor | None = None,
        lag: Tensor | None = None,
    ) -> None:
        """Set the learned values to given SI values ``(2,)`` (each > 0): the inverse of
        :meth:`parameters_si`, for tests and for starting from a known law."""

        def raw(value: Tensor, scale: Tensor | float) -> Tensor:
            x = torch.as_tensor(value, dtype=torch.float64) / torch.as_tensor(
                scale, dtype=torch.float64
            )
            if bool((x <= 0).any()):
                raise ValueError("DriveEffects.set_parameters: values must be > 0")
            return x + torch.log(-torch.expm1(-x))  # softplus⁻¹

        with torch.no_grad():
            for name, value, scale in (
                ("friction_coulomb", coulomb, force_scale),
                ("friction_load", load, 1.0),
                ("friction_viscous", viscous, force_scale),
                ("sensor_lag", lag, 1.0),
            ):
                if value is None:
                    continue
                param = getattr(self, name, None)
                if param is None:
                    raise ValueError(f"DriveEffects.set_parameters: {name} is not learned here")
                param.copy_((raw(value, scale) / GAIN).to(param.dtype))

    def friction(
        self,
        q: Tensor,
        qd: Tensor,
        hoist: Tensor,
        crowd: Tensor,
        sheave: tuple[float, float],
        force_scale: Tensor,
    ) -> Tensor:
        """F_f per drive, ``(B, T, 2)`` [hoist, crowd] (N), for the load-side forces
        ``hoist``, ``crowd`` ``(B, T)`` (N) of the motion ``q``, ``qd`` ``(B, T, 2)``."""
        p = self.parameters_si(force_scale)
        assert p.coulomb is not None and p.load is not None and p.viscous is not None
        speeds = drive_speeds(q, qd, sheave)
        out = [
            drive_friction(v, f, p.coulomb[i], p.load[i], p.viscous[i], self.smoothing_speed)
            for i, (v, f) in enumerate(((speeds.hoist, hoist), (speeds.crowd, crowd)))
        ]
        return torch.stack(out, dim=-1)

    def lagged(self, forces: Tensor, dt: Tensor, mask: Tensor) -> Tensor:
        """The sensors' view of the motor ``forces`` ``(B, T, 2)`` (N): their first-order lag
        with the learned τ per drive (padded steps untouched)."""
        tau = self._value(self.sensor_lag).to(forces.dtype)
        return first_order_lag(forces, tau, dt, mask)

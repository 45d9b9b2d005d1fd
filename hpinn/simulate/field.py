"""The ``field`` scenario: what the classical method does not model, added to the simulator.

`FieldEffects` switches on four effects (`SimulationConfig.field`; ``hpinn simulate
--scenario field``). Each is drawn per cycle from the block's scene generator, after the
path, so the classic draws are unchanged. With ``x`` the tip's horizontal position (m) and
``L`` the shovel's reach (`hpinn.simulate.scene.reach`):

1. **Material varying along the face.** Density and cohesion vary with x and between cycles:
   γ(x) = γ₀ (1 + a_γ u_γ + b_γ sin(2π x / (λ L) + φ_γ)), likewise c(x) with a_c, b_c, and
   u ~ U(−1, 1), φ ~ U(0, 2π) per cycle. F_t is the McKyes force with these tensors at the
   nominal material's trial-wedge angle ρ̂ (`physics.soil.mckyes_forces_at`), times
   **fragments**: 1 + Σ_k h_k exp(−((x − x_k)/(w L))²) for ``boulders`` bumps per cycle
   (h_k ~ U(0, boulder_height), x_k uniform over the cycle's x range).
2. **Fill law with spillage and bulking.** The captured mass rate is e·γ̄·ω·d·|v| (a share
   1 − e, e ~ U(fill_efficiency), spills over the sides) and the dipper is full at
   γ̄ V_cap / B (loose material, bulking factor B ~ U(bulking)), γ̄ the cycle's mean density
   in the pile; `physics.loading.loaded_mass` with density e·γ̄ and capacity V_cap/(e B).
3. **Drive and mechanism friction.** Each drive delivers F + tanh(v / v₀)(F₀ + μ |F|): a
   Coulomb part F₀ = coulomb × the drive's force limit (or × max |F| of the cycle when the
   shovel has no limit) and a load-proportional part μ, with v the rope pay-out rate (hoist)
   or ṙ (crowd) and v₀ = friction_speed. The recorded motor forces (and their clean truth)
   include it; the models' physics does not.
4. **Sensor lag.** The measured motor forces pass a first-order lag of time constant
   ``sensor_lag`` (s) before the noise; the ``*_clean`` truth is not lagged.

All numbers are fractions or SI. The defaults are plausible magnitudes, not measurements.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, NamedTuple

import torch
from torch import Tensor

__all__ = [
    "SCENARIOS",
    "FieldEffects",
    "FieldMaterial",
    "drive_friction",
    "first_order_lag",
    "fragments",
    "material_along_face",
    "scenario",
]


@dataclass(frozen=True)
class FieldEffects:
    """Magnitudes of the field effects (see the module docstring).

    Attributes:
        density_level, density_wave: a_γ, b_γ (fractions).
        cohesion_level, cohesion_wave: a_c, b_c (fractions).
        wavelength: λ, the along-face wavelength as a fraction of the reach.
        boulders: fragments (bumps of F_t) per cycle.
        boulder_height: largest relative bump h.
        boulder_width: w, bump width as a fraction of the reach.
        fill_efficiency: range of e (share of the swept material that stays in the dipper).
        bulking: range of the bulking factor B (loose / bank volume).
        friction_coulomb: F₀ as a fraction of the drive's force limit.
        friction_load: μ, the load-proportional friction.
        friction_speed: v₀ (m/s) of the tanh sign.
        sensor_lag: τ (s) of the first-order lag of the measured motor forces (0: none).
    """

    density_level: float = 0.15
    density_wave: float = 0.10
    cohesion_level: float = 0.5
    cohesion_wave: float = 0.3
    wavelength: float = 0.5
    boulders: int = 2
    boulder_height: float = 0.6
    boulder_width: float = 0.04
    fill_efficiency: tuple[float, float] = (0.75, 0.95)
    bulking: tuple[float, float] = (1.2, 1.45)
    friction_coulomb: float = 0.02
    friction_load: float = 0.06
    friction_speed: float = 0.05
    sensor_lag: float = 0.2

    def __post_init__(self) -> None:
        names = ("density_level", "density_wave", "cohesion_level", "cohesion_wave",
                 "boulder_height", "friction_coulomb", "friction_load", "sensor_lag")  # fmt: skip
        for name in names:
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ValueError(f"FieldEffects.{name} must be >= 0, got {getattr(self, name)}")
        if (
            self.density_level + self.density_wave >= 1
            or self.cohesion_level + self.cohesion_wave >= 1
        ):
            raise ValueError("FieldEffects: level + wave must stay < 1 (density, cohesion > 0)")
        if self.wavelength <= 0 or self.boulder_width <= 0 or self.friction_speed <= 0:
            raise ValueError("FieldEffects.wavelength, boulder_width, friction_speed must be > 0")
        if self.boulders < 0:
            raise ValueError("FieldEffects.boulders must be >= 0")
        lo, hi = self.fill_efficiency
        if not 0 < lo <= hi <= 1:
            raise ValueError("FieldEffects.fill_efficiency must be a range within (0, 1]")
        lo, hi = self.bulking
        if not 1 <= lo <= hi:
            raise ValueError("FieldEffects.bulking must be a range >= 1")

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in out.items()}


SCENARIOS: dict[str, FieldEffects | None] = {"classic": None, "field": FieldEffects()}
"""The named scenarios: ``classic`` (the paper's physics) and ``field`` (`FieldEffects()`)."""


def scenario(name: str) -> FieldEffects | None:
    """The effects of a named scenario (None for ``classic``).

    Raises:
        ValueError: unknown name (lists the known ones).
    """
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; choose one of {', '.join(SCENARIOS)}")
    return SCENARIOS[name]


class FieldMaterial(NamedTuple):
    """A material whose density (kg/m³) and cohesion (Pa) are ``(B, T)`` tensors (angles rad).

    It satisfies `hpinn.physics.soil.MaterialParameters`.
    """

    density: Tensor
    cohesion: Tensor
    internal_friction: float
    external_friction: float
    cutting_angle: float


def _u(
    n: int, gen: torch.Generator, dtype: torch.dtype, low: float = -1.0, high: float = 1.0
) -> Tensor:
    return low + (high - low) * torch.rand(n, 1, generator=gen, dtype=dtype)


def material_along_face(
    x: Tensor, material: Any, effects: FieldEffects, reach: float, gen: torch.Generator
) -> FieldMaterial:
    """γ(x), c(x) ``(B, T)`` of item 1 of the module docstring (one draw per cycle)."""
    n, dtype = x.shape[0], x.dtype
    lam = effects.wavelength * reach

    def field(base: float, level: float, wave: float) -> Tensor:
        u = _u(n, gen, dtype)
        phase = _u(n, gen, dtype, 0.0, 2 * math.pi)
        return base * (1 + level * u + wave * torch.sin(2 * math.pi * x / lam + phase))

    return FieldMaterial(
        density=field(material.density, effects.density_level, effects.density_wave),
        cohesion=field(material.cohesion, effects.cohesion_level, effects.cohesion_wave),
        internal_friction=material.internal_friction,
        external_friction=material.external_friction,
        cutting_angle=material.cutting_angle,
    )


def fragments(x: Tensor, effects: FieldEffects, reach: float, gen: torch.Generator) -> Tensor:
    """The multiplicative F_t factor of the fragments, ``(B, T)`` (≥ 1)."""
    n, dtype = x.shape[0], x.dtype
    factor = torch.ones_like(x)
    lo, hi = x.min(dim=1, keepdim=True).values, x.max(dim=1, keepdim=True).values
    width = effects.boulder_width * reach
    for _ in range(effects.boulders):
        centre = lo + (hi - lo) * _u(n, gen, dtype, 0.0, 1.0)
        height = effects.boulder_height * _u(n, gen, dtype, 0.0, 1.0)
        factor = factor + height * torch.exp(-(((x - centre) / width) ** 2))
    return factor


def drive_friction(force: Tensor, speed: Tensor, coulomb: float, effects: FieldEffects) -> Tensor:
    """tanh(v/v₀)(F₀ + μ|F|) (N), item 3 of the module docstring; ``coulomb`` is F₀ (N)."""
    sign = torch.tanh(speed / effects.friction_speed)
    return sign * (coulomb + effects.friction_load * force.abs())


def first_order_lag(x: Tensor, dt: float, tau: float) -> Tensor:
    """y_k = y_{k−1} + Δt/(τ + Δt) (x_k − y_{k−1}), y_0 = x_0, along the last dimension."""
    if tau <= 0:
        return x
    a = dt / (tau + dt)
    out = torch.empty_like(x)
    out[..., 0] = x[..., 0]
    for k in range(1, x.shape[-1]):
        out[..., k] = out[..., k - 1] + a * (x[..., k] - out[..., k - 1])
    return out

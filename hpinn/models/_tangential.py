"""Tangential resistance F_t: the physics McKyes trial wedge, fixed or learnable within bounds."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from hpinn.physics import soil
from hpinn.physics.config import MaterialConfig, ShovelConfig

__all__ = ["LEARNABLE_MATERIAL_FIELDS", "MODEL_WEDGE_SEARCH", "TangentialResistance"]

#: Failure-angle search of the models: 24 coarse cells and two 9-point refinements (final
#: spacing ρ_max/384 ≈ 0.2°). F_t is stationary in ρ at the minimum, so this stays within
#: ~6e-6 (relative) of the physics default search at half its cost (measured on random
#: depths 0–2 m and speeds 0–1.5 m/s, WK-55 ore) — the service's latency budget needs it.
MODEL_WEDGE_SEARCH = soil.TrialWedgeSearch(coarse_points=24, fine_points=9, refinements=2)

#: The McKyes material parameters that ``learnable=True`` lets the training adjust.
LEARNABLE_MATERIAL_FIELDS: tuple[str, ...] = (
    "density",
    "cohesion",
    "internal_friction",
    "external_friction",
    "cutting_angle",
)


@dataclass(frozen=True)
class _MaterialTensors:
    """Material parameters as tensors (γ kg/m³, c Pa, φ, δ, β rad): a
    :class:`hpinn.physics.soil.MaterialParameters` for the differentiable McKyes forces."""

    name: str
    density: Tensor
    cohesion: Tensor
    internal_friction: Tensor
    external_friction: Tensor
    cutting_angle: Tensor


class TangentialResistance(nn.Module):
    """F_t = McKyes(d, v; material) from :func:`hpinn.physics.soil.mckyes_resistance` (Eqs. 2–5).

    ``learnable=False`` (default): the material is the dataset's, fixed. ``learnable=True``:
    each parameter p of :data:`LEARNABLE_MATERIAL_FIELDS` is p = lo + (hi − lo) σ(θ_p) with
    [lo, hi] = nominal × [1 − bound, 1 + bound] (θ_p = 0 starts at the nominal value), so it stays
    physical; the failure angle is searched at the current values (no gradient, as in
    :mod:`hpinn.physics.soil`) and the forces at that angle carry the gradient to θ (envelope
    theorem: F_t is stationary in ρ at the minimiser).

    Args:
        material: the nominal material (from the dataset metadata).
        shovel: gives the dipper width ω (m) and g.
        learnable: learn the material within bounds.
        bound: relative half-width of the bounds, in (0, 1).
    """

    def __init__(
        self, material: MaterialConfig, shovel: ShovelConfig, *, learnable: bool, bound: float
    ) -> None:
        super().__init__()
        self.material = material
        self.width = shovel.dipper_width
        self.gravity = shovel.gravity
        self.learnable = learnable
        self.bound = bound
        if learnable:
            angles = (
                material.cutting_angle + material.external_friction + material.internal_friction
            )
            if angles * (1.0 + bound) >= math.pi:
                raise ValueError(
                    f"TangentialResistance: with material_bound={bound}, β + δ + φ could reach "
                    f"{math.degrees(angles * (1 + bound)):.1f}° ≥ 180° (no admissible wedge); "
                    "use a smaller material_bound"
                )
            self.material_logits = nn.Parameter(torch.zeros(len(LEARNABLE_MATERIAL_FIELDS)))

    def current_material(self) -> MaterialConfig:
        """The material in use now (the learned values when learnable), as floats."""
        if not self.learnable:
            return self.material
        density, cohesion, internal, external, cutting = (float(v) for v in self._values().detach())
        return MaterialConfig(
            name=f"{self.material.name} (learned)",
            density=density,
            cohesion=cohesion,
            internal_friction=internal,
            external_friction=external,
            cutting_angle=cutting,
        )

    def _values(self) -> Tensor:
        nominal = torch.tensor(
            [getattr(self.material, k) for k in LEARNABLE_MATERIAL_FIELDS],
            dtype=self.material_logits.dtype,
        )
        lo, hi = nominal * (1.0 - self.bound), nominal * (1.0 + self.bound)
        return lo + (hi - lo) * torch.sigmoid(self.material_logits)

    def forward(
        self, depth: Tensor, speed: Tensor, material: MaterialConfig | None = None
    ) -> Tensor:
        """F_t (N) for depth d (m) and tip speed v (m/s), ``(...)``.

        Args:
            depth: d ≥ 0 (m); 0 out of the pile gives F_t = 0.
            speed: |v_tip| (m/s).
            material: an override (the service's "material overrides"); replaces the fixed or
                learned material for this call.
        """
        if material is not None or not self.learnable:
            used = material if material is not None else self.material
            return soil.mckyes_total(
                depth, speed, used, self.width, gravity=self.gravity, search=MODEL_WEDGE_SEARCH
            )
        current = self.current_material()
        with torch.no_grad():
            rho = soil.mckyes_resistance(
                depth, speed, current, self.width, gravity=self.gravity, search=MODEL_WEDGE_SEARCH
            ).failure_angle
        values = self._values().to(depth.dtype)
        tensors = _MaterialTensors(
            current.name, **dict(zip(LEARNABLE_MATERIAL_FIELDS, values.unbind(), strict=True))
        )
        return soil.mckyes_forces_at(
            rho, depth, speed, tensors, self.width, gravity=self.gravity
        ).total

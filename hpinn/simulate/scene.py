"""Dig scenes: the floor, the ore pile and the dig path's end points, scaled to the shovel.

Frame of conventions §2: origin at the crowd-gear axis O, x toward the bank, y up (m).

Every length of a `SceneConfig` is a fraction of the shovel's *reach* R = L_b + L_d (handle
plus dipper length, m), and every speed a fraction of the mean tip speed of the cycle, so the
1:7 prototype and its Froude ×7 scaling, the WK-55, draw geometrically similar scenes (the
Froude-consistency of the whole simulator rests on this). A scene, per cycle:

* **floor** at y_f = −h_f R below O (the shovel stands on it);
* **bank toe** B = (x_B, y_f), x_B = u_B R with u_B drawn from ``toe_distance``;
* **pile surface** (the bank's profile in the plane of the dig), a slope at the angle of repose
  α from the toe up to the crest at height H = u_H R, then a flat top, plus undulations:

      y_s(x) = y_f + clamp((x − x_B) tan α, 0, H) + w(x) Σ_k a_k sin(2π (x − x_B)/λ_k + φ_k)

  with K = ``undulation_modes`` modes, amplitudes a_k = u_a R, wavelengths λ_k = u_λ R and
  phases φ_k ~ U(0, 2π); w(x) = clamp((x − x_B)/(u_w R), 0, 1) tapers the undulations to zero
  at the toe so that B lies on the surface and the floor stays flat (y_s = y_f for x ≤ x_B);
* **end point** C on the surface just beyond the crest: x_C = x_B + H / tan α + u_C R,
  y_C = y_s(x_C), so the dipper leaves the pile at C (depth 0 at the end of the cycle).

The dig depth is d = max(0, y_s(x_tip) − y_tip) (conventions §1): zero out of the pile, including
above the floor in front of the toe.

The default ranges put the WK-55 (R = 17.08 m) floor 11.6 m below O and the toe 4.8–6.1 m in
front of it, so the handle starts at r ≈ 9.3–9.9 m (the published 9.5–10 m, conventions §2); the
pile is 3.8–5.1 m high at 35–40° (blasted ore stands at its angle of repose, 35–40°), with
undulations of at most 0.15 m amplitude over 1.7–5.1 m wavelengths (the scale of blasted
fragments and of the previous cut's scallops). Toe distance and pile height were lowered from
a first choice (toe 5.6–7.2 m, pile 5.0–6.1 m) because the Froude-scaled dipper is heavy
(125 t empty): the hoist torque grows with sin ψ, and cuts that end far out could not be
hoisted within the WK-55's 1,987 kN rating (62 % of the draws were rejected, against 37 % now);
see docs/physics.md §8.1, §8.3 and §8.6 for the measured rates and fills.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import Tensor

from hpinn.physics.config import ShovelConfig

__all__ = ["PileSurface", "SceneConfig", "draw_piles", "reach"]

Range = tuple[float, float]


def reach(shovel: ShovelConfig) -> float:
    """The shovel's reach R = L_b + L_d (m): the length unit of every scene."""
    return shovel.handle_length + shovel.dipper_length


@dataclass(frozen=True)
class SceneConfig:
    """Ranges of the random scene, dimensionless (lengths × R = L_b + L_d).

    Each ``Range`` is ``(low, high)``; a value is drawn uniformly from it per cycle.

    Attributes:
        floor_depth: h_f, depth of the floor below O (× R). 0.68 puts the WK-55's floor
            11.6 m below the crowd-gear axis, the prototype's 1.66 m.
        toe_distance: u_B, horizontal distance O -> toe B (× R).
        pile_height: u_H, crest height above the floor (× R).
        repose_angle_deg: α, slope of the pile face (degrees; blasted ore 35–40°).
        undulation_amplitude: u_a, amplitude of each undulation mode (× R).
        undulation_wavelength: u_λ, wavelength of each mode (× R).
        undulation_modes: K, number of sinusoidal modes.
        undulation_taper: u_w, length over which undulations fade in from the toe (× R).
        crest_overshoot: u_C, horizontal distance from the crest to the end point C (× R).
        via_time: τ_m, fraction of the cycle at which the path passes its via point.
        via_sag: depth of the via point below the chord B–C (× R): how deep the cut bows into
            the pile. Capped at 80 % of the chord's height above the floor.
        exit_speed: tip speed at C as a fraction of the mean speed |C − B| / duration.
        exit_angle_deg: direction of the tip velocity at C above the horizontal (degrees).
        extension_range: admissible handle extension r / L_b; a draw that leaves it is
            resampled (the handle must stay in its saddle).
    """

    floor_depth: float = 0.68
    toe_distance: Range = (0.28, 0.36)
    pile_height: Range = (0.22, 0.30)
    repose_angle_deg: Range = (35.0, 40.0)
    undulation_amplitude: Range = (0.0, 0.009)
    undulation_wavelength: Range = (0.10, 0.30)
    undulation_modes: int = 3
    undulation_taper: float = 0.05
    crest_overshoot: Range = (0.0, 0.05)
    via_time: Range = (0.4, 0.6)
    via_sag: Range = (0.0, 0.05)
    exit_speed: Range = (0.2, 0.8)
    exit_angle_deg: Range = (45.0, 80.0)
    extension_range: Range = (0.25, 0.98)

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if isinstance(value, tuple):
                low, high = value
                if not (math.isfinite(low) and math.isfinite(high) and low <= high):
                    raise ValueError(
                        f"SceneConfig.{name} must be a finite range (low, high) with low <= "
                        f"high, got {value!r}"
                    )
                if low < 0:
                    raise ValueError(f"SceneConfig.{name} must be >= 0, got {value!r}")
        if not self.floor_depth > 0.0:
            raise ValueError(f"SceneConfig.floor_depth must be > 0, got {self.floor_depth}")
        if self.undulation_modes < 0:
            raise ValueError("SceneConfig.undulation_modes must be >= 0")
        if self.undulation_taper <= 0:
            raise ValueError("SceneConfig.undulation_taper must be > 0")
        if not (self.via_time[0] > 0.0 and self.via_time[1] < 1.0):
            raise ValueError("SceneConfig.via_time must lie inside (0, 1)")
        if not (self.repose_angle_deg[0] > 0.0 and self.repose_angle_deg[1] < 90.0):
            raise ValueError("SceneConfig.repose_angle_deg must lie inside (0, 90) degrees")
        if not (self.exit_angle_deg[0] >= 0.0 and self.exit_angle_deg[1] <= 90.0):
            raise ValueError("SceneConfig.exit_angle_deg must lie inside [0, 90] degrees")
        if self.pile_height[0] <= 0 or self.toe_distance[0] <= 0:
            raise ValueError("SceneConfig.pile_height and toe_distance must be > 0")
        if not self.extension_range[1] <= 1.0:
            raise ValueError("SceneConfig.extension_range is r / L_b and must not exceed 1")

    def to_dict(self) -> dict[str, Any]:
        """JSON-compatible dict (ranges as lists), recorded in the dataset metadata."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SceneConfig:
        """Inverse of `to_dict`; unknown keys raise ``ValueError`` naming them."""
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"SceneConfig: unknown key(s) {unknown}; known keys: {sorted(known)}")
        values: dict[str, Any] = {
            k: tuple(v) if isinstance(v, list) else v for k, v in data.items()
        }
        return cls(**values)


@dataclass(frozen=True)
class PileSurface:
    """A batch of random pile surfaces, one per cycle (all lengths in m, angles in rad).

    Attributes:
        floor_y: y_f (m), scalar tensor (the floor is a property of the shovel's stance).
        toe_x: x_B (m), ``(B,)``.
        slope: tan α (dimensionless), ``(B,)``.
        height: H (m), ``(B,)``.
        amplitude: a_k (m), ``(B, K)``.
        wavenumber: 2π/λ_k (1/m), ``(B, K)``.
        phase: φ_k (rad), ``(B, K)``.
        taper: u_w R (m), scalar tensor.
    """

    floor_y: Tensor
    toe_x: Tensor
    slope: Tensor
    height: Tensor
    amplitude: Tensor
    wavenumber: Tensor
    phase: Tensor
    taper: Tensor

    @property
    def crest_x(self) -> Tensor:
        """x of the crest, x_B + H / tan α (m), ``(B,)``."""
        return self.toe_x + self.height / self.slope

    def height_at(self, x: Tensor) -> Tensor:
        """Surface height y_s(x) (m) at tip abscissae ``x`` of shape ``(B, T)`` (or ``(B,)``)."""
        extra = x.ndim - 1

        def col(v: Tensor) -> Tensor:
            return v.reshape(v.shape + (1,) * extra)

        s = x - col(self.toe_x)
        base = torch.clamp(s * col(self.slope), min=0.0)
        base = torch.minimum(base, col(self.height))
        weight = torch.clamp(s / self.taper, 0.0, 1.0)

        # modes: (B, K) -> (B, [1...], K) against s (B, ..., 1)
        def mode(v: Tensor) -> Tensor:
            return v.reshape(v.shape[:1] + (1,) * extra + v.shape[1:])

        waves = (
            mode(self.amplitude)
            * torch.sin(mode(self.wavenumber) * s.unsqueeze(-1) + mode(self.phase))
        ).sum(-1)
        return self.floor_y + base + weight * waves

    def depth_at(self, x: Tensor, y: Tensor) -> Tensor:
        """Dig depth d = max(0, y_s(x) − y) (m) of tips at (x, y), ``(B, T)``."""
        return torch.clamp(self.height_at(x) - y, min=0.0)


def _uniform(bounds: Range, shape: tuple[int, ...], gen: torch.Generator) -> Tensor:
    low, high = bounds
    u = torch.rand(shape, generator=gen, dtype=torch.float64)
    return low + (high - low) * u


def draw_piles(
    n: int, scene: SceneConfig, shovel: ShovelConfig, gen: torch.Generator
) -> PileSurface:
    """Draw ``n`` random pile surfaces for ``shovel`` (float64, CPU)."""
    length = reach(shovel)
    k = scene.undulation_modes
    slope = torch.tan(torch.deg2rad(_uniform(scene.repose_angle_deg, (n,), gen)))
    wavelength = _uniform(scene.undulation_wavelength, (n, k), gen) * length
    return PileSurface(
        floor_y=torch.tensor(-scene.floor_depth * length, dtype=torch.float64),
        toe_x=_uniform(scene.toe_distance, (n,), gen) * length,
        slope=slope,
        height=_uniform(scene.pile_height, (n,), gen) * length,
        amplitude=_uniform(scene.undulation_amplitude, (n, k), gen) * length,
        wavenumber=2.0 * math.pi / wavelength,
        phase=2.0 * math.pi * torch.rand((n, k), generator=gen, dtype=torch.float64),
        taper=torch.tensor(scene.undulation_taper * length, dtype=torch.float64),
    )

"""A second family of dig cycles: crowd-first minimum-jerk tip paths and another hidden F_n law.

The simulator's default cycles (`hpinn.simulate.trajectory`, `hpinn.simulate._hidden`) are one
family: a single sextic of time from the toe to the crest on a fixed 12 s cycle, and
F_n = F_t (a_0 + a_f f) + a compaction term. A model tuned on them may have learned the family
rather than the physics. This module adds a family that shares neither the path's shape nor the
normal-resistance law, selected with ``SimulationConfig(trajectory_family="crowd-first",
normal_law="lip-bearing")`` (``hpinn simulate --trajectory-family crowd-first --normal-law
lip-bearing``); `other_family_config` builds that configuration for a shovel (the robustness
study's entry point). docs/physics.md §8.11 documents both.

**Trajectory family ``crowd-first``** (`draw_crowd_first`). Frame of conventions §2 (m, s).
Each cycle has its own duration T_i = Δt · round(u T / Δt), u ~ U(``duration_share``), T the
configured ``SimulationConfig.duration`` (the longest cycle); its samples stop at T_i, so the
cycles of a dataset have different lengths. The tip passes, at times chosen per cycle,

* B, the bank toe, at rest with zero acceleration (t = 0);
* M₁, the *crowd-first* point: the handle is crowded into the bank almost horizontally,
  x₁ = x_B + u₁ R, y₁ = y_f + e₁ (y_s(x₁) − y_f) (e₁ < 1: below the face);
* M₂, the *hoist-dominant* point: little more crowd, the hoist lifts the dipper up the face,
  x₂ = x₁ + u₂ R at depth d₂ = u_d R below the surface;
* C, just beyond the crest on the surface (x_C = crest + u_C R), left with a steep velocity
  (exit angle 60–85° above the horizontal, speed a share of the mean speed |C − B| / T_i)
  and zero acceleration (t = T_i).

The time at each via point is the share of the chord lengths travelled, each chord weighted by
a pace factor drawn per piece (the speed differs between the phases). Between these points the
path is the **minimum-jerk** curve (Flash & Hogan 1985, *J.
Neurosci.* 5:1688): the minimiser of ∫₀^{T_i} |d³p/dt³|² dt through the via points with p, ṗ, p̈
fixed at both ends is, per axis, a piecewise quintic whose pieces join with continuous
derivatives up to the fourth. Three pieces × six coefficients are fixed by the 3 + 3 end
conditions and, at each of the two via points, 2 position and 4 continuity conditions: an
18 × 18 linear solve per axis and cycle (`fit_minimum_jerk`). Lengths are fractions of the
reach R = L_b + L_d (`hpinn.simulate.scene`), speeds fractions of the mean speed, and the
default duration of `other_family_config` is 12.12 √(R/g) (16.0 s on the WK-55, 6.0 s on the
1:7 prototype): the family is Froude-consistent like the default.

**Normal-resistance law ``lip-bearing``** (`lip_bearing_normal_resistance`). Not a multiple of
F_t: the material wedged under the dipper's lip bears on it with a pressure that grows with the
depth, is larger the flatter the teeth cut (cutting angle β) and the fuller the dipper (the
payload presses the lip into the face), and falls as the cut gets faster (the dipper rides up
on the material, a Froude-number effect):

    F_n = cot β · (b_0 + b_f f) · ω d (b_c c + b_γ γ g d) / (1 + Fr / Fr₀)        (N)

    f  = m_t / (γ V_cap)                 fill fraction, clamped to [0, 1]
    Fr = v² / (g L_d)                    Froude number of the tip speed v

with ω the dipper width (m), d the depth (m), c the cohesion (Pa), γ the density (kg/m³),
g gravity (m/s²), m_t the loaded mass (kg), V_cap the dipper capacity (m³), L_d the dipper
length (m), v = |ṗ| (m/s). Dimensionless constants: b_0 = 1.0, b_f = 4.0, b_c = 1.0,
b_γ = 0.5, Fr₀ = 0.02. Every term scales with λ³ under Froude scaling (ω d c, ω γ g d², and f, Fr
dimensionless), it is zero out of the pile (d = 0), non-negative, depends on the digging history
through m_t, and its ratio to the McKyes F_t varies with the depth (F_t's depth terms carry other
factors), the fill and the speed.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any, Final, Literal, Protocol

import torch
from torch import Tensor

from hpinn.physics.config import MaterialConfig, ShovelConfig
from hpinn.simulate.scene import PileSurface, SceneConfig, draw_piles, reach

if TYPE_CHECKING:
    from hpinn.simulate.simulator import SimulationConfig

__all__ = [
    "NORMAL_LAWS",
    "TRAJECTORY_FAMILIES",
    "CrowdFirstConfig",
    "MinimumJerkPath",
    "NormalLaw",
    "TipPath",
    "TrajectoryFamily",
    "draw_crowd_first",
    "fit_minimum_jerk",
    "lip_bearing_normal_resistance",
    "other_family_config",
]

TrajectoryFamily = Literal["sextic", "crowd-first"]
NormalLaw = Literal["fill-compaction", "lip-bearing"]

#: Trajectory families of the simulator and what each is (``SimulationConfig.trajectory_family``).
TRAJECTORY_FAMILIES: Final[dict[str, str]] = {
    "sextic": "one sextic of time from the toe to the crest, fixed duration (Eq. 16; default)",
    "crowd-first": "minimum-jerk path through a crowd-first and a hoist-dominant via point, "
    "a duration of its own per cycle (hpinn.simulate.families)",
}
#: Hidden normal-resistance laws (``SimulationConfig.normal_law``).
NORMAL_LAWS: Final[dict[str, str]] = {
    "fill-compaction": "F_t (a_0 + a_f f) + compaction (hpinn.simulate._hidden; default)",
    "lip-bearing": "cot β (b_0 + b_f f) ω d (b_c c + b_γ γ g d) / (1 + Fr/Fr_0), not ∝ F_t "
    "(hpinn.simulate.families)",
}

B_0: Final = 1.0
B_FILL: Final = 4.0
B_COHESION: Final = 1.0
B_WEIGHT: Final = 0.5
FROUDE_0: Final = 0.02
#: Default duration of `other_family_config` in units of √(R/g).
DURATION_UNITS: Final = 12.12

Range = tuple[float, float]


class TipPath(Protocol):
    """A batch of tip paths: ``position(t)`` (m), ``(B, T, 2)``, differentiable in ``t`` (s)."""

    def position(self, t: Tensor) -> Tensor: ...


@dataclass(frozen=True)
class CrowdFirstConfig:
    """Ranges of the ``crowd-first`` family (module docstring); lengths × the reach R.

    Attributes:
        duration_share: u, the cycle's duration as a share of ``SimulationConfig.duration``.
        crowd_advance: u₁, horizontal advance from the toe to M₁ (× R).
        crowd_rise: e₁, height of M₁ above the floor as a share of the face's height there.
        hoist_advance: u₂, horizontal advance from M₁ to M₂ (× R).
        hoist_depth: u_d, depth of M₂ below the surface (× R; at most 80 % of the height of
            the face above the floor there).
        segment_pace: each of the three pieces takes a time proportional to its chord
            length times a factor drawn from this range (then normalised to T_i): the speed
            varies between the crowd, the hoist and the exit phase.
        crest_overshoot: u_C, distance of C beyond the crest (× R).
        exit_speed: tip speed at C as a share of |C − B| / T_i.
        exit_angle_deg: direction of the tip velocity at C above the horizontal (degrees).
    """

    duration_share: Range = (0.75, 1.0)
    crowd_advance: Range = (0.08, 0.14)
    crowd_rise: Range = (0.2, 0.5)
    hoist_advance: Range = (0.03, 0.07)
    hoist_depth: Range = (0.03, 0.06)
    segment_pace: Range = (0.8, 1.25)
    crest_overshoot: Range = (0.0, 0.05)
    exit_speed: Range = (0.3, 0.8)
    exit_angle_deg: Range = (60.0, 85.0)

    def __post_init__(self) -> None:
        for name, (low, high) in asdict(self).items():
            if not (math.isfinite(low) and math.isfinite(high) and 0.0 <= low <= high):
                raise ValueError(
                    f"CrowdFirstConfig.{name} must be a range (low, high) with 0 <= low <= "
                    f"high, got {(low, high)!r}"
                )
        if not (self.duration_share[0] > 0.0 and self.duration_share[1] <= 1.0):
            raise ValueError("CrowdFirstConfig.duration_share must lie inside (0, 1]")
        if self.crowd_rise[1] >= 1.0:
            raise ValueError("CrowdFirstConfig.crowd_rise must stay below 1 (M₁ inside the pile)")
        if not self.segment_pace[0] > 0.0:
            raise ValueError("CrowdFirstConfig.segment_pace must be > 0")
        if self.exit_angle_deg[1] > 90.0:
            raise ValueError("CrowdFirstConfig.exit_angle_deg must lie inside [0, 90] degrees")

    def to_dict(self) -> dict[str, Any]:
        """JSON-compatible dict (ranges as lists), recorded in the dataset metadata."""
        return {k: list(v) for k, v in asdict(self).items()}


@dataclass(frozen=True)
class MinimumJerkPath:
    """A batch of piecewise-quintic minimum-jerk tip paths, one duration per cycle.

    Attributes:
        coefficients: ``(B, 2, S, 6)``: axis (x, y), piece, coefficient c_k of
            p(σ) = Σ c_k σ^k in the normalised local time σ = τ − τ_j (τ = t / T_i).
        knots: ``(B, S + 1)`` normalised knot times 0 = τ_0 < … < τ_S = 1.
        durations: T_i (s), ``(B,)``.
    """

    coefficients: Tensor
    knots: Tensor
    durations: Tensor

    def position(self, t: Tensor) -> Tensor:
        """Tip position (m), ``(B, T, 2)``, at ``t`` (s) ``(B, T)``; held at C after T_i.

        Differentiable in ``t``: the piece index is piecewise constant, so automatic
        differentiation gives the exact derivatives (zero after T_i).
        """
        tau = torch.clamp(t / self.durations.unsqueeze(-1), 0.0, 1.0)  # (B, T)
        inner = self.knots[:, 1:-1].contiguous()
        piece = torch.searchsorted(inner, tau.detach().contiguous(), right=True)  # (B, T)
        start = torch.gather(self.knots, 1, piece)
        sigma = (tau - start).unsqueeze(1)  # (B, 1, T)
        n_coef = self.coefficients.shape[-1]
        index = piece.unsqueeze(1).unsqueeze(-1).expand(-1, 2, -1, n_coef)  # (B, 2, T, 6)
        c = torch.gather(self.coefficients, 2, index)  # (B, 2, T, 6)
        out = c[..., n_coef - 1]
        for k in range(n_coef - 2, -1, -1):
            out = out * sigma + c[..., k]
        return out.transpose(1, 2)  # (B, T, 2)


def _derivative_row(sigma: Tensor, order: int, n_coef: int = 6) -> Tensor:
    """d^order/dσ^order of [σ^0 … σ^5] at ``sigma`` ``(B,)``: ``(B, 6)``."""
    rows = []
    for k in range(n_coef):
        if k < order:
            rows.append(torch.zeros_like(sigma))
        else:
            factor = math.factorial(k) / math.factorial(k - order)
            rows.append(factor * sigma ** (k - order))
    return torch.stack(rows, -1)


def fit_minimum_jerk(
    points: Tensor,
    knots: Tensor,
    durations: Tensor,
    start_velocity: Tensor,
    end_velocity: Tensor,
) -> MinimumJerkPath:
    """The minimum-jerk path through ``points`` at ``knots`` (module docstring).

    Args:
        points: ``(B, S + 1, 2)`` (m): start, the S − 1 via points, end.
        knots: ``(B, S + 1)`` normalised times, 0 first, 1 last, strictly increasing.
        durations: T_i (s), ``(B,)``.
        start_velocity, end_velocity: ṗ at the ends (m/s), ``(B, 2)``; the acceleration is
            zero at both ends.

    Returns:
        `MinimumJerkPath` (float64 if the inputs are).
    """
    b, m, _ = points.shape
    s = m - 1
    if s < 1:
        raise ValueError("fit_minimum_jerk: need at least a start and an end point")
    gaps = knots[:, 1:] - knots[:, :-1]
    if bool((gaps <= 0).any()) or bool((knots[:, 0] != 0).any()) or bool((knots[:, -1] != 1).any()):
        raise ValueError("fit_minimum_jerk: knots must rise strictly from 0 to 1")
    if bool((durations <= 0).any()):
        raise ValueError("fit_minimum_jerk: durations must be > 0 s")
    dtype = points.dtype
    n = 6 * s
    a = torch.zeros(b, n, n, dtype=dtype)
    rhs = torch.zeros(b, n, 2, dtype=dtype)
    zero = torch.zeros(b, dtype=dtype)
    scale = durations.unsqueeze(-1)  # velocities in τ units: T_i ṗ
    row = 0

    def put(piece: int, sigma: Tensor, order: int, sign: float = 1.0) -> None:
        a[:, row, 6 * piece : 6 * piece + 6] += sign * _derivative_row(sigma, order)

    ends = (
        (0, zero, (points[:, 0], scale * start_velocity)),
        (s - 1, gaps[:, -1], (points[:, -1], scale * end_velocity)),
    )
    for piece, sigma, (position, velocity) in ends:
        for order, value in ((0, position), (1, velocity), (2, None)):
            put(piece, sigma, order)
            if value is not None:  # the acceleration is zero at both ends
                rhs[:, row] = value
            row += 1
    for j in range(1, s):  # interior via point j: end of piece j − 1, start of piece j
        put(j - 1, gaps[:, j - 1], 0)
        rhs[:, row] = points[:, j]
        row += 1
        put(j, zero, 0)
        rhs[:, row] = points[:, j]
        row += 1
        for order in range(1, 5):
            put(j - 1, gaps[:, j - 1], order)
            put(j, zero, order, -1.0)
            row += 1
    coeffs = torch.linalg.solve(a, rhs)  # (B, 6S, 2)
    coeffs = coeffs.reshape(b, s, 6, 2).permute(0, 3, 1, 2).contiguous()  # (B, 2, S, 6)
    return MinimumJerkPath(coefficients=coeffs, knots=knots, durations=durations)


def _uniform(bounds: Range, n: int, gen: torch.Generator) -> Tensor:
    low, high = bounds
    return low + (high - low) * torch.rand(n, generator=gen, dtype=torch.float64)


def draw_crowd_first(
    n: int,
    scene: SceneConfig,
    family: CrowdFirstConfig,
    shovel: ShovelConfig,
    duration: float,
    dt: float,
    gen: torch.Generator,
) -> tuple[MinimumJerkPath, PileSurface, Tensor]:
    """Draw ``n`` scenes (`hpinn.simulate.scene`) and their crowd-first paths.

    Returns:
        ``(path, piles, samples)``: ``samples`` ``(B,)`` int64 is each cycle's sample count
        T_i / Δt + 1.
    """
    length = reach(shovel)
    piles = draw_piles(n, scene, shovel, gen)
    floor = piles.floor_y.expand(n)
    steps = torch.round(_uniform(family.duration_share, n, gen) * duration / dt)
    steps = torch.clamp(steps, min=2.0)
    durations = steps * dt
    start = torch.stack([piles.toe_x, floor], dim=-1)
    x1 = piles.toe_x + _uniform(family.crowd_advance, n, gen) * length
    face1 = piles.height_at(x1) - floor
    y1 = floor + _uniform(family.crowd_rise, n, gen) * face1
    x2 = x1 + _uniform(family.hoist_advance, n, gen) * length
    face2 = piles.height_at(x2) - floor
    depth2 = torch.minimum(_uniform(family.hoist_depth, n, gen) * length, 0.8 * face2)
    y2 = piles.height_at(x2) - depth2
    end_x = piles.crest_x + _uniform(family.crest_overshoot, n, gen) * length
    end = torch.stack([end_x, piles.height_at(end_x)], dim=-1)
    mean_speed = torch.linalg.vector_norm(end - start, dim=-1) / durations
    exit_speed = _uniform(family.exit_speed, n, gen) * mean_speed
    angle = torch.deg2rad(_uniform(family.exit_angle_deg, n, gen))
    end_velocity = exit_speed.unsqueeze(-1) * torch.stack(
        [torch.cos(angle), torch.sin(angle)], dim=-1
    )
    points = torch.stack([start, torch.stack([x1, y1], -1), torch.stack([x2, y2], -1), end], dim=1)
    chords = torch.linalg.vector_norm(points[:, 1:] - points[:, :-1], dim=-1)  # (B, 3)
    pace = torch.stack([_uniform(family.segment_pace, n, gen) for _ in range(3)], dim=-1)
    elapsed = torch.cumsum(chords * pace, dim=-1)
    knots = torch.cat([torch.zeros_like(elapsed[:, :1]), elapsed / elapsed[:, -1:]], dim=-1)
    knots[:, -1] = 1.0
    path = fit_minimum_jerk(points, knots, durations, torch.zeros_like(start), end_velocity)
    return path, piles, steps.to(torch.int64) + 1


def lip_bearing_normal_resistance(
    depth: Tensor,
    speed: Tensor,
    loaded_mass: Tensor,
    *,
    material: MaterialConfig,
    density: float | Tensor,
    capacity: float | Tensor,
    dipper_width: float,
    dipper_length: float,
    gravity: float,
) -> Tensor:
    """The ``lip-bearing`` F_n (N), ``(B, T)``, of the module docstring.

    Args:
        depth: d (m), ``(B, T)``.
        speed: v = |ṗ| (m/s), ``(B, T)``.
        loaded_mass: m_t (kg), ``(B, T)``.
        material: the dug material (its cohesion c in Pa and cutting angle β in rad).
        density: γ (kg/m³) of the fill; capacity: V_cap (m³) (floats or ``(B, 1)``).
        dipper_width: ω (m); dipper_length: L_d (m); gravity: g (m/s²).
    """
    fill = torch.clamp(loaded_mass / (density * capacity), 0.0, 1.0)
    froude = speed * speed / (gravity * dipper_length)
    pressure = B_COHESION * material.cohesion + B_WEIGHT * material.density * gravity * depth
    angle = 1.0 / math.tan(material.cutting_angle)
    return (
        angle * (B_0 + B_FILL * fill) * dipper_width * depth * pressure / (1.0 + froude / FROUDE_0)
    )


def other_family_config(
    shovel: ShovelConfig,
    material: MaterialConfig,
    *,
    n_cycles: int = 300,
    noise: float = 0.05,
    seed: int = 0,
    dt: float = 0.1,
    duration: float | None = None,
) -> SimulationConfig:
    """A `SimulationConfig` of the second family for ``shovel`` (the robustness study's hook).

    ``trajectory_family="crowd-first"``, ``normal_law="lip-bearing"``; ``duration`` (s)
    defaults to the longest cycle 12.12 √(R/g) (16.0 s on the WK-55), rounded to a whole
    number of ``dt`` (s). Any other setting: ``dataclasses.replace`` on the result.
    """
    from hpinn.simulate.simulator import SimulationConfig

    if duration is None:
        unit = math.sqrt(reach(shovel) / shovel.gravity)
        duration = round(dt * round(DURATION_UNITS * unit / dt), 9)
    return SimulationConfig(
        shovel=shovel,
        material=material,
        n_cycles=n_cycles,
        noise=noise,
        seed=seed,
        dt=dt,
        duration=duration,
        trajectory_family="crowd-first",
        normal_law="lip-bearing",
    )

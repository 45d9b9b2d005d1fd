"""Tangential digging resistance by the McKyes trial-wedge method (paper Eqs. 2-5, conventions
§3, §6).

One module (over 400 lines): the McKyes factors and the trial-wedge search that minimises them
over ρ are one method; the search's tables exist only for these equations.

    F_t = F_c + F_v + F_s                                                            (Eq. 2)
    F_c = ω (γ g d² N_γ + c d N_c + γ v² d N_a)                                      (Eq. 3)
    N_γ = ½ (cot β + cot ρ) / E_N
    N_c = [1 + cot ρ cot(ρ + φ)] / E_N
    N_a = [tan ρ + cot(ρ + φ)] / (E_N (1 + tan ρ cot β))                 (erratum 2, McKyes)
    E_N = cos(β + δ) + sin(β + δ) cot(ρ + φ)
    F_v = ω d v² γ [tan ρ sin(ρ + φ) + cos(ρ + φ)] / [sin(β + δ + ρ + φ)(1 + tan ρ cot β)] (Eq. 4)
    F_s = 2 d³ γ g (cot β + cot ρ) sin(β + δ) √(cot²ρ + cot β cot ρ)
          / (3 sin(β + ρ + φ + δ))                                                (erratum 3)

Symbols: ω dipper width (m), γ bulk density (kg/m³), g gravity (m/s²), d depth of the teeth
below the pile surface (m), c cohesion (Pa), v tip speed (m/s), β cutting (rake) angle, δ
external (soil-steel) friction angle, φ internal friction angle, ρ failure-plane angle (rad).
Every force is in N and, under Froude scaling (lengths ×λ, speeds ×√λ, cohesion ×λ), scales
by λ³.

Note: multiplying numerator and denominator of N_a by sin(ρ + φ) shows that F_v of Eq. 4 is
identically ω γ v² d N_a, the inertial term already inside F_c: the paper's F_t counts the
inertia of the accelerated material twice. This module keeps the paper's sum (Eq. 2) as
printed, so that F_t is the paper's tangential resistance; the components are reported apart.

Failure angle (errata 1): the printed ρ = π − φ is not a failure angle. Following the method of
trial wedges, ρ minimises F_t over the admissible wedges. On (0, π) every factor above is
positive exactly when ρ < ρ_max = min(π/2, π − β − δ − φ) (E_N = sin(β+δ+ρ+φ)/sin(ρ+φ) > 0,
N_c ∝ cos φ / sin ρ, N_a ∝ cos φ / cos ρ, and the cot β terms stay positive for ρ < π − β), so
the search runs on [10⁻⁶ ρ_max, (1 − 10⁻⁶) ρ_max] and every candidate is additionally checked
(inadmissible candidates get +∞). The search (:class:`TrialWedgeSearch`) is a fixed grid of
``coarse_points`` cell centres on (0, ρ_max) plus both ends of the range (where ρ_max = π/2,
i.e. β + δ + φ < π/2, the surcharge term falls steeply as ρ → π/2 and the minimum can sit at
that end), refined ``refinements`` times on ``fine_points`` points spanning
±1 spacing around the current best, then a soft-min (softmax of −(F_i − F_min)/(τ F_min)) on
the last level gives the failure angle ρ̂ = Σ w_i ρ_i. The forces are the McKyes terms at ρ̂.
Since F is smooth and stationary in ρ at the minimiser, F(ρ̂) is within ~1e-9 (relative) of
the exact minimum, never below it, and its gradient with respect to d and v is the gradient of
the minimum (envelope theorem); ρ̂ itself is returned without gradient. The search minimises
F_t/d, which has the same minimiser for d > 0 and a well-defined limit at d = 0, so that a
zero depth gives zero forces with finite gradients.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple, Protocol

import torch
from torch import Tensor

from hpinn.physics.config import MaterialConfig

__all__ = [
    "MaterialParameters",
    "McKyesFactors",
    "McKyesForces",
    "TrialWedgeSearch",
    "admissible_failure_angle_max",
    "mckyes_factors",
    "mckyes_forces_at",
    "mckyes_resistance",
]

Scalar = float | Tensor


class MaterialParameters(Protocol):
    """What the McKyes forces read from a material: a :class:`MaterialConfig` or a stand-in
    whose parameters are tensors (γ kg/m³, c Pa, φ, δ, β rad)."""

    @property
    def density(self) -> float | Tensor: ...
    @property
    def cohesion(self) -> float | Tensor: ...
    @property
    def internal_friction(self) -> float | Tensor: ...
    @property
    def external_friction(self) -> float | Tensor: ...
    @property
    def cutting_angle(self) -> float | Tensor: ...


class McKyesFactors(NamedTuple):
    """Dimensionless McKyes factors at failure angle ρ (conventions §3), each ``(...)``.

    Attributes:
        n_gamma: N_γ (weight). n_c: N_c (cohesion). n_a: N_a (inertia, erratum 2).
        e_n: E_N (common denominator). surcharge: S = (cot β + cot ρ) sin(β + δ)
            √(cot²ρ + cot β cot ρ) / sin(β + ρ + φ + δ), so that F_s = (2/3) γ g d³ S.
        admissible: bool, every factor finite and positive and β + δ + ρ + φ < π.
    """

    n_gamma: Tensor
    n_c: Tensor
    n_a: Tensor
    e_n: Tensor
    surcharge: Tensor
    admissible: Tensor


class McKyesForces(NamedTuple):
    """Trial-wedge resistance (N) and the failure angle (rad), each ``(...)``.

    Attributes:
        cutting: F_c (Eq. 3). velocity: F_v (Eq. 4). surcharge: F_s (erratum 3).
        total: F_t = F_c + F_v + F_s (Eq. 2). failure_angle: ρ̂ (rad), detached.
    """

    cutting: Tensor
    velocity: Tensor
    surcharge: Tensor
    total: Tensor
    failure_angle: Tensor


@dataclass(frozen=True)
class TrialWedgeSearch:
    """Settings of the failure-angle search of :func:`mckyes_resistance`.

    Attributes:
        coarse_points: grid cells on (0, ρ_max); 64 cells resolve ρ to ~1.3° before refining.
        fine_points: points of each refinement level over ±1 spacing of the level above
            (each level divides the spacing by (fine_points − 1)/2 = 8 with 17).
        refinements: number of refinement levels (2: final spacing ρ_max/4096 ≈ 0.02°).
        temperature: τ, relative temperature of the soft-min on the last level: candidates
            within a fraction ~τ of the minimum force share the weight. 1e-6 spreads the weight
            over a few final grid points, so ρ̂ moves smoothly with d and v.
    """

    coarse_points: int = 64
    fine_points: int = 17
    refinements: int = 2
    temperature: float = 1e-6

    def __post_init__(self) -> None:
        if self.coarse_points < 4:
            raise ValueError(
                f"TrialWedgeSearch.coarse_points must be >= 4, got {self.coarse_points}"
            )
        if self.fine_points < 3 or self.fine_points % 2 == 0:
            raise ValueError(
                f"TrialWedgeSearch.fine_points must be odd and >= 3, got {self.fine_points}"
            )
        if self.refinements < 0:
            raise ValueError(f"TrialWedgeSearch.refinements must be >= 0, got {self.refinements}")
        if not (self.temperature > 0 and math.isfinite(self.temperature)):
            raise ValueError(
                f"TrialWedgeSearch.temperature must be finite and > 0, got {self.temperature}"
            )


DEFAULT_SEARCH = TrialWedgeSearch()

#: The search runs on [ρ_max·_EDGE, ρ_max·(1 − _EDGE)]: open ends, representable in float32.
_EDGE = 1e-6


def admissible_failure_angle_max(material: MaterialConfig) -> float:
    """ρ_max = min(π/2, π − β − δ − φ) (rad): admissible wedges have 0 < ρ < ρ_max
    (conventions §3)."""
    beta, delta, phi = (
        material.cutting_angle,
        material.external_friction,
        material.internal_friction,
    )
    return min(math.pi / 2.0, math.pi - beta - delta - phi)


def mckyes_factors(rho: Tensor, beta: Scalar, delta: Scalar, phi: Scalar) -> McKyesFactors:
    """McKyes factors N_γ, N_c, N_a, E_N and the surcharge factor at failure angle ρ (Eqs. 3, 5).

    N_γ = ½(cot β + cot ρ)/E_N, N_c = [1 + cot ρ cot(ρ+φ)]/E_N,
    N_a = [tan ρ + cot(ρ+φ)]/(E_N (1 + tan ρ cot β)) (erratum 2),
    E_N = cos(β+δ) + sin(β+δ) cot(ρ+φ),
    S = (cot β + cot ρ) sin(β+δ) √(cot²ρ + cot β cot ρ)/sin(β+ρ+φ+δ) (erratum 3; F_s = ⅔γ g d³ S).

    Args:
        rho: failure-plane angle ρ (rad), ``(...)``.
        beta: cutting angle β (rad). delta: external friction δ (rad). phi: internal friction
            φ (rad). Floats or tensors broadcasting with ``rho``.

    Returns:
        :class:`McKyesFactors` (dimensionless). Outside the admissible range the values are
        those of the formulas (possibly negative or NaN) and ``admissible`` is False.
    """
    beta_t = torch.as_tensor(beta, dtype=rho.dtype, device=rho.device)
    delta_t = torch.as_tensor(delta, dtype=rho.dtype, device=rho.device)
    phi_t = torch.as_tensor(phi, dtype=rho.dtype, device=rho.device)
    cot_b = 1.0 / torch.tan(beta_t)
    cot_r = 1.0 / torch.tan(rho)
    tan_r = torch.tan(rho)
    cot_rp = 1.0 / torch.tan(rho + phi_t)
    e_n = torch.cos(beta_t + delta_t) + torch.sin(beta_t + delta_t) * cot_rp
    n_gamma = 0.5 * (cot_b + cot_r) / e_n
    n_c = (1.0 + cot_r * cot_rp) / e_n
    wedge = 1.0 + tan_r * cot_b
    n_a = (tan_r + cot_rp) / (e_n * wedge)
    radicand = cot_r * cot_r + cot_b * cot_r
    total_angle = beta_t + rho + phi_t + delta_t
    surcharge = (
        (cot_b + cot_r)
        * torch.sin(beta_t + delta_t)
        * torch.sqrt(radicand.clamp_min(0.0))
        / torch.sin(total_angle)
    )
    admissible = (
        (rho > 0)
        & (total_angle < math.pi)
        & (e_n > 0)
        & (n_gamma > 0)
        & (n_c > 0)
        & (n_a > 0)
        & (wedge > 0)
        & (radicand >= 0)
        & (surcharge >= 0)
        & torch.isfinite(n_gamma)
        & torch.isfinite(n_c)
        & torch.isfinite(n_a)
        & torch.isfinite(surcharge)
    )
    return McKyesFactors(n_gamma, n_c, n_a, e_n, surcharge, admissible)


def mckyes_forces_at(
    rho: Tensor,
    depth: Tensor,
    speed: Tensor,
    material: MaterialParameters,
    width: Scalar,
    *,
    gravity: Scalar = 9.81,
) -> McKyesForces:
    """The McKyes forces (Eqs. 2-5, errata 2-3) for a GIVEN failure angle ρ (no minimisation).

    ``material`` may carry tensors (e.g. learnable parameters): the forces are differentiable
    in them.

    Args:
        rho: ρ (rad), broadcasting with ``depth``.
        depth: d (m), ``(...)``; negative values are treated as 0.
        speed: v, tip speed (m/s), ``(...)``.
        material: a :class:`~hpinn.physics.config.MaterialConfig` or any
            :class:`MaterialParameters`: γ (kg/m³), c (Pa), φ, δ, β (rad).
        width: ω, dipper width (m).
        gravity: g (m/s²).

    Returns:
        :class:`McKyesForces` (N) with ``failure_angle`` = ``rho``.
    """
    d = depth.clamp_min(0.0)
    beta, delta, phi = (
        torch.as_tensor(a, dtype=d.dtype, device=d.device)
        for a in (material.cutting_angle, material.external_friction, material.internal_friction)
    )
    gamma, c = material.density, material.cohesion
    f = mckyes_factors(rho, beta, delta, phi)
    v2 = speed * speed
    cutting = width * (gamma * gravity * d * d * f.n_gamma + c * d * f.n_c + gamma * v2 * d * f.n_a)
    # Eq. 4 as printed (identically ω γ v² d N_a, see the module docstring).
    velocity = (
        width
        * d
        * v2
        * gamma
        * (torch.tan(rho) * torch.sin(rho + phi) + torch.cos(rho + phi))
        / (torch.sin(beta + delta + rho + phi) * (1.0 + torch.tan(rho) / torch.tan(beta)))
    )
    surcharge = 2.0 * d * d * d * gamma * gravity * f.surcharge / 3.0
    total = cutting + velocity + surcharge
    return McKyesForces(cutting, velocity, surcharge, total, rho.expand_as(total))


def _force_per_depth(rho: Tensor, features: Tensor, material: MaterialConfig) -> Tensor:
    """F_t/d on candidate wedges: features ``(..., 4)`` [ωγg d, ωc, 2ωγv², ⅔γ g d²] times the
    factors [N_γ, N_c, N_a, S] at ``rho`` (``(..., K)`` or ``(K,)``); inadmissible -> +∞."""
    f = mckyes_factors(
        rho, material.cutting_angle, material.external_friction, material.internal_friction
    )
    value = (
        features[..., 0:1] * f.n_gamma
        + features[..., 1:2] * f.n_c
        + features[..., 2:3] * f.n_a
        + features[..., 3:4] * f.surcharge
    )
    return torch.where(f.admissible, value, torch.full_like(value, math.inf))


def _failure_angle(
    depth: Tensor,
    speed: Tensor,
    material: MaterialConfig,
    width: Scalar,
    gravity: Scalar,
    search: TrialWedgeSearch,
) -> Tensor:
    """Soft-argmin ρ̂ of F_t over admissible wedges (no gradient), ``(...)``."""
    with torch.no_grad():
        d = depth.clamp_min(0.0)
        gamma, c = material.density, material.cohesion
        w = torch.as_tensor(width, dtype=d.dtype, device=d.device)
        g = torch.as_tensor(gravity, dtype=d.dtype, device=d.device)
        v2 = speed * speed
        shape = (d + v2).shape
        d, v2 = d.expand(shape), v2.expand(shape)
        features = torch.stack(
            [
                w * gamma * g * d,
                w * c + torch.zeros_like(d),
                2.0 * w * gamma * v2,
                2.0 * gamma * g * d * d / 3.0,
            ],
            dim=-1,
        )
        table = _wedge_table(material, search, d.dtype, d.device)
        if table is not None:  # the candidates' factors depend on the material only: cached
            candidates, values = _search_table(table, features, search.fine_points)
        else:
            candidates, values = _search(features, material, search, d)
        f_min = values.min(dim=-1, keepdim=True).values
        scale = f_min.abs().clamp_min(torch.finfo(d.dtype).tiny) * search.temperature
        logits = torch.where(
            torch.isfinite(values), -(values - f_min) / scale, torch.full_like(values, -math.inf)
        )
        weights = torch.softmax(logits, dim=-1)
        return (weights * candidates).sum(dim=-1)


class _WedgeTable(NamedTuple):
    """The trial wedges of every search level for one material and search (no gradient).

    Level 0 is the coarse grid (K + 2 angles); level ℓ holds, for every wedge of level ℓ − 1
    (flat index i), its F refinement candidates at flat indices i·F … i·F + F − 1. ``factors``
    are [N_γ, N_c, N_a, S] of each wedge, ``admissible`` its admissibility.
    """

    rho: tuple[Tensor, ...]
    factors: tuple[Tensor, ...]  # each (M_ℓ, 4)
    admissible: tuple[Tensor, ...]


def _levels(material: MaterialConfig, search: TrialWedgeSearch, dtype: torch.dtype,
            device: torch.device) -> tuple[Tensor, float, float, list[float]]:  # fmt: skip
    """The coarse grid, the clamp bounds and the spacing h of each refinement level."""
    rho_max = admissible_failure_angle_max(material)
    k = search.coarse_points
    h = rho_max / k
    lo, hi = rho_max * _EDGE, rho_max * (1.0 - _EDGE)
    centres = (torch.arange(k, dtype=dtype, device=device) + 0.5) * h
    edges = torch.tensor([lo, hi], dtype=dtype, device=device)
    spacings = []
    for _ in range(search.refinements):
        spacings.append(h)
        h = h * 2.0 / (search.fine_points - 1)
    return torch.cat([edges[:1], centres, edges[1:]]), lo, hi, spacings


_TABLES: dict[tuple[object, ...], _WedgeTable] = {}


def _wedge_table(
    material: MaterialConfig, search: TrialWedgeSearch, dtype: torch.dtype, device: torch.device
) -> _WedgeTable | None:
    """The cached :class:`_WedgeTable` of a material given by plain numbers, or None (angles
    given as tensors, e.g. learned: no cache)."""
    angles = (material.cutting_angle, material.external_friction, material.internal_friction)
    if not all(isinstance(a, float | int) for a in angles):
        return None
    key = (*angles, search, dtype, str(device))
    table = _TABLES.get(key)
    if table is not None:
        return table
    with torch.inference_mode(False), torch.no_grad():
        grid, lo, hi, spacings = _levels(material, search, dtype, device)
        offsets = torch.linspace(-1.0, 1.0, search.fine_points, dtype=dtype, device=device)
        rhos = [grid]
        for h in spacings:
            rhos.append((rhos[-1].unsqueeze(-1) + h * offsets).clamp(lo, hi).reshape(-1))
        factors, admissible = [], []
        for rho in rhos:
            f = mckyes_factors(rho, *angles)
            factors.append(torch.stack([f.n_gamma, f.n_c, f.n_a, f.surcharge], dim=-1))
            admissible.append(f.admissible)
    table = _WedgeTable(tuple(rhos), tuple(factors), tuple(admissible))
    if len(_TABLES) >= 16:
        _TABLES.pop(next(iter(_TABLES)))
    _TABLES[key] = table
    return table


def _values(features: Tensor, factors: Tensor, admissible: Tensor) -> Tensor:
    """F_t/d of :func:`_force_per_depth` from the wedges' factors ``(..., M, 4)``."""
    value = (
        features[..., 0:1] * factors[..., 0]
        + features[..., 1:2] * factors[..., 1]
        + features[..., 2:3] * factors[..., 2]
        + features[..., 3:4] * factors[..., 3]
    )
    return torch.where(admissible, value, torch.full_like(value, math.inf))


def _search_table(table: _WedgeTable, features: Tensor, fine: int) -> tuple[Tensor, Tensor]:
    """The last level's candidates and F_t/d of :func:`_search`, by lookups in ``table``."""
    values = _values(features, table.factors[0], table.admissible[0])  # (..., K + 2)
    rows = torch.arange(table.rho[0].shape[0], device=features.device).expand(values.shape)
    best = values.argmin(dim=-1, keepdim=True)  # index into level 0
    span = torch.arange(fine, device=features.device)
    for level in range(1, len(table.rho)):
        rows = best * fine + span  # (..., F): the refinement candidates of the best wedge
        values = _values(features, table.factors[level][rows], table.admissible[level][rows])
        best = torch.gather(rows, -1, values.argmin(dim=-1, keepdim=True))
    return table.rho[-1][rows], values


def _search(
    features: Tensor, material: MaterialConfig, search: TrialWedgeSearch, d: Tensor
) -> tuple[Tensor, Tensor]:
    """The coarse grid, then ``search.refinements`` levels around the best wedge: the last
    level's candidates ``(..., F)`` and their F_t/d (inadmissible: +∞)."""
    grid, lo, hi, spacings = _levels(material, search, d.dtype, d.device)
    k = search.coarse_points
    values = _force_per_depth(grid, features, material)  # (..., K + 2)
    best = grid[values.argmin(dim=-1)]  # (...)
    offsets = torch.linspace(-1.0, 1.0, search.fine_points, dtype=d.dtype, device=d.device)
    candidates = grid.expand(*d.shape, k + 2)
    for h in spacings:
        candidates = (best.unsqueeze(-1) + h * offsets).clamp(lo, hi)  # (..., F)
        values = _force_per_depth(candidates, features, material)
        best = torch.gather(candidates, -1, values.argmin(dim=-1, keepdim=True)).squeeze(-1)
    return candidates, values


def mckyes_resistance(
    depth: Tensor,
    speed: Tensor,
    material: MaterialConfig,
    width: Scalar,
    *,
    gravity: Scalar = 9.81,
    search: TrialWedgeSearch = DEFAULT_SEARCH,
) -> McKyesForces:
    """Tangential digging resistance F_t = F_c + F_v + F_s by trial wedges (Eqs. 2-5, errata 1-3).

    The failure angle ρ̂ minimises F_t over the admissible wedges (module docstring; grid and
    soft-min of ``search``); the forces are the McKyes terms at ρ̂, differentiable in ``depth``
    and ``speed``.

    Args:
        depth: d (m), ``(...)``; values < 0 are treated as 0 (out of the pile: no force).
        speed: v, tip speed (m/s), broadcasting with ``depth``.
        material: :class:`~hpinn.physics.config.MaterialConfig` (γ kg/m³, c Pa, angles rad).
        width: ω, dipper width (m).
        gravity: g (m/s²).
        search: :class:`TrialWedgeSearch` settings.

    Returns:
        :class:`McKyesForces`: ``cutting``, ``velocity``, ``surcharge``, ``total`` (N) and
        ``failure_angle`` ρ̂ (rad), each of the broadcast shape of ``depth`` and ``speed``.
    """
    rho = _failure_angle(depth, speed, material, width, gravity, search)
    return mckyes_forces_at(rho, depth, speed, material, width, gravity=gravity)

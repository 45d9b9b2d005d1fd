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
from functools import lru_cache
from typing import NamedTuple, Protocol

import numpy as np
import numpy.typing as npt
import torch
from torch import Tensor

from hpinn.physics._tensor import numpy_path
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
    "mckyes_total",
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


def _angle(value: Scalar, like: Tensor) -> Scalar:
    """A material angle as it enters the formulas: a float stays a float (its trigonometry is
    then done once in Python), a tensor is cast to ``like``'s dtype and device."""
    if isinstance(value, float | int):
        return float(value)
    return torch.as_tensor(value, dtype=like.dtype, device=like.device)


def _sin(x: Scalar) -> Scalar:
    return math.sin(x) if isinstance(x, float) else torch.sin(x)


def _cos(x: Scalar) -> Scalar:
    return math.cos(x) if isinstance(x, float) else torch.cos(x)


def _tan(x: Scalar) -> Scalar:
    return math.tan(x) if isinstance(x, float) else torch.tan(x)


class _Terms(NamedTuple):
    """The McKyes factors of :func:`mckyes_factors` with the intermediate values that the
    admissibility check and Eq. 4 reuse (so that each is computed once)."""

    n_gamma: Tensor
    n_c: Tensor
    n_a: Tensor
    e_n: Tensor
    surcharge: Tensor
    tan_r: Tensor
    cot_b: Scalar
    wedge: Tensor
    radicand: Tensor
    total_angle: Tensor
    sin_total: Tensor


def _terms(rho: Tensor, beta: Scalar, delta: Scalar, phi: Scalar) -> _Terms:
    """The factors of :func:`mckyes_factors` (the equations are in its docstring)."""
    beta, delta, phi = (_angle(a, rho) for a in (beta, delta, phi))
    cot_b = 1.0 / _tan(beta)
    tan_r = torch.tan(rho)
    cot_r = 1.0 / tan_r
    cot_rp = 1.0 / torch.tan(rho + phi)
    sin_bd = _sin(beta + delta)
    e_n = sin_bd * cot_rp + _cos(beta + delta)
    inv_e_n = 1.0 / e_n
    cot_sum = cot_r + cot_b
    n_gamma = 0.5 * cot_sum * inv_e_n
    n_c = (cot_r * cot_rp + 1.0) * inv_e_n
    wedge = tan_r * cot_b + 1.0
    n_a = (tan_r + cot_rp) / (e_n * wedge)
    radicand = cot_r * cot_sum  # cot²ρ + cot β cot ρ
    total_angle = rho + (beta + phi + delta)
    sin_total = torch.sin(total_angle)
    surcharge = cot_sum * sin_bd * torch.sqrt(radicand.clamp_min(0.0)) / sin_total
    return _Terms(n_gamma, n_c, n_a, e_n, surcharge, tan_r, cot_b, wedge, radicand,
                  total_angle, sin_total)  # fmt: skip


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
    t = _terms(rho, beta, delta, phi)
    finite = torch.isfinite(torch.stack([t.n_gamma, t.n_c, t.n_a, t.surcharge])).all(dim=0)
    admissible = (
        (rho > 0)
        & (t.total_angle < math.pi)
        & (t.e_n > 0)
        & (t.n_gamma > 0)
        & (t.n_c > 0)
        & (t.n_a > 0)
        & (t.wedge > 0)
        & (t.radicand >= 0)
        & (t.surcharge >= 0)
        & finite
    )
    return McKyesFactors(t.n_gamma, t.n_c, t.n_a, t.e_n, t.surcharge, admissible)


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
        _angle(a, d)
        for a in (material.cutting_angle, material.external_friction, material.internal_friction)
    )
    gamma, c = material.density, material.cohesion
    f = _terms(rho, beta, delta, phi)
    v2 = speed * speed
    wd = width * d
    cutting = wd * (gamma * gravity * d * f.n_gamma + c * f.n_c + gamma * v2 * f.n_a)
    # Eq. 4 as printed (identically ω γ v² d N_a, see the module docstring); the denominator
    # sin(β + δ + ρ + φ)(1 + tan ρ cot β) reuses the factors' sin_total and wedge.
    rho_phi = rho + phi
    velocity = (
        wd
        * v2
        * gamma
        * (f.tan_r * torch.sin(rho_phi) + torch.cos(rho_phi))
        / (f.sin_total * f.wedge)
    )
    surcharge = (2.0 * gamma * gravity / 3.0) * d * d * d * f.surcharge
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
        v2 = speed * speed
        shape = (d + v2).shape
        d, v2 = d.expand(shape), v2.expand(shape)
        table = _wedge_table(material, search, d.dtype, d.device)
        if table is not None:  # the candidates' factors depend on the material only: cached
            # F_t/d = [d, 1, v², d²] · [ωγg N_γ, ωc N_c, 2ωγ N_a, ⅔γg S]: the basis times
            # these coefficients, then one product with the wedges' factors per level.
            coefficients = _coefficients(width, gamma, c, gravity, d)
            basis = torch.stack([d, torch.ones_like(d), v2, d * d], dim=-1) * coefficients
            return _soft_min(table, basis, search)
        w = torch.as_tensor(width, dtype=d.dtype, device=d.device)
        g = torch.as_tensor(gravity, dtype=d.dtype, device=d.device)
        features = torch.stack(
            [
                w * gamma * g * d,
                w * c + torch.zeros_like(d),
                2.0 * w * gamma * v2,
                2.0 * gamma * g * d * d / 3.0,
            ],
            dim=-1,
        )
        candidates, values = _search(features, material, search, d)
        return _soft_angle(candidates, values, search)


def _soft_angle(candidates: Tensor, values: Tensor, search: TrialWedgeSearch) -> Tensor:
    """ρ̂ = Σ w_i ρ_i, w = softmax(−(F_i − F_min)/(τ |F_min|)) on the last level's candidates."""
    f_min = values.min(dim=-1, keepdim=True).values
    scale = f_min.abs().clamp_min(torch.finfo(values.dtype).tiny) * search.temperature
    # inadmissible wedges (+∞) get logit −∞, weight 0
    weights = torch.softmax((f_min - values) / scale, dim=-1)
    return (weights * candidates).sum(dim=-1)


def _soft_min(table: _WedgeTable, basis: Tensor, search: TrialWedgeSearch) -> Tensor:
    """ρ̂ of the cached ``table`` for ``basis`` ``(..., 4)`` (no gradient)."""
    with torch.no_grad():
        candidates, values = _search_table(table, basis, search.fine_points)
        return _soft_angle(candidates, values, search)


def _coefficients(width: Scalar, gamma: Scalar, c: Scalar, gravity: Scalar, like: Tensor) -> Tensor:
    """[ωγg, ωc, 2ωγ, ⅔γg], the coefficients of the search basis [d, 1, v², d²], ``(4,)``."""
    values = (width * gamma * gravity, width * c, 2.0 * width * gamma, 2.0 * gamma * gravity / 3.0)
    if all(isinstance(v, float | int) for v in values):
        return _constant(tuple(float(v) for v in values), like.dtype, like.device)
    return torch.stack([torch.as_tensor(v, dtype=like.dtype, device=like.device) for v in values])


@lru_cache(maxsize=64)
def _constant(values: tuple[float, ...], dtype: torch.dtype, device: torch.device) -> Tensor:
    """A cached constant tensor (an ordinary one even when first built under inference_mode)."""
    with torch.inference_mode(False):
        return torch.tensor(values, dtype=dtype, device=device)


class _WedgeTable(NamedTuple):
    """The trial wedges of every search level for one material and search (no gradient).

    Level 0 is the coarse grid (K + 2 angles); level ℓ holds, for every wedge of level ℓ − 1
    (flat index i), its F refinement candidates at flat indices i·F … i·F + F − 1. ``factors``
    are [N_γ, N_c, N_a, S] of each wedge, zero where it is inadmissible, and ``penalty`` is 0
    for an admissible wedge and +∞ otherwise (so F_t/d = basis · factors + penalty).
    """

    rho: tuple[Tensor, ...]
    factors: tuple[Tensor, ...]  # each (M_ℓ, 4)
    penalty: tuple[Tensor, ...]  # each (M_ℓ,)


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
        factors, penalty = [], []
        for rho in rhos:
            f = mckyes_factors(rho, *angles)
            stacked = torch.stack([f.n_gamma, f.n_c, f.n_a, f.surcharge], dim=-1)
            factors.append(torch.where(f.admissible.unsqueeze(-1), stacked, 0.0))
            penalty.append(torch.where(f.admissible, 0.0, math.inf).to(dtype))
    table = _WedgeTable(tuple(rhos), tuple(factors), tuple(penalty))
    if len(_TABLES) >= 16:
        _TABLES.pop(next(iter(_TABLES)))
    _TABLES[key] = table
    return table


def _search_table(table: _WedgeTable, basis: Tensor, fine: int) -> tuple[Tensor, Tensor]:
    """The last level's candidates and F_t/d of :func:`_search`, by lookups in ``table``;
    ``basis`` ``(..., 4)`` is [d, 1, v², d²] times the coefficients of :func:`_coefficients`."""
    lead = basis.shape[:-1]
    flat = basis.reshape(-1, 4)
    values = torch.addmm(table.penalty[0], flat, table.factors[0].T)  # (N, K + 2)
    best = values.argmin(dim=-1, keepdim=True)  # index into level 0
    span = torch.arange(fine, device=basis.device)
    column = flat.unsqueeze(-1)  # (N, 4, 1)
    for level in range(1, len(table.rho)):
        rows = best * fine + span  # (N, F): the refinement candidates of the best wedge
        flat_rows = rows.reshape(-1)  # lookups by index_select (cheaper than advanced indexing)
        factors = table.factors[level].index_select(0, flat_rows).view(*rows.shape, 4)
        values = torch.bmm(factors, column).squeeze(-1)
        values = values + table.penalty[level].index_select(0, flat_rows).view(rows.shape)
        best = torch.gather(rows, -1, values.argmin(dim=-1, keepdim=True))
    if len(table.rho) == 1:
        rows = torch.arange(values.shape[-1], device=basis.device).expand_as(values)
    rho = table.rho[-1].index_select(0, rows.reshape(-1)).view(rows.shape)
    return rho.reshape(*lead, -1), values.reshape(*lead, -1)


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


def mckyes_total(
    depth: Tensor,
    speed: Tensor,
    material: MaterialConfig,
    width: float,
    *,
    gravity: float = 9.81,
    search: TrialWedgeSearch = DEFAULT_SEARCH,
) -> Tensor:
    """The total F_t of :func:`mckyes_resistance` alone, in the search's own linear form.

    Since F_v of Eq. 4 is identically ω γ v² d N_a (module docstring), Eqs. 2-5 at ρ̂ are

        F_t = d · [ωγg d, ωc, 2ωγ v², ⅔γg d²] · [N_γ, N_c, N_a, S](ρ̂)          (N)

    with the basis the search itself minimises over ρ: the same value as
    ``mckyes_resistance(...).total`` to float rounding, differentiable in ``depth`` and
    ``speed``, in about half the operations (the failure angle is searched once, the
    components are not formed).

    Args:
        depth: d (m), ``(...)``; values < 0 are treated as 0.
        speed: v (m/s), broadcasting with ``depth``.
        material: a :class:`~hpinn.physics.config.MaterialConfig` of plain numbers (γ kg/m³,
            c Pa, angles rad).
        width: ω (m). gravity: g (m/s²). search: :class:`TrialWedgeSearch` settings.

    Returns:
        F_t (N), the broadcast shape of ``depth`` and ``speed``.
    """
    if depth.shape == speed.shape and depth.dtype == speed.dtype and numpy_path(depth, speed):
        # a short input without a graph (one window): the whole F_t in NumPy
        table = _wedge_table(material, search, depth.dtype, depth.device)
        coefficients = _coefficients(width, material.density, material.cohesion, gravity, depth)
        if table is not None and numpy_path(coefficients):
            dn, sn = depth.numpy(), speed.numpy()
            angles = (float(material.cutting_angle), float(material.external_friction),
                      float(material.internal_friction))  # fmt: skip
            return _mckyes_total_numpy(
                np.maximum(dn, dn.dtype.type(0.0)), sn * sn, table, coefficients, angles, search
            )
    d = depth.clamp_min(0.0)
    v2 = speed * speed
    shape = (d + v2).shape
    d, v2 = d.expand(shape), v2.expand(shape)
    table = _wedge_table(material, search, d.dtype, d.device)
    if table is None:  # angles given as tensors: the general path
        return mckyes_resistance(depth, speed, material, width, gravity=gravity,
                                 search=search).total  # fmt: skip
    gamma, c = material.density, material.cohesion
    coefficients = _coefficients(width, gamma, c, gravity, d)
    beta, delta, phi = (
        float(a)
        for a in (material.cutting_angle, material.external_friction, material.internal_friction)
    )
    if numpy_path(d, v2, coefficients):
        return _mckyes_total_numpy(d.numpy(), v2.numpy(), table, coefficients,
                                   (beta, delta, phi), search)  # fmt: skip
    basis = torch.stack([d, torch.ones_like(d), v2, d * d], dim=-1) * coefficients
    rho = _soft_min(table, basis.detach(), search)
    f = _terms(rho, beta, delta, phi)
    factors = torch.stack([f.n_gamma, f.n_c, f.n_a, f.surcharge], dim=-1)
    return d * (basis * factors).sum(dim=-1)


def _mckyes_total_numpy(
    dn: npt.NDArray[np.floating],
    v2n: npt.NDArray[np.floating],
    table: _WedgeTable,
    coefficients: Tensor,
    angles: tuple[float, float, float],
    search: TrialWedgeSearch,
) -> Tensor:
    """:func:`mckyes_total`'s table path (:func:`_search_table`, :func:`_soft_angle`,
    :func:`_terms`) in NumPy on the same arrays and dtype: the same F_t to float rounding
    (``tests/physics/test_soil.py`` compares the two). No gradient
    (:func:`hpinn.physics._tensor.numpy_path`). ``dn`` = max(d, 0) and ``v2n`` = v², of one
    shape."""
    lead = dn.shape
    basis = np.empty((*lead, 4), dtype=dn.dtype)  # [d, 1, v², d²] (np.stack costs twice this)
    basis[..., 0], basis[..., 1], basis[..., 2], basis[..., 3] = dn, 1.0, v2n, dn * dn
    basis *= coefficients.numpy()
    flat = basis.reshape(-1, 4)
    factors = [f.numpy() for f in table.factors]
    penalty = [p.numpy() for p in table.penalty]
    values = flat @ factors[0].T + penalty[0]  # (N, K + 2)
    if len(table.rho) == 1:  # no refinement: the candidates are the grid
        rows = np.broadcast_to(np.arange(values.shape[-1]), values.shape)
    best = values.argmin(axis=-1)[:, None]
    span = np.arange(search.fine_points)
    for level in range(1, len(table.rho)):
        rows = best * search.fine_points + span  # (N, F)
        # lookups by take (a third of the cost of fancy indexing on these small arrays)
        found = factors[level].take(rows, axis=0)  # (N, F, 4)
        values = np.einsum("nfk,nk->nf", found, flat) + penalty[level].take(rows)
        best = best * search.fine_points + values.argmin(axis=-1)[:, None]  # rows[argmin]
    candidates = table.rho[-1].numpy().take(rows)
    # the soft minimum of _soft_angle: softmax(−(F_i − F_min)/(τ |F_min|)), its largest logit 0
    f_min = values.min(axis=-1, keepdims=True)
    scale = np.maximum(np.abs(f_min), np.finfo(values.dtype).tiny) * search.temperature
    weights = np.exp((f_min - values) / scale)
    rho = (weights * candidates).sum(axis=-1) / weights.sum(axis=-1)
    beta, delta, phi = angles  # the factors of _terms, the material's trigonometry in Python
    cot_b = 1.0 / math.tan(beta)
    sin_bd, cos_bd = math.sin(beta + delta), math.cos(beta + delta)
    tan_r = np.tan(rho)
    cot_r = 1.0 / tan_r
    cot_rp = 1.0 / np.tan(rho + phi)
    e_n = sin_bd * cot_rp + cos_bd
    inv_e_n = 1.0 / e_n
    cot_sum = cot_r + cot_b
    n_gamma = 0.5 * cot_sum * inv_e_n
    n_c = (cot_r * cot_rp + 1.0) * inv_e_n
    n_a = (tan_r + cot_rp) / (e_n * (tan_r * cot_b + 1.0))
    radicand = np.maximum(cot_r * cot_sum, 0.0)
    surcharge = cot_sum * sin_bd * np.sqrt(radicand) / np.sin(rho + (beta + phi + delta))
    factor = np.empty_like(basis)
    factor[..., 0], factor[..., 1], factor[..., 2], factor[..., 3] = (
        a.reshape(lead) for a in (n_gamma, n_c, n_a, surcharge)
    )
    return torch.from_numpy(dn * (basis * factor).sum(axis=-1))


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

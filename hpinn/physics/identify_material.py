"""Identification of the material's McKyes parameters from the samples IN the pile.

Once the rigid body is identified (:mod:`hpinn.physics.identify`, the samples out of the pile),
the two measured motor forces of a sample in the pile hold the 2-D tip resistance; with the
analytical method's structure (the swept-volume load and the McKyes force, conventions §2-3)
they determine the material. The model of the motor forces (Eq. 17, Q_M = G F):

    Q_M = Q_0 + γ Y_γ − F_t R_t − F_n R_n                                              (1)
    Q_0 = inverse dynamics of the identified shovel with an empty dipper (m_t = 0)
    Y_γ = Q(m_t = v, ṁ_t = v̇) − Q_0,  v(t) = V_cap s(V(t)/V_cap),  V(t) = ∫ ω d |ṗ| dt
    F_t = γ a(d, |ṗ|; ρ̂) + c b(d; ρ̂)                          (McKyes, Eqs. 2-5, errata 2-3)
    a = ω d (g d N_γ + 2 |ṗ|² N_a) + ⅔ g d³ S,   b = ω d N_c
    R_t, R_n = generalised force of a unit −v̂ and n̂ at the tip (F_res = −F_t v̂ + F_n n̂)

(γ bulk density, kg/m³; c cohesion, Pa; v the loaded volume per unit density, m³, i.e. the
swept volume V with the dipper's saturation s of :mod:`hpinn.physics.loading`, so that
m_t = γ v exactly; ω dipper width, d depth, m; |ṗ| tip speed, m/s; g gravity, m/s²; N_γ, N_c,
N_a, S the McKyes factors at the trial-wedge failure angle ρ̂, which depends on φ, δ, β and on
c/γ; Q in [N·m, N]). At a fixed ρ̂, (1) is linear in (γ, c), and since ρ̂ minimises F_t the
Jacobian of F_t in (γ, c) is exactly (a, b) at ρ̂ (envelope theorem): Gauss-Newton on (γ, c)
re-solves the linear problem at the new ρ̂ and converges in a few steps.

F_n is not modelled (the analytical F_n = k F_t is not the truth, and any law would bias the
material): it is a free unknown per sample, eliminated exactly by projecting each sample's
weighted force residual W(F − G⁻¹Q) onto the direction orthogonal to W G⁻¹ R_n. What remains
of a sample in the pile is one equation (the power balance q̇·Q_M = q̇·Q_rigid + F_t |ṗ|
weighted in the force metric: R_n does no work). The samples out of the pile after the dipper
has entered (loaded, F_t = F_n = 0) keep both equations: there m_t = γ v is the only material
term, so they tie γ to the load law.

The internal friction φ (rad) is searched by variable projection (a grid of
``friction_grid`` values within ± ``friction_search`` of the believed φ, then a parabolic
refinement), (γ, c) solved at each; δ and β are held at the believed values (they enter the
same factors N_γ, N_c, N_a, S as φ and are not searched; flagged).
Standard errors: σ² (JᵀJ)⁻¹ of the full Jacobian in (γ, c, φ) (φ's column by central
differences); they ignore the time correlation that the motion fusion leaves in the residuals,
so, as for the rigid body, they are a lower bound. A number whose standard error exceeds its
limit is held at the believed value and the others are refitted without it; c and φ trade off
(a larger φ does what a larger c does over the dug depths), so when either is loose both are
held (one held at a wrong value would drag the other: at ±10 % noise c held at 7000 Pa moved
φ to 31.6° for a true 38°).

Source of the McKyes structure: McKyes, *Soil Cutting and Tillage*, Elsevier 1985, ch. 4 (via
the paper's Eqs. 2-5); variable projection: Golub & Pereyra, SIAM J. Numer. Anal. 10 (1973).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, NamedTuple

import torch
from torch import Tensor

from hpinn.physics import dynamics, kinematics, loading, soil
from hpinn.physics.config import MaterialConfig, ShovelConfig
from hpinn.physics.identify import (
    IdentificationError,
    ParameterEstimate,
    _fused,
    find_estimate,
)
from hpinn.types import SequenceBatch

__all__ = [
    "MATERIAL_PARAMETERS",
    "MaterialIdentificationConfig",
    "MaterialIdentificationResult",
    "identify_material",
    "material_design",
]

MATERIAL_PARAMETERS: tuple[str, ...] = (
    "density",
    "cohesion",
    "internal_friction",
    "external_friction",
    "cutting_angle",
)
"""The material numbers, in the order of :attr:`MaterialIdentificationResult.parameters`."""


@dataclass(frozen=True)
class MaterialIdentificationConfig:
    """Settings of :func:`identify_material`.

    Attributes:
        depth_tolerance: a sample is in the pile where d > this (m).
        motion_smoothing: window of the motion fusion (s), as in the rigid-body fit.
        identify_friction: search φ (else it stays the believed one).
        friction_search: half-width of the φ grid (rad; default 8°).
        friction_grid: grid points of the φ search (odd).
        gauss_newton_steps: most Gauss-Newton steps on (γ, c) at one φ.
        max_relative_error: γ is identified when its standard error is below this fraction
            of its value.
        max_cohesion_error: c likewise (a looser default: the file's cohesion is typically
            uncertain by far more, and an estimate to ±25 % still beats it).
        max_friction_error: φ is identified when its standard error is below this (rad; 1°).
        max_condition: largest condition number (column-scaled Jacobian) still well posed.
        relative_noise: weight each force by 1/|F̂| (F̂ the fitted force, floored at 10 % of
            the RMS) after a first fit with uniform weights, and refit (conventions §4).
        min_samples: fewest samples in the pile.
    """

    depth_tolerance: float = 0.0
    motion_smoothing: float = 2.0
    identify_friction: bool = True
    friction_search: float = math.radians(8.0)
    friction_grid: int = 9
    gauss_newton_steps: int = 8
    max_relative_error: float = 0.05
    max_cohesion_error: float = 0.25
    max_friction_error: float = math.radians(1.0)
    max_condition: float = 1e4
    relative_noise: bool = True
    min_samples: int = 30

    def __post_init__(self) -> None:
        if self.depth_tolerance < 0 or self.motion_smoothing < 0:
            raise ValueError(
                "MaterialIdentificationConfig: depth_tolerance and motion_smoothing must be >= 0"
            )
        if self.friction_grid < 3 or self.friction_grid % 2 == 0:
            raise ValueError(
                f"MaterialIdentificationConfig.friction_grid must be odd and >= 3, got "
                f"{self.friction_grid}"
            )
        if not 0 < self.friction_search < math.pi / 4:
            raise ValueError("MaterialIdentificationConfig.friction_search must lie in (0, π/4)")


class _Unit(NamedTuple):
    """A stand-in material (:class:`hpinn.physics.soil.MaterialParameters`) for the McKyes
    force per unit γ (density 1, cohesion 0) or per unit c (density 0, cohesion 1)."""

    density: float
    cohesion: float
    internal_friction: float
    external_friction: float
    cutting_angle: float


class MaterialDesign(NamedTuple):
    """The material-independent parts of (1) on the samples used, each ``(N, 2)`` in
    forces [F_r, F_h] (N) per unit of the named quantity (G⁻¹ applied).

    Attributes:
        measured: F, the measured motor forces. rigid: G⁻¹ Q_0. load: G⁻¹ Y_γ (per kg/m³).
        tangential: G⁻¹ R_t (per N of F_t). normal: G⁻¹ R_n (per N of F_n).
        depth, speed: d (m), |ṗ| (m/s), ``(N,)``. inside: ``(N,)`` bool, in the pile.
        width: ω, the dipper width (m). gravity: g (m/s²).
    """

    measured: Tensor
    rigid: Tensor
    load: Tensor
    tangential: Tensor
    normal: Tensor
    depth: Tensor
    speed: Tensor
    inside: Tensor
    width: float
    gravity: float


def material_design(
    batch: SequenceBatch, shovel: ShovelConfig, *, motion_smoothing: float = 2.0,
    depth_tolerance: float = 0.0,
) -> MaterialDesign:  # fmt: skip
    """The terms of (1) (module docstring) on the samples after the dipper's first entry.

    Args:
        batch: cycles with measured motor forces (raw motion: fused here).
        shovel: the (identified) shovel.
        motion_smoothing: fusion window (s). depth_tolerance: in the pile where d > this (m).

    Raises:
        IdentificationError: no motor forces.
    """
    if batch.motor_forces is None:
        raise IdentificationError(
            "material identification needs the measured hoist_force and crowd_force columns"
        )
    q, qd, qdd = _fused(batch, motion_smoothing)
    depth = batch.depth.double().clamp_min(0.0) * batch.mask
    s = shovel
    speed = kinematics.tip_velocity(q[..., 0], q[..., 1], qd[..., 0], qd[..., 1],
                                    s.dipper_length).norm(dim=-1)  # fmt: skip
    unit_load = loading.loaded_mass(depth, speed, batch.dt.double(), width=s.dipper_width,
                                    density=1.0, capacity=s.dipper_capacity)  # fmt: skip
    empty = dynamics.ShovelMasses.from_config(s)
    q_0 = dynamics.inverse_dynamics(q, qd, qdd, empty, m_d_dot=torch.zeros_like(depth))
    loaded = dynamics.ShovelMasses.from_config(s, loaded_mass=unit_load.mass)
    y_load = dynamics.inverse_dynamics(q, qd, qdd, loaded, m_d_dot=unit_load.rate) - q_0
    one, zero = torch.ones_like(depth), torch.zeros_like(depth)
    r_t = dynamics.resistance_generalized_force(q, qd, one, zero, s.dipper_length)
    r_n = dynamics.resistance_generalized_force(q, qd, zero, one, s.dipper_length)
    inside = (depth > depth_tolerance) & batch.mask
    entered = torch.cummax(inside.to(torch.int64), dim=1).values.bool() & batch.mask
    sheave = (s.sheave_x, s.sheave_y)

    def forces(gen: Tensor) -> Tensor:
        f = dynamics.motor_forces_from_generalized(q[entered], gen[entered], sheave)
        return torch.stack([f.hoist, f.crowd], dim=-1)

    return MaterialDesign(
        measured=batch.motor_forces.double()[entered],
        rigid=forces(q_0),
        load=forces(y_load),
        tangential=forces(-r_t),  # Q_M = … − F_t R_t: the column of +F_t
        normal=forces(-r_n),
        depth=depth[entered],
        speed=speed[entered],
        inside=inside[entered],
        width=float(s.dipper_width),
        gravity=float(s.gravity),
    )


def _per_unit(design: MaterialDesign, material: MaterialConfig, gamma: float, c: float,
              phi: float) -> tuple[Tensor, Tensor]:  # fmt: skip
    """(a, b) of (1): F_t per unit γ and per unit c at the failure angle ρ̂ of (γ, c, φ)."""
    current = replace(material, density=max(gamma, 1.0), cohesion=max(c, 0.0),
                      internal_friction=phi)  # fmt: skip
    width = design.width
    rho = soil.mckyes_resistance(
        design.depth, design.speed, current, width, gravity=design.gravity
    ).failure_angle
    angles = (phi, material.external_friction, material.cutting_angle)
    a = soil.mckyes_forces_at(
        rho, design.depth, design.speed, _Unit(1.0, 0.0, *angles), width, gravity=design.gravity
    )
    b = soil.mckyes_forces_at(
        rho, design.depth, design.speed, _Unit(0.0, 1.0, *angles), width, gravity=design.gravity
    )
    return a.total, b.total


class _Solved(NamedTuple):
    theta: Tensor  # (2,) γ, c
    residual: Tensor  # (M,) weighted, F_n projected out
    columns: Tensor  # (M, 2) weighted, projected design of (γ, c)


def _project(design: MaterialDesign, weights: Tensor, target: Tensor, cols: Tensor) -> tuple[
        Tensor, Tensor]:  # fmt: skip
    """Weight, and remove the free F_n of each sample in the pile (module docstring).

    target ``(N, 2)``, cols ``(N, 2, P)`` -> ``(2N,)``, ``(2N, P)``."""
    n = design.normal * weights * design.inside.unsqueeze(-1)  # (N, 2), zero out of the pile
    unit = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-300)
    t = target * weights
    c = cols * weights.unsqueeze(-1)
    t = t - unit * (unit * t).sum(-1, keepdim=True)
    c = c - unit.unsqueeze(-1) * (unit.unsqueeze(-1) * c).sum(-2, keepdim=True)
    return t.reshape(-1), c.reshape(-1, cols.shape[-1])


def _solve(design: MaterialDesign, material: MaterialConfig, weights: Tensor, phi: float,
           start: tuple[float, float], steps: int, free: tuple[bool, bool]) -> _Solved:  # fmt: skip
    """Gauss-Newton on (γ, c) at fixed φ (linear LS at ρ̂ of the current iterate); a number
    not ``free`` stays at its ``start`` value."""
    theta = torch.tensor(start, dtype=torch.float64)
    base = design.measured - design.rigid
    fixed = torch.tensor([not f for f in free])
    for _ in range(max(1, steps)):
        a, b = _per_unit(design, material, float(theta[0]), float(theta[1]), phi)
        cols = torch.stack([design.load + a.unsqueeze(-1) * design.tangential,
                            b.unsqueeze(-1) * design.tangential], dim=-1)  # fmt: skip
        target = base - (cols * (theta * fixed)).sum(-1)
        t, c = _project(design, weights, target, cols)
        new = theta.clone()
        idx = [k for k in range(2) if free[k]]
        if idx:
            sol = torch.linalg.lstsq(c[:, idx], t.unsqueeze(-1), driver="gelsd").solution
            new[idx] = sol.squeeze(-1)
        done = bool(((new - theta).abs() <= 1e-9 * theta.abs().clamp_min(1.0)).all())
        theta = new
        if done:
            break
    a, b = _per_unit(design, material, float(theta[0]), float(theta[1]), phi)
    cols = torch.stack([design.load + a.unsqueeze(-1) * design.tangential,
                        b.unsqueeze(-1) * design.tangential], dim=-1)  # fmt: skip
    t, c = _project(design, weights, base, cols)
    return _Solved(theta, t - c @ theta, c)


def _search_friction(design: MaterialDesign, material: MaterialConfig, weights: Tensor,
                     cfg: MaterialIdentificationConfig, start: tuple[float, float],
                     free: tuple[bool, bool]) -> float:  # fmt: skip
    """φ minimising the projected cost: grid, then parabolic steps on a shrinking bracket."""
    phi0 = material.internal_friction
    beta, delta = material.cutting_angle, material.external_friction
    upper = min(math.pi / 2 - 1e-3, math.pi - beta - delta - 1e-2)
    lo, hi = max(1e-2, phi0 - cfg.friction_search), min(upper, phi0 + cfg.friction_search)

    def cost(phi: float) -> float:
        return float(_solve(design, material, weights, phi, start, cfg.gauss_newton_steps,
                            free).residual.square().sum())  # fmt: skip

    grid = [lo + (hi - lo) * k / (cfg.friction_grid - 1) for k in range(cfg.friction_grid)]
    costs = [cost(p) for p in grid]
    k = min(range(len(grid)), key=costs.__getitem__)
    h = (hi - lo) / (cfg.friction_grid - 1)
    best, f_best = grid[k], costs[k]
    for _ in range(6):  # parabola through best ± h, bracket halves each time
        left, right = max(lo, best - h), min(hi, best + h)
        f_l, f_r = cost(left), cost(right)
        denominator = f_l - 2.0 * f_best + f_r
        if denominator > 0 and left < best < right:
            cand = best + 0.5 * h * (f_l - f_r) / denominator
            cand = min(max(cand, left), right)
            f_c = cost(cand)
            options = [(f_best, best), (f_l, left), (f_r, right), (f_c, cand)]
        else:
            options = [(f_best, best), (f_l, left), (f_r, right)]
        f_best, best = min(options)
        h /= 2.0
    return best


class MaterialIdentificationResult(NamedTuple):
    """What :func:`identify_material` found.

    Attributes:
        material: the believed material with every identified number replaced.
        believed: the material given.
        parameters: estimates of the five numbers of :data:`MATERIAL_PARAMETERS` (SI, angles
            in rad); δ and β are never identified (held, flagged).
        residual_rms: RMS of the projected force residual (N), over the samples used.
        relative_residual: ‖W r‖ / ‖W F‖ of the projected problem.
        condition_number: of the column-scaled Jacobian in the free numbers.
        correlation: correlation of the γ and c estimates (from the covariance).
        pile_samples, loaded_samples: samples in the pile / loaded out of the pile used.
        well_posed: γ, c and φ identified and the condition number below the limit.
        problems: why not, in words.
    """

    material: MaterialConfig
    believed: MaterialConfig
    parameters: tuple[ParameterEstimate, ...]
    residual_rms: float
    relative_residual: float
    condition_number: float
    correlation: float
    pile_samples: int
    loaded_samples: int
    well_posed: bool
    problems: tuple[str, ...]

    def parameter(self, name: str) -> ParameterEstimate:
        """The estimate called ``name``."""
        return find_estimate(self.parameters, name, "material parameter")

    def to_dict(self) -> dict[str, object]:
        """JSON-ready record (checkpoints, CLI); an undefined standard error is None."""

        def finite(x: float) -> float | None:
            return x if math.isfinite(x) else None

        return {
            "believed_material": self.believed.to_dict(),
            "identified_material": self.material.to_dict(),
            "parameters": {
                p.name: {**p._asdict(), "standard_error": finite(p.standard_error)}
                for p in self.parameters
            },
            "residual_rms": self.residual_rms,
            "relative_residual": self.relative_residual,
            "condition_number": finite(self.condition_number),
            "correlation": finite(self.correlation),
            "pile_samples": self.pile_samples,
            "loaded_samples": self.loaded_samples,
            "well_posed": self.well_posed,
            "problems": list(self.problems),
        }


class _Fit(NamedTuple):
    phi: float
    solved: _Solved
    errors: Tensor  # standard errors of the free numbers among (γ, c, φ)
    condition: float
    correlation: float


def _fit(design: MaterialDesign, material: MaterialConfig, weights: Tensor,
         cfg: MaterialIdentificationConfig, free: tuple[bool, bool, bool]) -> _Fit:  # fmt: skip
    start = (material.density, material.cohesion)
    lin = (free[0], free[1])
    phi = material.internal_friction
    if free[2]:
        phi = _search_friction(design, material, weights, cfg, start, lin)
    solved = _solve(design, material, weights, phi, start, cfg.gauss_newton_steps, lin)
    cols = [solved.columns[:, k] for k in range(2) if lin[k]]
    if free[2]:
        h = 1e-4
        start_at = (float(solved.theta[0]), float(solved.theta[1]))
        up = _solve(design, material, weights, phi + h, start_at, 1, (False, False)).residual
        down = _solve(design, material, weights, phi - h, start_at, 1, (False, False)).residual
        cols.append(-(up - down) / (2 * h))  # ∂(model)/∂φ = −∂r/∂φ
    if not cols:
        return _Fit(phi, solved, torch.zeros(0, dtype=torch.float64), 1.0, 0.0)
    jac = torch.stack(cols, -1)
    norms = jac.norm(dim=0).clamp_min(1e-300)
    sv = torch.linalg.svdvals(jac / norms)
    condition = float(sv[0] / sv[-1]) if float(sv[-1]) > 0 else math.inf
    dof = max(1, int((solved.residual != 0).sum()) - jac.shape[1])
    sigma2 = float(solved.residual.square().sum()) / dof
    cov = sigma2 * torch.linalg.pinv(jac.T @ jac)
    errors = cov.diagonal().clamp_min(0).sqrt()
    correlation = 0.0
    if lin[0] and lin[1]:
        correlation = float(cov[0, 1] / (errors[0] * errors[1]).clamp_min(1e-300))
    return _Fit(phi, solved, errors, condition, correlation)


def identify_material(
    batch: SequenceBatch,
    shovel: ShovelConfig,
    believed: MaterialConfig,
    config: MaterialIdentificationConfig | None = None,
) -> MaterialIdentificationResult:
    """Identify γ, c and φ from the motor forces in the pile (module docstring).

    Args:
        batch: cycles with measured motor forces (raw motion: fused here).
        shovel: the rigid body, normally the one identified by
            :func:`hpinn.physics.identify.identify_shovel` (a wrong rigid body biases γ).
        believed: the material the file believes (start values, and the value of every
            number not identified).
        config: :class:`MaterialIdentificationConfig`.

    Returns:
        :class:`MaterialIdentificationResult`; ``well_posed`` False (with ``problems``) when
        a number is not pinned down.

    Raises:
        IdentificationError: no motor forces, or too few samples in the pile.
    """
    cfg = config or MaterialIdentificationConfig()
    design = material_design(batch, shovel, motion_smoothing=cfg.motion_smoothing,
                             depth_tolerance=cfg.depth_tolerance)  # fmt: skip
    n_pile = int(design.inside.sum())
    if n_pile < cfg.min_samples:
        raise IdentificationError(
            f"material identification needs samples in the pile (depth > {cfg.depth_tolerance} "
            f"m): the data has {n_pile}, fewer than {cfg.min_samples}"
        )
    scale = design.measured.square().mean(0).sqrt().clamp_min(1e-12)
    weights = (1.0 / scale).expand_as(design.measured)
    free = (True, True, cfg.identify_friction)
    names = ("density", "cohesion", "internal_friction")
    fit = _fit(design, believed, weights, cfg, free)
    if cfg.relative_noise:  # σ ∝ |F|: weight by the fitted (not the noisy) force, refit
        fitted = design.measured - fit.solved.residual.view(-1, 2) / weights
        weights = 1.0 / fitted.abs().clamp_min(0.1 * scale)
        fit = _fit(design, believed, weights, cfg, free)
    limits = _limits(fit, cfg)
    errs = dict(zip([n for n, f in zip(names, free, strict=True) if f], fit.errors.tolist(),
                    strict=True))  # fmt: skip
    loose = {n for n in errs if not errs[n] < limits[n]}
    own = {n: (errs[n], limits[n]) for n in loose}  # loose by their own standard error
    if loose & {"cohesion", "internal_friction"}:  # c and φ trade off: one held at the
        loose |= {"cohesion", "internal_friction"}  # file's value would bias the other
    if loose:  # hold the loose numbers at the believed values, refit the others
        free = (free[0] and "density" not in loose, free[1] and "cohesion" not in loose,
                free[2] and "internal_friction" not in loose)  # fmt: skip
        fit = _fit(design, believed, weights, cfg, free)
    # final standard errors and flags at the final weights
    limits = _limits(fit, cfg)
    errs = dict(zip([n for n, f in zip(names, free, strict=True) if f], fit.errors.tolist(),
                    strict=True))  # fmt: skip
    values = {"density": float(fit.solved.theta[0]), "cohesion": float(fit.solved.theta[1]),
              "internal_friction": fit.phi}  # fmt: skip
    problems: list[str] = []
    est: list[ParameterEstimate] = []
    for name in MATERIAL_PARAMETERS:
        held = float(getattr(believed, name))
        if name in errs and errs[name] < limits[name]:
            est.append(ParameterEstimate(name, values[name], held, errs[name], True))
            continue
        if name in ("external_friction", "cutting_angle"):
            why = ("held at the believed value: it enters the same McKyes factors as φ and "
                   "is not searched")  # fmt: skip
        elif name == "internal_friction" and not cfg.identify_friction:
            why = "friction search switched off"
        elif name in own:
            why = (f"standard error {own[name][0]:.3g} above the limit {own[name][1]:.4g}; held "
                   "at the believed value")  # fmt: skip
        elif name in ("cohesion", "internal_friction") and cfg.identify_friction:
            why = (
                "held at the believed value with "
                + ("φ" if name == "cohesion" else "c")
                + ": c and φ trade off, one held at the file's value would bias the other"
            )
        else:
            why = ("its standard error was above the limit "
                   f"{limits[name]:.4g}; held at the believed value")  # fmt: skip
        problems.append(f"{name} not identified: {why}")
        se = own[name][0] if name in own else errs.get(name, math.inf)
        est.append(ParameterEstimate(name, held, held, se, False))
    if fit.condition > cfg.max_condition:
        problems.append(f"ill-conditioned: condition number {fit.condition:.3g} above "
                        f"{cfg.max_condition:g}")  # fmt: skip
    changes: dict[str, Any] = {p.name: p.value for p in est if p.identified}
    rms = float((fit.solved.residual.view(-1, 2) / weights).square().mean().sqrt())
    target, _ = _project(
        design, weights, design.measured - design.rigid, design.load.unsqueeze(-1)
    )  # fmt: skip  (the projected data)
    relative = float(fit.solved.residual.norm() / target.norm().clamp_min(1e-300))
    essential = {"density", "cohesion", "internal_friction"}
    return MaterialIdentificationResult(
        material=replace(believed, **changes),
        believed=believed,
        parameters=tuple(est),
        residual_rms=rms,
        relative_residual=relative,
        condition_number=fit.condition,
        correlation=fit.correlation,
        pile_samples=n_pile,
        loaded_samples=int((~design.inside).sum()),
        well_posed=all(p.identified for p in est if p.name in essential)
        and fit.condition <= cfg.max_condition,
        problems=tuple(problems),
    )


def _limits(fit: _Fit, cfg: MaterialIdentificationConfig) -> dict[str, float]:
    return {
        "density": cfg.max_relative_error * abs(float(fit.solved.theta[0])),
        "cohesion": cfg.max_cohesion_error * abs(float(fit.solved.theta[1])),
        "internal_friction": cfg.max_friction_error,
    }

"""Trajectory optimisation: gradient descent through the differentiable load model.

Family (the paper's Eq. 16): the tip path is a pair of sixth-order polynomials of normalised
time τ = t/T ∈ [0, 1] fitted by :func:`hpinn.simulate.trajectory.fit_sextic` — start at the
given toe B at rest with zero acceleration, end at C with velocity v_C and zero acceleration,
pass a via point M at τ = ½. Seven parameters, each mapped from an unconstrained θ_k by a
logistic function into its box (so every iterate lies in the family and the end region):

* C = (x, y) inside the end region ``[x_min, x_max] × [y_min, y_max]``;
* M = chord(½) + (δ, −s)·|C − B|, δ ∈ [−0.15, 0.15] the via point's shift along x, s ∈
  [0, 0.25] its sag below the chord B–C (how deep the cut bows into the pile);
* v_C = e·(|C − B| / T)·(cos α, sin α), e ∈ [0, 1], α ∈ [0, π/2] (leave the bank upward);
* T ∈ [min_duration, max_duration] (s): the time law is uniform sampling with N fixed samples,
  Δt = T / (N − 1), so the duration is a continuous parameter.

Objective: energy per tonne E / (m_t(T)/1000) (J/t), E = ∫ max(0, P_hoist + P_crowd) dt, with
the same chain as :func:`hpinn.planner.score_candidates` (tip -> joints by
``joints_from_tip``, depth on the surface, central-difference derivatives, the model, rope
motion, powers) but differentiable: the model is called outside ``inference_mode``. Descent on
log E − log m_t + w·Σ penalty², the penalties being the relative excess over every drive limit
of the shovel (|F_r|, |F_h|, |ℓ̇|, |ṙ|, |ℓ̈|, |r̈|), a slack rope, the handle leaving (0, L_b),
and a payload below the minimum; the weight w doubles every 15 iterations. Adam, several starts
at once (one batched forward pass per iteration): the starts are the best members of a pool of
random family members, scored exactly. At the end every start's best iterate is re-scored with
:func:`hpinn.planner.score_candidates` (float64 bookkeeping, the exact :score path) and the best
feasible one by energy per tonne is returned.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, replace
from typing import Any, NamedTuple

import torch
from torch import Tensor

from hpinn.inference import Predictor
from hpinn.physics.config import MaterialConfig, ShovelConfig
from hpinn.physics.differentiate import differentiate
from hpinn.physics.kinematics import joints_from_tip, tip_velocity
from hpinn.physics.loading import loaded_mass as swept_loaded_mass
from hpinn.physics.power import crowd_power, cycle_energy, hoist_power, rope_motion
from hpinn.planner.scoring import Candidate, CandidateScore, PredictFn, rank, score_candidates
from hpinn.planner.surface import Surface, dig_depth
from hpinn.simulate.trajectory import fit_sextic
from hpinn.types import SequenceBatch

__all__ = [
    "PARAMETERS",
    "OptimizeProblem",
    "OptimizeResult",
    "OptimizeSettings",
    "ProblemError",
    "TraceStep",
    "family_paths",
    "optimize_trajectory",
    "random_candidates",
]

#: The family's parameters, in θ order.
PARAMETERS = ("end_x", "end_y", "via_shift", "via_sag", "exit_speed", "exit_angle", "duration")
_VIA_TIME = 0.5
_VIA_SHIFT = (-0.15, 0.15)
_VIA_SAG = (0.0, 0.25)
_EXIT_SPEED = (0.0, 1.0)
_EXIT_ANGLE = (0.0, 0.5 * math.pi)
_DRIVE_LIMITS = (
    ("hoist_force", "hoist_force_max"),
    ("crowd_force", "crowd_force_max"),
    ("hoist_speed", "hoist_speed_max"),
    ("crowd_speed", "crowd_speed_max"),
    ("hoist_accel", "hoist_accel_max"),
    ("crowd_accel", "crowd_accel_max"),
)


class ProblemError(ValueError):
    """An unusable optimisation problem; ``field`` names the request field."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field


@dataclass(frozen=True)
class OptimizeProblem:
    """Start (tip at the toe, m), end region (m), constraints (kg, s) and samples N."""

    start: tuple[float, float]
    end_x: tuple[float, float]
    end_y: tuple[float, float]
    min_payload: float
    max_duration: float
    min_duration: float
    steps: int = 121

    def check(self, shovel: ShovelConfig) -> None:
        """Raise :class:`ProblemError` naming the field of an inconsistent problem."""
        values = (*self.start, *self.end_x, *self.end_y, self.min_payload, self.max_duration)
        if not all(math.isfinite(v) for v in values):
            raise ProblemError("constraints", "every number must be finite")
        if not self.end_x[0] <= self.end_x[1]:
            raise ProblemError("end.x_max", "x_max must be >= x_min")
        if not self.end_y[0] <= self.end_y[1]:
            raise ProblemError("end.y_max", "y_max must be >= y_min")
        if not 0 < self.min_duration <= self.max_duration:
            raise ProblemError(
                "constraints.min_duration", "need 0 < min_duration <= max_duration (s)"
            )
        if self.steps < 11:
            raise ProblemError("steps", "a trajectory needs at least 11 samples")
        if self.min_payload < 0:
            raise ProblemError("constraints.min_payload", "must be >= 0 kg")
        r = math.hypot(*self.start) - shovel.dipper_length
        if not 0 < r < shovel.handle_length:
            raise ProblemError(
                "start.x",
                f"the start tip ({self.start[0]:g}, {self.start[1]:g}) m is out of reach: it "
                f"needs r = {r:.4g} m, outside (0, {shovel.handle_length:g}) m",
            )


@dataclass(frozen=True)
class OptimizeSettings:
    """Optimiser settings: starts, iterations, wall-clock budget (s), seed, Adam step on θ,
    the size of the random pool the starts are chosen from, and the penalty weight."""

    starts: int = 6
    iterations: int = 60
    time_budget_s: float = 30.0
    seed: int = 0
    learning_rate: float = 0.2
    pool: int = 48
    penalty_weight: float = 20.0


class TraceStep(NamedTuple):
    """One iteration: the best start's energy per tonne (J/t) and its worst constraint
    (largest relative excess over a limit; ≤ 0 when every constraint holds)."""

    iteration: int
    objective: float
    worst_constraint: float


@dataclass(frozen=True)
class OptimizeResult:
    """The best trajectory as a scored candidate, its parameters (PARAMETERS order, SI) and the
    optimiser's trace."""

    best: CandidateScore
    parameters: dict[str, float]
    trace: list[TraceStep]
    iterations: int
    stopped_by: str  # "iterations", "time_budget" or "cancelled" (``on_step`` returned False)


def _box(problem: OptimizeProblem) -> tuple[Tensor, Tensor]:
    low = [
        problem.end_x[0],
        problem.end_y[0],
        _VIA_SHIFT[0],
        _VIA_SAG[0],
        _EXIT_SPEED[0],
        _EXIT_ANGLE[0],
        problem.min_duration,
    ]
    high = [
        problem.end_x[1],
        problem.end_y[1],
        _VIA_SHIFT[1],
        _VIA_SAG[1],
        _EXIT_SPEED[1],
        _EXIT_ANGLE[1],
        problem.max_duration,
    ]
    return torch.tensor(low, dtype=torch.float64), torch.tensor(high, dtype=torch.float64)


def _values(theta: Tensor, problem: OptimizeProblem) -> Tensor:
    """Parameter values (B, 7) in their boxes from unconstrained θ (B, 7)."""
    low, high = _box(problem)
    return low + (high - low) * torch.sigmoid(theta)


def family_paths(values: Tensor, problem: OptimizeProblem) -> tuple[Tensor, Tensor, Tensor]:
    """Tip paths of parameter values ``(B, 7)``: x, y (m) ``(B, N)`` and Δt (s) ``(B,)``."""
    n = values.shape[0]
    start = torch.tensor(problem.start, dtype=values.dtype).expand(n, 2)
    end = values[:, 0:2]
    chord = end - start
    length = torch.linalg.vector_norm(chord, dim=-1, keepdim=True)
    mid = start + _VIA_TIME * chord
    via = mid + length * torch.stack([values[:, 2], -values[:, 3]], dim=-1)
    duration = values[:, 6]
    angle = values[:, 5]
    # fit_sextic in τ (duration 1): the end-velocity condition p′(1) = T v_C = e |C − B| (cos, sin)
    exit_tau = values[:, 4:5] * length * torch.stack([torch.cos(angle), torch.sin(angle)], dim=-1)
    path = fit_sextic(
        start,
        end,
        exit_tau,
        via,
        torch.full((n,), _VIA_TIME, dtype=values.dtype),
        1.0,
    )
    tau = torch.linspace(0.0, 1.0, problem.steps, dtype=values.dtype).expand(n, -1)
    p = path.position(tau)
    return p[..., 0], p[..., 1], duration / (problem.steps - 1)


def _to_candidates(
    values: Tensor, problem: OptimizeProblem, shovel: ShovelConfig, prefix: str
) -> list[Candidate]:
    with torch.no_grad():
        x, y, dt = family_paths(values, problem)
        joints = joints_from_tip(x, y, shovel.dipper_length)
    return [
        Candidate(
            id=f"{prefix}{i}",
            dt=float(dt[i]),
            psi=joints.psi[i].numpy().copy(),
            r=joints.r[i].numpy().copy(),
        )
        for i in range(values.shape[0])
    ]


def random_candidates(
    problem: OptimizeProblem,
    n: int,
    shovel: ShovelConfig,
    *,
    seed: int = 0,
    prefix: str = "random-",
) -> list[Candidate]:
    """``n`` random members of the family (parameters uniform in their boxes), joint space.

    Joint space so that a member whose handle leaves (0, L_b) is scored as a ``reach``
    violation rather than refused.
    """
    gen = torch.Generator().manual_seed(seed)
    low, high = _box(problem)
    values = low + (high - low) * torch.rand(
        (n, len(PARAMETERS)), generator=gen, dtype=torch.float64
    )
    return _to_candidates(values, problem, shovel, prefix)


class _Evaluation(NamedTuple):
    loss: Tensor  # (B,)
    objective: Tensor  # (B,) J/t
    worst: Tensor  # (B,) largest relative excess


def _evaluate(
    predictor: Predictor,
    values: Tensor,
    problem: OptimizeProblem,
    surface: Surface,
    shovel: ShovelConfig,
    material: MaterialConfig,
    weight: float,
    lock: AbstractContextManager[Any] | None = None,
) -> _Evaluation:
    x, y, dt = family_paths(values, problem)
    joints = joints_from_tip(x, y, shovel.dipper_length)
    psi, r = joints.psi, joints.r
    depth = dig_depth(surface, x, y)
    psi_d, r_d = (differentiate(v, dt, dim=-1, order=1) for v in (psi, r))
    psi_dd, r_dd = (differentiate(v, dt, dim=-1, order=2) for v in (psi, r))
    dtype = next(predictor.model.parameters()).dtype
    n, steps = psi.shape
    batch = SequenceBatch(
        q=torch.stack([psi, r], -1).to(dtype),
        qd=torch.stack([psi_d, r_d], -1).to(dtype),
        qdd=torch.stack([psi_dd, r_dd], -1).to(dtype),
        depth=depth.to(dtype),
        dt=dt.to(dtype),
        mask=torch.ones((n, steps), dtype=torch.bool),
    )
    with lock if lock is not None else nullcontext():  # the forward pass only; not backward
        pred = predictor.model(batch, None)
    hoist, crowd = pred.hoist_force.double(), pred.crowd_force.double()
    if pred.loaded_mass is not None:
        mass = pred.loaded_mass.double()[:, -1]
    else:
        speed = tip_velocity(psi, r, psi_d, r_d, shovel.dipper_length).norm(dim=-1)
        mass = swept_loaded_mass(
            depth,
            speed,
            dt,
            width=shovel.dipper_width,
            density=material.density,
            capacity=shovel.dipper_capacity,
        ).mass[:, -1]
    rope = rope_motion(psi, r, psi_d, r_d, psi_dd, r_dd, shovel.sheave_x, shovel.sheave_y)
    power = hoist_power(hoist, rope.speed) + crowd_power(crowd, r_d)
    energy = cycle_energy(power, dt).energy
    tonnes = torch.clamp(mass, min=1.0) / 1000.0
    objective = energy / tonnes
    quantities = {
        "hoist_force": hoist,
        "crowd_force": crowd,
        "hoist_speed": rope.speed,
        "crowd_speed": r_d,
        "hoist_accel": rope.accel,
        "crowd_accel": r_dd,
    }
    excess: list[Tensor] = []
    for name, attribute in _DRIVE_LIMITS:
        limit = getattr(shovel, attribute)
        if limit is not None:
            excess.append(quantities[name].abs().amax(dim=-1) / limit - 1.0)
    force_scale = shovel.hoist_force_max or float(hoist.detach().abs().max()) or 1.0
    excess.append(-hoist.amin(dim=-1) / force_scale)  # slack rope: F_r ≥ 0
    excess.append(r.amax(dim=-1) / shovel.handle_length - 1.0)  # handle in its saddle
    excess.append(-r.amin(dim=-1) / shovel.handle_length)
    if problem.min_payload > 0:
        excess.append(1.0 - mass / problem.min_payload)
    stacked = torch.stack(excess, dim=-1)  # (B, K)
    # a small margin inside the limits, so that the exact float64 re-scoring stays feasible
    penalty = torch.clamp(stacked + 0.01, min=0.0).square().sum(-1)
    loss = torch.log(energy.clamp(min=1.0)) - torch.log(tonnes) + weight * penalty
    return _Evaluation(loss=loss, objective=objective.detach(), worst=stacked.detach().amax(-1))


def optimize_trajectory(
    predictor: Predictor,
    surface: Surface,
    problem: OptimizeProblem,
    settings: OptimizeSettings,
    *,
    shovel: ShovelConfig,
    material: MaterialConfig,
    predict: PredictFn | None = None,
    lock: AbstractContextManager[Any] | None = None,
    on_step: Callable[[TraceStep], bool] | None = None,
) -> OptimizeResult:
    """Minimise energy per tonne over the family (module docstring).

    Args:
        predictor: the loaded model (its ``model`` is called with gradients; its ``predict``
            scores the pool and the final iterates).
        surface: the pile surface.
        problem: start, end region, constraints, samples.
        settings: starts, iterations, time budget.
        shovel, material: the model's shovel and material.
        predict: the batched forward pass used to score (default ``predictor.predict``).
        lock: held around each differentiable forward pass of ``predictor.model`` (a service
            serialising the calls of a shared model passes its lock; it is released between
            iterations, so other requests interleave).
        on_step: called with each iteration's :class:`TraceStep` (progress reporting); return
            False to stop early (``stopped_by == "cancelled"``), e.g. a job runner's cancel.

    Returns:
        :class:`OptimizeResult`; ``best.feasible`` is False only when no start reached a
        feasible trajectory.
    """
    problem.check(shovel)
    t0 = time.perf_counter()
    # 1. the starts: the best members of a random pool, scored exactly
    pool = random_candidates(problem, settings.pool, shovel, seed=settings.seed, prefix="")
    theta_pool = _pool_theta(settings.pool, settings.seed)  # the θ of those members
    score_fn = predict if predict is not None else predictor.predict
    scored = score_candidates(score_fn, pool, surface, shovel=shovel, material=material)
    order = [int(i) for i in scored.ranking[: settings.starts]]
    theta = theta_pool[order].clone().requires_grad_(True)
    optimiser = torch.optim.Adam([theta], lr=settings.learning_rate)
    best_theta = theta.detach().clone()
    best_key = [(1, math.inf)] * len(order)  # (infeasible?, objective) per start
    trace: list[TraceStep] = []
    weight = settings.penalty_weight
    stopped_by = "iterations"
    iterations = 0
    last = 0.0
    final_reserve = 2.0 * (time.perf_counter() - t0) * max(1, len(order)) / settings.pool + 0.5
    for it in range(settings.iterations):
        t_it = time.perf_counter()
        if t_it - t0 + last + final_reserve > settings.time_budget_s:
            stopped_by = "time_budget"
            break
        if it and it % 15 == 0:
            weight *= 2.0
        optimiser.zero_grad()
        ev = _evaluate(
            predictor, _values(theta, problem), problem, surface, shovel, material, weight, lock
        )
        # gradients for θ only: nothing accumulates in the (shared, loaded) model's parameters
        (theta.grad,) = torch.autograd.grad(ev.loss.sum(), [theta])
        for s in range(len(order)):
            key = (int(ev.worst[s] > 0), float(ev.objective[s]))
            if key < best_key[s]:
                best_key[s] = key
                best_theta[s] = theta.detach()[s]
        k = min(range(len(order)), key=lambda s: best_key[s])
        trace.append(TraceStep(it, float(ev.objective[k]), float(ev.worst[k])))
        optimiser.step()
        iterations = it + 1
        last = time.perf_counter() - t_it
        if on_step is not None and on_step(trace[-1]) is False:
            stopped_by = "cancelled"
            break
    # 2. re-score every start's best iterate and the best pool members exactly
    finals = _to_candidates(_values(best_theta, problem), problem, shovel, "optimised-")
    rescored = score_candidates(score_fn, finals, surface, shovel=shovel, material=material)
    options = list(rescored.candidates) + [scored.candidates[i] for i in order]
    thetas = torch.cat([best_theta, theta_pool[order]])
    ranking = rank(options, "energy_per_tonne")
    index = next(i for i, c in enumerate(options) if c.id == ranking[0])
    best = options[index]
    if not best.id.startswith("optimised-"):
        best = _renamed(best, "optimised-pool")
    with torch.no_grad():
        vals = _values(thetas[index : index + 1], problem)[0].tolist()
    return OptimizeResult(
        best=best,
        parameters=dict(zip(PARAMETERS, vals, strict=True)),
        trace=trace,
        iterations=iterations,
        stopped_by=stopped_by,
    )


def _pool_theta(n: int, seed: int) -> Tensor:
    """θ of :func:`random_candidates`' members (the logit of their uniform draws)."""
    gen = torch.Generator().manual_seed(seed)
    u = torch.rand((n, len(PARAMETERS)), generator=gen, dtype=torch.float64)
    u = u.clamp(1e-6, 1 - 1e-6)
    return torch.log(u / (1 - u))


def _renamed(score: CandidateScore, new_id: str) -> CandidateScore:
    return replace(score, id=new_id)

"""Trajectory optimisation: gradient descent through the differentiable load model.

Family: :mod:`hpinn.planner.family` (the paper's Eq. 16: sixth-order polynomial tip paths from
the toe to an end region, seven parameters in boxes through logistic maps of θ).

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
from hpinn.planner.family import (
    PARAMETERS,
    OptimizeProblem,
    ProblemError,
    family_paths,
    parameter_values,
    pool_theta,
    random_candidates,
    to_candidates,
)
from hpinn.planner.scoring import CandidateScore, PredictFn, rank, score_candidates
from hpinn.planner.surface import Surface, dig_depth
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

_DRIVE_LIMITS = (
    ("hoist_force", "hoist_force_max"),
    ("crowd_force", "crowd_force_max"),
    ("hoist_speed", "hoist_speed_max"),
    ("crowd_speed", "crowd_speed_max"),
    ("hoist_accel", "hoist_accel_max"),
    ("crowd_accel", "crowd_accel_max"),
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
    theta_pool = pool_theta(settings.pool, settings.seed)  # the θ of those members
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
            predictor,
            parameter_values(theta, problem),
            problem,
            surface,
            shovel,
            material,
            weight,
            lock,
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
    finals = to_candidates(parameter_values(best_theta, problem), problem, shovel, "optimised-")
    rescored = score_candidates(score_fn, finals, surface, shovel=shovel, material=material)
    options = list(rescored.candidates) + [scored.candidates[i] for i in order]
    thetas = torch.cat([best_theta, theta_pool[order]])
    ranking = rank(options, "energy_per_tonne")
    index = next(i for i, c in enumerate(options) if c.id == ranking[0])
    best = options[index]
    if not best.id.startswith("optimised-"):
        best = _renamed(best, "optimised-pool")
    with torch.no_grad():
        vals = parameter_values(thetas[index : index + 1], problem)[0].tolist()
    return OptimizeResult(
        best=best,
        parameters=dict(zip(PARAMETERS, vals, strict=True)),
        trace=trace,
        iterations=iterations,
        stopped_by=stopped_by,
    )


def _renamed(score: CandidateScore, new_id: str) -> CandidateScore:
    return replace(score, id=new_id)

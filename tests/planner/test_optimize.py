"""Gradient-descent trajectory optimisation (hpinn.planner.optimize), on a small case."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hpinn.inference import Predictor
from hpinn.physics.config import MaterialConfig, ShovelConfig
from hpinn.planner import score_candidates
from hpinn.planner.family import family_paths, random_candidates
from hpinn.planner.family import parameter_values as _values
from hpinn.planner.optimize import (
    OptimizeProblem,
    OptimizeSettings,
    ProblemError,
    TraceStep,
    _evaluate,
    optimize_trajectory,
)
from tests.planner.conftest import bank

PROBLEM = OptimizeProblem(
    start=(5.5, -11.6),
    end_x=(11.5, 12.5),
    end_y=(-7.1, -6.0),
    min_payload=20000.0,
    max_duration=14.0,
    min_duration=8.0,
    steps=41,
)


def test_family_starts_at_the_toe_and_ends_in_the_region() -> None:
    values = _values(torch.randn(16, 7, dtype=torch.float64), PROBLEM)
    x, y, dt = family_paths(values, PROBLEM)
    assert torch.allclose(x[:, 0], torch.tensor(5.5, dtype=torch.float64))
    assert torch.allclose(y[:, 0], torch.tensor(-11.6, dtype=torch.float64))
    assert bool(((x[:, -1] >= 11.5) & (x[:, -1] <= 12.5)).all())
    assert bool(((y[:, -1] >= -7.1) & (y[:, -1] <= -6.0)).all())
    duration = dt * (PROBLEM.steps - 1)
    assert bool(((duration >= 8.0) & (duration <= 14.0)).all())


def test_the_objective_has_gradients_through_the_model(
    predictor: Predictor, shovel: ShovelConfig, material: MaterialConfig
) -> None:
    theta = torch.zeros(2, 7, dtype=torch.float64, requires_grad=True)
    ev = _evaluate(predictor, _values(theta, PROBLEM), PROBLEM, bank(), shovel, material, 1.0)
    (grad,) = torch.autograd.grad(ev.loss.sum(), [theta])
    assert bool(grad.abs().sum() > 0) and bool(torch.isfinite(grad).all())
    assert bool(torch.isfinite(ev.objective).all())


@pytest.mark.slow  # 10 s on an idle 2-core machine, 25 s at load 12
def test_optimised_trajectory_is_feasible_and_beats_random_candidates(
    predictor: Predictor, shovel: ShovelConfig, material: MaterialConfig
) -> None:
    surface = bank()
    result = optimize_trajectory(
        predictor,
        surface,
        PROBLEM,
        OptimizeSettings(starts=3, iterations=30, pool=16, time_budget_s=120.0, seed=0),
        shovel=shovel,
        material=material,
    )
    best = result.best
    assert all(p.grad is None for p in predictor.model.parameters())  # the model is untouched
    assert best.feasible and best.payload >= PROBLEM.min_payload
    assert best.energy_per_tonne is not None
    assert len(result.trace) == result.iterations == 30
    others = score_candidates(
        predictor.predict,
        random_candidates(PROBLEM, 24, shovel, seed=7),
        surface,
        shovel=shovel,
        material=material,
    )
    feasible = [
        c.energy_per_tonne
        for c in others.candidates
        if c.feasible and c.energy_per_tonne is not None and c.payload >= PROBLEM.min_payload
    ]
    assert feasible, "the random family should hold feasible members on this pile"
    assert best.energy_per_tonne < min(feasible)
    assert np.isfinite([t.objective for t in result.trace]).all()


def test_an_inconsistent_problem_names_the_field(shovel: ShovelConfig) -> None:
    bad = OptimizeProblem(
        start=(40.0, 0.0),
        end_x=(11.5, 12.5),
        end_y=(-7.1, -6.0),
        min_payload=0.0,
        max_duration=14.0,
        min_duration=8.0,
    )
    with pytest.raises(ProblemError) as err:
        bad.check(shovel)
    assert err.value.field == "start.x"


def test_on_step_reports_progress_and_can_stop_the_run(
    predictor: Predictor, shovel: ShovelConfig, material: MaterialConfig
) -> None:
    seen: list[int] = []

    def on_step(step: TraceStep) -> bool:
        seen.append(step.iteration)
        return step.iteration < 2

    result = optimize_trajectory(
        predictor,
        bank(),
        PROBLEM,
        OptimizeSettings(starts=1, iterations=50, pool=4, time_budget_s=120.0),
        shovel=shovel,
        material=material,
        on_step=on_step,
    )
    assert seen == [0, 1, 2]
    assert result.stopped_by == "cancelled" and result.iterations == 3


def test_one_forward_pass_of_the_model_per_iteration(
    predictor: Predictor, shovel: ShovelConfig, material: MaterialConfig
) -> None:
    """The loss, the trace and the best-iterate bookkeeping all come from the iteration's one
    differentiable pass; the exact scoring passes are the pool's and the final re-scoring."""
    calls: list[bool] = []
    hook = predictor.model.register_forward_hook(
        lambda *_: calls.append(torch.is_grad_enabled() and not torch.is_inference_mode_enabled())
    )
    try:
        result = optimize_trajectory(
            predictor,
            bank(),
            PROBLEM,
            OptimizeSettings(starts=2, iterations=4, pool=4, time_budget_s=120.0),
            shovel=shovel,
            material=material,
        )
    finally:
        hook.remove()
    assert result.iterations == 4
    assert sum(calls) == 4  # one differentiable pass per iteration
    assert len(calls) == 4 + 2  # plus the pool's scoring and the final re-scoring

"""``POST /v1/trajectories:optimize``: check, resolve, run and store one optimisation.

The pieces are apart so that an optimize job (``app.trajectories.jobs``) runs the same code:
:func:`resolve_optimize` (the model version a request names, the checked problem; nothing is
loaded), :func:`run_optimize` (the optimiser on the loaded model, no session),
:func:`store_optimize` (the call stored like a :score call) and :func:`optimize_out` (the
response body). :func:`optimize` is the synchronous call, within the request's time budget
(at most ``HPINN_TRAJECTORY_TIME_BUDGET_S``); :func:`runs_as_job` says when a request is
queued as a job instead.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from sqlalchemy.orm import Session

from app.core.errors import InvalidInput
from app.core.settings import Settings
from app.predictions.schemas import ModelRef
from app.predictions.service import model_selection
from app.registry.models import ModelVersion
from app.registry.runtime import ModelCache
from app.registry.service import resolve_version
from app.trajectories import service
from app.trajectories.models import TrajectoryCall
from app.trajectories.schemas import CandidateOut, OptimizeOut, OptimizeRequest, TraceEntry
from hpinn.planner import Surface
from hpinn.planner.optimize import (
    OptimizeProblem,
    OptimizeResult,
    OptimizeSettings,
    TraceStep,
    optimize_trajectory,
)

__all__ = [
    "OptimizeOutcome",
    "PreparedOptimize",
    "optimize",
    "optimize_out",
    "prepare_optimize",
    "resolve_optimize",
    "run_optimize",
    "runs_as_job",
    "store_optimize",
]


@dataclass(frozen=True)
class OptimizeOutcome:
    call: TrajectoryCall
    model: ModelRef
    candidate: CandidateOut
    trace: list[TraceEntry]
    iterations: int
    stopped_by: str


@dataclass(frozen=True)
class PreparedOptimize:
    """A checked optimisation: the model version, the pile, the problem and the settings."""

    version: ModelVersion
    surface: Surface
    problem: OptimizeProblem
    options: OptimizeSettings


def prepare_optimize(
    *,
    request: OptimizeRequest,
    version: ModelVersion,
) -> PreparedOptimize:
    """Check an optimise request against the model version's shovel (nothing is loaded).

    Raises:
        InvalidInput: a bad pile, region or constraint (the field named).
    """
    surface = service.build_surface(request.pile)
    shovel, _material = service.model_configs(version)
    c = request.constraints
    try:
        problem = OptimizeProblem(
            start=(request.start.x, request.start.y),
            end_x=(request.end.x_min, request.end.x_max),
            end_y=(request.end.y_min, request.end.y_max),
            min_payload=c.min_payload,
            max_duration=c.max_duration,
            min_duration=c.min_duration if c.min_duration is not None else 0.5 * c.max_duration,
            steps=request.steps,
        )
        problem.check(shovel)
    except ValueError as exc:
        field = getattr(exc, "field", "constraints")
        raise InvalidInput(field, str(exc)) from exc
    options = OptimizeSettings(
        starts=request.starts,
        iterations=request.iterations,
        time_budget_s=request.time_budget_s,
        seed=request.seed,
    )
    return PreparedOptimize(version=version, surface=surface, problem=problem, options=options)


def resolve_optimize(
    *,
    session: Session,
    settings: Settings,
    default_model_name: str | None,
    request: OptimizeRequest,
) -> PreparedOptimize:
    """The model version a request names (its alias followed now) and the checked problem."""
    selection = model_selection(
        request.model, default_name=default_model_name, alias=settings.default_alias
    )
    version = resolve_version(session=session, selection=selection)
    return prepare_optimize(request=request, version=version)


def run_optimize(
    *,
    prepared: PreparedOptimize,
    cache: ModelCache,
    data_dir: Path,
    on_step: Callable[[TraceStep], bool] | None = None,
) -> tuple[service.ServedModel, OptimizeResult]:
    """Run the optimiser on the loaded model (no session: a job runs it outside any
    transaction). ``on_step`` as for :func:`hpinn.planner.optimize.optimize_trajectory`."""
    model = service.load_model(prepared.version, cache=cache, data_dir=data_dir)
    # the model's lock is held per forward pass (scoring through LoadedModel.predict, the
    # gradient passes through ``lock``), so predictions interleave with a long optimisation
    result = optimize_trajectory(
        model.loaded.predictor,
        prepared.surface,
        prepared.problem,
        prepared.options,
        shovel=model.shovel,
        material=model.material,
        predict=lambda windows: model.loaded.predict(windows, None),
        lock=model.loaded.lock,
        on_step=on_step,
    )
    return model, result


def store_optimize(
    *,
    session: Session,
    model: service.ServedModel,
    result: OptimizeResult,
    request: OptimizeRequest,
    api_key_id: int | None,
    started: float,
) -> OptimizeOutcome:
    """Store an optimisation's call (added to ``session``, flushed) and build its outcome."""
    trace = [
        TraceEntry(
            iteration=t.iteration, objective=t.objective, worst_constraint=t.worst_constraint
        )
        for t in result.trace
    ]
    best = result.best
    call = service.store_call(
        session=session,
        endpoint="optimize",
        model=model,
        api_key_id=api_key_id,
        objective="energy_per_tonne",
        scores=[best],
        ranking=[best.id],
        store_series=request.store_series,
        trace=trace,
        started=started,
    )
    return OptimizeOutcome(
        call=call,
        model=model.ref,
        candidate=service.candidate_out(best, include_series=request.include_series),
        trace=trace,
        iterations=result.iterations,
        stopped_by=result.stopped_by,
    )


def optimize_out(outcome: OptimizeOutcome) -> OptimizeOut:
    """The response body of an optimisation (synchronous, or an optimize job's result)."""
    return OptimizeOut(
        id=outcome.call.id,
        created_at=outcome.call.created_at,
        model=outcome.model,
        candidate=outcome.candidate,
        feasible=outcome.candidate.feasible,
        trace=outcome.trace,
        iterations=outcome.iterations,
        stopped_by="time_budget" if outcome.stopped_by == "time_budget" else "iterations",
        latency_ms=outcome.call.latency_ms,
    )


def runs_as_job(request: OptimizeRequest, settings: Settings) -> bool:
    """Whether an optimise request is queued as a job: ``run_as_job`` when given, else when
    its time budget exceeds ``HPINN_TRAJECTORY_TIME_BUDGET_S``."""
    if request.run_as_job is not None:
        return request.run_as_job
    return request.time_budget_s > settings.trajectory_time_budget_s


def optimize(
    *,
    session: Session,
    cache: ModelCache,
    settings: Settings,
    default_model_name: str | None,
    request: OptimizeRequest,
    api_key_id: int | None,
    started: float | None = None,
) -> OptimizeOutcome:
    """Optimise one trajectory (energy per tonne) within the request's time budget; store it.

    Raises:
        InvalidInput: a bad pile, region, constraint, or (``run_as_job: false``) a time budget
            above ``HPINN_TRAJECTORY_TIME_BUDGET_S``.
    """
    t0 = time.perf_counter() if started is None else started
    if request.time_budget_s > settings.trajectory_time_budget_s:
        raise InvalidInput(
            "time_budget_s",
            f"a synchronous optimisation may run at most {settings.trajectory_time_budget_s:g} s "
            f"(HPINN_TRAJECTORY_TIME_BUDGET_S), asked {request.time_budget_s:g} s; lower "
            "time_budget_s, or leave run_as_job unset (or true) to queue it as a job",
        )
    prepared = resolve_optimize(
        session=session, settings=settings, default_model_name=default_model_name, request=request
    )
    model, result = run_optimize(prepared=prepared, cache=cache, data_dir=settings.data_dir)
    return store_optimize(
        session=session,
        model=model,
        result=result,
        request=request,
        api_key_id=api_key_id,
        started=t0,
    )

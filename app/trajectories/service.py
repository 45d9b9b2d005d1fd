"""Trajectory planner service functions (keyword-only, taking the session; the router commits).

``score``: resolve the model (as predictions do: an alias is followed on every request), build
the pile surface, validate the candidates, and score them all with ONE batched forward pass of
the loaded model through :func:`hpinn.planner.score_candidates` (the same ``Predictor.predict``
call as ``POST /v1/predictions:batch``, so the forces are those :batch returns for the same
windows). ``optimize``: :func:`hpinn.planner.optimize_trajectory` within the request's time
budget. Each call is stored compactly (``app.trajectories.models``).
"""

from __future__ import annotations

import math
import re
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.core.errors import FieldError, InvalidInput, NotFound
from app.core.pagination import keyset_page
from app.core.settings import Settings
from app.execution import Executor
from app.predictions.schemas import ModelRef, ModelSelector
from app.predictions.service import decode_arrays, encode_arrays, model_ref, model_selection
from app.registry.models import ModelVersion
from app.registry.runtime import LoadedModel, ModelCache
from app.registry.service import resolve_version
from app.trajectories.models import TrajectoryCall
from app.trajectories.schemas import (
    CandidateIn,
    CandidateOut,
    OptimizeOut,
    OptimizeRequest,
    PileIn,
    SeriesOut,
    TraceEntry,
    ViolationOut,
)
from hpinn.inference import InputError, WindowInput, WindowPrediction
from hpinn.physics.config import ConfigError, MaterialConfig, ShovelConfig
from hpinn.planner import (
    Candidate,
    CandidateError,
    CandidateScore,
    HeightmapSurface,
    ProfileSurface,
    Surface,
    SurfaceError,
    Violation,
    score_candidates,
)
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
    "ScoreOutcome",
    "candidate_out",
    "get_call",
    "list_calls",
    "model_ref",
    "optimize",
    "optimize_out",
    "prepare_optimize",
    "resolve_optimize",
    "run_optimize",
    "runs_as_job",
    "score",
    "store_optimize",
]

_SCALARS = (
    "feasible",
    "payload",
    "fill",
    "energy",
    "net_energy",
    "energy_per_tonne",
    "peak_hoist_force",
    "peak_crowd_force",
    "duration",
)
_SERIES = tuple(SeriesOut.model_fields)
_MODEL_INDEX = re.compile(r"at index \((\d+), (\d+)\)")


@dataclass(frozen=True)
class ScoreOutcome:
    call: TrajectoryCall
    model: ModelRef
    ranking: list[str]
    candidates: list[CandidateOut]


@dataclass(frozen=True)
class OptimizeOutcome:
    call: TrajectoryCall
    model: ModelRef
    candidate: CandidateOut
    trace: list[TraceEntry]
    iterations: int
    stopped_by: str


@dataclass(frozen=True)
class _Model:
    version: ModelVersion
    loaded: LoadedModel
    shovel: ShovelConfig
    material: MaterialConfig
    ref: ModelRef


def _resolve(
    *,
    session: Session,
    cache: ModelCache,
    settings: Settings,
    default_model_name: str | None,
    selector: ModelSelector | None,
) -> _Model:
    selection = model_selection(
        selector, default_name=default_model_name, alias=settings.default_alias
    )
    version = resolve_version(session=session, selection=selection)
    return _model_of(version, cache=cache, data_dir=settings.data_dir)


def _configs(version: ModelVersion) -> tuple[ShovelConfig, MaterialConfig]:
    """The shovel and material of a version's manifest (InvalidInput when unusable)."""
    name = version.model.name
    try:
        shovel = ShovelConfig.from_dict(version.manifest["shovel"], source="manifest.shovel")
        material = MaterialConfig.from_dict(
            version.manifest["material"], source="manifest.material"
        )
    except (ConfigError, KeyError) as exc:
        raise InvalidInput(
            "model",
            f"model {name}:{version.version} carries no usable shovel/material configuration "
            f"({exc}); the planner needs its geometry and drive limits",
        ) from exc
    return shovel, material


def _model_of(version: ModelVersion, *, cache: ModelCache, data_dir: Path) -> _Model:
    shovel, material = _configs(version)
    loaded = cache.for_version(version, data_dir)
    ref = ModelRef(
        name=version.model.name, version=version.version, sha256=version.sha256, kind=version.kind
    )
    return _Model(version=version, loaded=loaded, shovel=shovel, material=material, ref=ref)


def build_surface(pile: PileIn) -> Surface:
    """The pile surface of a request (a profile or a heightmap at a swing angle).

    Raises:
        InvalidInput: both or neither form, or a bad value (naming ``pile.x[3]`` etc.).
    """
    profile = pile.x is not None or pile.y is not None
    grid = pile.heightmap is not None
    try:
        if profile and grid:
            raise SurfaceError(
                "pile", "give a profile (x, y) or a heightmap (with swing), not both"
            )
        if profile:
            if pile.x is None or pile.y is None:
                missing = "pile.y" if pile.y is None else "pile.x"
                raise SurfaceError(missing, "a profile needs both x and y")
            if pile.swing is not None:
                raise SurfaceError("pile.swing", "swing belongs to a heightmap, not a profile")
            return ProfileSurface.from_points(pile.x, pile.y)
        if pile.heightmap is None:
            raise SurfaceError("pile", "give a profile {x, y} or {heightmap, swing}")
        if pile.swing is None:
            raise SurfaceError("pile.swing", "a heightmap needs the swing angle (rad)")
        h = pile.heightmap
        return HeightmapSurface.from_grid(
            x0=h.x0, z0=h.z0, dx=h.dx, dz=h.dz, heights=h.heights, swing=pile.swing
        )
    except SurfaceError as exc:
        raise InvalidInput(exc.field, str(exc)) from exc


def _candidates(items: Sequence[CandidateIn], settings: Settings) -> list[Candidate]:
    if len(items) > settings.max_trajectory_candidates:
        raise InvalidInput(
            "candidates",
            f"a call scores at most {settings.max_trajectory_candidates} candidates "
            f"(HPINN_MAX_TRAJECTORY_CANDIDATES), got {len(items)}",
        )
    seen: dict[str, int] = {}
    for i, c in enumerate(items):
        if c.id in seen:
            raise InvalidInput(
                f"candidates[{i}].id",
                f"candidate {i}: id {c.id!r} is already used by candidates[{seen[c.id]}]; ids "
                "must be unique (the ranking lists ids)",
            )
        seen[c.id] = i
    return [
        Candidate(id=c.id, dt=c.dt, psi=c.psi, r=c.r, tip_x=c.tip_x, tip_y=c.tip_y) for c in items
    ]


def _candidate_error(exc: CandidateError) -> InvalidInput:
    step = f"[{exc.step}]" if exc.step is not None else ""
    field = f"candidates[{exc.index}].{exc.field}{step}"
    return InvalidInput(field, str(exc))


def _predict_fn(
    model: _Model, ids: Sequence[str], executor: Executor | None = None, started: float = 0.0
) -> Any:
    """``model.loaded.predict`` with the library's and the model's refusals as 422s; through
    the version's execution queue when ``executor`` is given (as the predictions: chunked,
    micro-batched, admission control, the deadline counted from ``started``)."""

    def predict(windows: Sequence[WindowInput]) -> list[WindowPrediction]:
        try:
            if executor is None:
                out = model.loaded.predict(windows, None)
            else:
                out = executor.run(model.loaded, windows, None, started=started)
        except InputError as exc:
            index = f"[{exc.index}]" if exc.index is not None else ""
            raise InvalidInput(
                f"candidates[{exc.window}].{exc.field}{index}",
                f"candidate {exc.window} (id {ids[exc.window]!r}): {exc}",
            ) from exc
        except ValueError as exc:
            match = _MODEL_INDEX.search(str(exc))
            if match is None:
                raise
            window, step = int(match.group(1)), int(match.group(2))
            fields = [
                FieldError(f"candidates[{window}].{n}[{step}]", str(exc)) for n in ("psi", "r")
            ]
            raise InvalidInput(fields[0].field, str(exc), errors=fields) from exc
        for i, pred in enumerate(out):
            for name in ("hoist_force", "crowd_force", "loaded_mass"):
                value = getattr(pred, name)
                if value is not None and not np.isfinite(value).all():
                    raise InvalidInput(
                        f"candidates[{i}]",
                        f"candidate {i} (id {ids[i]!r}): the model's {name} is not finite: the "
                        "trajectory lies far outside the range the model was trained on",
                    )
        return out

    return predict


def _finite(value: float | None) -> float | None:
    return value if value is not None and math.isfinite(value) else None


def candidate_out(score: CandidateScore, *, include_series: bool) -> CandidateOut:
    """The response record of a scored candidate."""
    series = None
    if include_series:
        values: dict[str, Any] = {}
        for name in _SERIES:
            arr = score.series.get(name)
            values[name] = None if arr is None else np.asarray(arr).tolist()
        series = SeriesOut(**values)
    return CandidateOut(
        id=score.id,
        feasible=score.feasible,
        violations=[
            ViolationOut(kind=v.kind, first_step=v.first_step, value=v.value, limit=v.limit)
            for v in score.violations
        ],
        payload=score.payload,
        fill=score.fill,
        energy=score.energy,
        net_energy=score.net_energy,
        energy_per_tonne=_finite(score.energy_per_tonne),
        peak_hoist_force=score.peak_hoist_force,
        peak_crowd_force=score.peak_crowd_force,
        duration=score.duration,
        series=series,
    )


def _store(
    *,
    session: Session,
    endpoint: str,
    model: _Model,
    api_key_id: int | None,
    objective: str,
    scores: Sequence[CandidateScore],
    ranking: list[str],
    store_series: bool,
    trace: list[TraceEntry] | None,
    started: float,
) -> TrajectoryCall:
    arrays: dict[str, np.ndarray] = {}
    for name in _SCALARS:
        values = [getattr(s, name) for s in scores]
        arrays[name] = np.array(
            [math.nan if v is None else float(v) for v in values], dtype=np.float64
        )
    series_blob = None
    if store_series:
        blob: dict[str, np.ndarray] = {}
        for i, s in enumerate(scores):
            for name in _SERIES:
                arr = s.series.get(name)
                if arr is not None:
                    blob[f"{i}.{name}"] = np.asarray(arr, dtype=np.float64)
        series_blob = encode_arrays(blob)
    feasible = [s for s in scores if s.feasible]
    call = TrajectoryCall(
        id=str(uuid.uuid4()),
        endpoint=endpoint,
        model_version_id=model.version.id,
        model_name=model.ref.name,
        model_version=model.ref.version,
        model_sha256=model.ref.sha256,
        model_kind=model.ref.kind,
        api_key_id=api_key_id,
        objective=objective,
        n_candidates=len(scores),
        n_feasible=len(feasible),
        best_id=ranking[0] if ranking and feasible else None,
        latency_ms=(time.perf_counter() - started) * 1e3,
        ranking=ranking,
        candidate_ids=[s.id for s in scores],
        violations=[
            [[v.kind, v.first_step, v.value, v.limit] for v in s.violations] for s in scores
        ],
        scalars=encode_arrays(arrays),
        trace=[t.model_dump() for t in trace] if trace is not None else None,
        series=series_blob,
    )
    session.add(call)
    session.flush()
    return call


def score(
    *,
    session: Session,
    cache: ModelCache,
    settings: Settings,
    default_model_name: str | None,
    selector: ModelSelector | None,
    pile: PileIn,
    candidates: Sequence[CandidateIn],
    objective: str,
    include_series: bool,
    store_series: bool,
    api_key_id: int | None,
    started: float | None = None,
    executor: Executor | None = None,
) -> ScoreOutcome:
    """Score and rank ``candidates`` on ``pile`` with one forward pass; store the call.

    With ``executor`` the forward pass goes through the version's execution queue, as the
    predictions do (the queue splits it into chunks of ``HPINN_BATCH_MAX_WINDOWS``).

    Raises:
        InvalidInput: a bad pile, candidate (``candidates[3].tip_x[17]``), too many candidates.
        NotFound: unknown model, version or alias.
        Overloaded: the version's execution queue is full (429 with Retry-After).
        DeadlineExceeded: not predicted within ``HPINN_PREDICTION_DEADLINE_S`` (503).
    """
    t0 = time.perf_counter() if started is None else started
    items = _candidates(candidates, settings)
    surface = build_surface(pile)
    model = _resolve(
        session=session,
        cache=cache,
        settings=settings,
        default_model_name=default_model_name,
        selector=selector,
    )
    ids = [c.id for c in items]
    try:
        result = score_candidates(
            _predict_fn(model, ids, executor, t0),
            items,
            surface,
            shovel=model.shovel,
            material=model.material,
            objective=objective,
        )
    except CandidateError as exc:
        raise _candidate_error(exc) from exc
    call = _store(
        session=session,
        endpoint="score",
        model=model,
        api_key_id=api_key_id,
        objective=objective,
        scores=result.candidates,
        ranking=result.ranking,
        store_series=store_series,
        trace=None,
        started=t0,
    )
    out = [candidate_out(s, include_series=include_series) for s in result.candidates]
    return ScoreOutcome(call=call, model=model.ref, ranking=result.ranking, candidates=out)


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
    surface = build_surface(request.pile)
    shovel, _material = _configs(version)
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
) -> tuple[_Model, OptimizeResult]:
    """Run the optimiser on the loaded model (no session: a job runs it outside any
    transaction). ``on_step`` as for :func:`hpinn.planner.optimize.optimize_trajectory`."""
    model = _model_of(prepared.version, cache=cache, data_dir=data_dir)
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
    model: _Model,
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
    call = _store(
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
        candidate=candidate_out(best, include_series=request.include_series),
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


def list_calls(
    *,
    session: Session,
    limit: int = 50,
    cursor: str | None = None,
    endpoint: str | None = None,
    model_name: str | None = None,
) -> tuple[list[TrajectoryCall], str | None]:
    """A page of stored calls, newest first (keyset pagination on ``(created_at, id)``)."""
    stmt = select(TrajectoryCall)
    if endpoint is not None:
        stmt = stmt.where(TrajectoryCall.endpoint == endpoint)
    if model_name is not None:
        stmt = stmt.where(TrajectoryCall.model_name == model_name)
    return keyset_page(
        session=session,
        stmt=stmt,
        created_at=TrajectoryCall.created_at,
        id_=TrajectoryCall.id,
        limit=limit,
        cursor=cursor,
    )


def get_call(*, session: Session, call_id: str) -> tuple[TrajectoryCall, list[CandidateOut]]:
    """A stored call and its candidates rebuilt from the compact columns.

    Raises:
        NotFound: no call ``call_id``.
    """
    call = session.get(TrajectoryCall, call_id)
    if call is None:
        raise NotFound(f"no trajectory call with id {call_id!r}")
    scalars = decode_arrays(call.scalars)
    series = decode_arrays(call.series) if call.series is not None else None
    out: list[CandidateOut] = []
    for i, cid in enumerate(call.candidate_ids):
        values = {name: float(scalars[name][i]) for name in _SCALARS}
        violations = tuple(
            Violation(kind=str(v[0]), first_step=int(v[1]), value=float(v[2]), limit=float(v[3]))
            for v in call.violations[i]
        )
        per_step: dict[str, Any] = {}
        if series is not None:
            per_step = {name: series.get(f"{i}.{name}") for name in _SERIES}
        e_t = values["energy_per_tonne"]
        record = CandidateScore(
            id=cid,
            feasible=bool(values["feasible"]),
            violations=violations,
            payload=values["payload"],
            fill=values["fill"],
            energy=values["energy"],
            net_energy=values["net_energy"],
            energy_per_tonne=None if math.isnan(e_t) else e_t,
            peak_hoist_force=values["peak_hoist_force"],
            peak_crowd_force=values["peak_crowd_force"],
            duration=values["duration"],
            series=per_step,
        )
        out.append(candidate_out(record, include_series=series is not None))
    return call, out

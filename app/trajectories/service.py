"""Trajectory planner service functions (keyword-only, taking the session; the router commits).

``score``: resolve the model (as predictions do: an alias is followed on every request), build
the pile surface, validate the candidates, and score them all with ONE batched forward pass of
the loaded model through :func:`hpinn.planner.score_candidates` (the same ``Predictor.predict``
call as ``POST /v1/predictions:batch``, so the forces are those :batch returns for the same
windows); with the application's executor the pass goes through the version's execution
queue (``app.execution``: chunks, admission control, deadline) as the predictions' do. Each
call is stored compactly (``app.trajectories.models``) by :func:`store_call`; the optimiser's
steps are ``app.trajectories.optimize``, the stored calls' listing ``app.trajectories.calls``.
"""

from __future__ import annotations

import math
import re
import time
import uuid
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy.orm import Session

from app.core.errors import FieldError, InvalidInput
from app.core.settings import Settings
from app.execution import Executor
from app.predictions.schemas import ModelRef, ModelSelector
from app.predictions.service import encode_arrays, model_ref, model_selection
from app.registry.models import ModelVersion
from app.registry.runtime import LoadedModel, ModelCache
from app.registry.service import resolve_version
from app.trajectories.models import TrajectoryCall
from app.trajectories.schemas import (
    CandidateIn,
    CandidateOut,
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
    score_candidates,
)

__all__ = [
    "SCALARS",
    "SERIES",
    "ScoreOutcome",
    "ServedModel",
    "build_surface",
    "candidate_out",
    "load_model",
    "model_configs",
    "model_ref",
    "score",
    "store_call",
]

SCALARS = (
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
SERIES = tuple(SeriesOut.model_fields)
_MODEL_INDEX = re.compile(r"at index \((\d+), (\d+)\)")


@dataclass(frozen=True)
class ScoreOutcome:
    call: TrajectoryCall
    model: ModelRef
    ranking: list[str]
    candidates: list[CandidateOut]


@dataclass(frozen=True)
class ServedModel:
    """A resolved, loaded model version with its shovel and material."""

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
) -> ServedModel:
    selection = model_selection(
        selector, default_name=default_model_name, alias=settings.default_alias
    )
    version = resolve_version(session=session, selection=selection)
    return load_model(version, cache=cache, data_dir=settings.data_dir)


def model_configs(version: ModelVersion) -> tuple[ShovelConfig, MaterialConfig]:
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


def load_model(version: ModelVersion, *, cache: ModelCache, data_dir: Path) -> ServedModel:
    shovel, material = model_configs(version)
    loaded = cache.for_version(version, data_dir)
    ref = ModelRef(
        name=version.model.name, version=version.version, sha256=version.sha256, kind=version.kind
    )
    return ServedModel(version=version, loaded=loaded, shovel=shovel, material=material, ref=ref)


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
    model: ServedModel, ids: Sequence[str], executor: Executor | None = None, started: float = 0.0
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
        for name in SERIES:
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


def store_call(
    *,
    session: Session,
    endpoint: str,
    model: ServedModel,
    api_key_id: int | None,
    objective: str,
    scores: Sequence[CandidateScore],
    ranking: list[str],
    store_series: bool,
    trace: list[TraceEntry] | None,
    started: float,
) -> TrajectoryCall:
    arrays: dict[str, np.ndarray] = {}
    for name in SCALARS:
        values = [getattr(s, name) for s in scores]
        arrays[name] = np.array(
            [math.nan if v is None else float(v) for v in values], dtype=np.float64
        )
    series_blob = None
    if store_series:
        blob: dict[str, np.ndarray] = {}
        for i, s in enumerate(scores):
            for name in SERIES:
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
    call = store_call(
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

"""Prediction service functions (keyword-only, taking the session; the router commits).

Flow of a request: resolve the model selection in the registry (an alias is followed on every
request: hot reload), validate and complete the windows (uniform ``t`` -> ``dt``; missing
derivatives by ``hpinn.physics.differentiate``, the library's central differences, batched over
windows of one length and dt), apply the
material overrides, run ONE ``Predictor.predict`` call for all windows, compute residuals
(``hpinn.evaluate.metrics.channel_metrics``) and drive-limit flags, and add the run and its
window rows to the session. The caller commits before it returns the response, so a stored run
always goes with a response and a failed request stores nothing.

Storage of a window: one safetensors blob (float64 arrays, see ``app.predictions.models``).
"""

from __future__ import annotations

import json
import struct
import time
import uuid
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime
from typing import Any, Protocol, TypeVar

import numpy as np
import numpy.typing as npt
import torch
from safetensors.numpy import load as st_load
from sqlalchemy import ColumnElement, Select, exists, func, insert, select
from sqlalchemy.orm import Session, aliased

from app.core.errors import FieldError, InvalidInput, NotFound
from app.core.pagination import keyset_page
from app.core.settings import Settings
from app.execution import Executor, check_request_size
from app.predictions.models import PredictionRun, PredictionWindow
from app.predictions.schemas import (
    ChannelResidual,
    DriveLimitCheck,
    DriveLimits,
    LatencyStats,
    MaterialOverrides,
    ModelRef,
    ModelSelector,
    PredictionSummary,
    Residuals,
    ResidualStats,
    VersionSummary,
    WindowIn,
    WindowResult,
)
from app.predictions.validation import PreparedWindow, bounds_for, prepare_window
from app.registry.models import ModelVersion
from app.registry.runtime import ModelCache
from app.registry.service import ModelSelection, resolve_version
from hpinn.evaluate.metrics import channel_metrics
from hpinn.guards import consistency_check
from hpinn.inference import InputError, WindowInput, WindowPrediction, complete_derivatives
from hpinn.names import OUTPUT_NAMES
from hpinn.physics.bounds import WindowBounds
from hpinn.physics.config import ConfigError, MaterialConfig, ShovelConfig
from hpinn.physics.dynamics import SingularConfigurationError
from hpinn.physics.kinematics import handle_direction, handle_normal, rope_direction

__all__ = [
    "PredictionOutcome",
    "RunFilter",
    "decode_arrays",
    "encode_arrays",
    "get_run",
    "list_runs",
    "model_ref",
    "model_selection",
    "optional_float",
    "predict",
    "run_totals",
    "run_windows",
    "summarize",
    "window_result",
]

FloatArray = npt.NDArray[np.float64]
_ARRAY_FIELDS = ("psi", "r", "depth", "psi_dot", "r_dot", "psi_ddot", "r_ddot")
_OUTPUTS = OUTPUT_NAMES
_MEASURED_PREFIX = "measured_"
_S = TypeVar("_S", bound="Select[*tuple[Any, ...]]")


@dataclass(frozen=True)
class PredictionOutcome:
    """A stored (flushed, not yet committed) run and the per-window results to return."""

    run: PredictionRun
    model: ModelRef
    results: list[WindowResult]


_Prepared = PreparedWindow


def _prepare(
    window: WindowIn, *, prefix: str, settings: Settings, bounds: WindowBounds | None
) -> _Prepared:
    """Validate one window (:func:`app.predictions.validation.prepare_window`)."""
    return prepare_window(window, prefix=prefix, settings=settings, bounds=bounds)


def _complete_derivatives(prepared: Sequence[_Prepared]) -> None:
    """Fill the derivatives a request left out, in place (the library's batched
    :func:`hpinn.inference.complete_derivatives`)."""
    filled = complete_derivatives([p.arrays for p in prepared], [p.dt for p in prepared])
    for p, arrays in zip(prepared, filled, strict=True):
        p.arrays.update(arrays)


def _model_error(exc: Exception, *, batch: bool) -> InvalidInput | None:
    """A model's refusal of a configuration (the hoist rope parallel to the handle, where the
    hoist force is undefined: :class:`SingularConfigurationError` with the (window, step)
    index) as a 422 naming ψ and r at the sample, or None for any other error."""
    if not isinstance(exc, SingularConfigurationError) or len(exc.index) < 2:
        return None
    window, step = exc.index[0], exc.index[-1]
    where = f"windows[{window}]." if batch else ""
    fields = [FieldError(f"{where}{name}[{step}]", str(exc)) for name in ("psi", "r")]
    return InvalidInput(fields[0].field, str(exc), errors=fields)


_NUMERICAL = (ValueError, RuntimeError, ArithmeticError)
"""What a model's forward pass raises on inputs it cannot handle (torch.linalg errors are
RuntimeErrors)."""


def _numerical_failure(
    loaded: Any, inputs: Sequence[WindowInput], mat: Any, exc: Exception, *, batch: bool
) -> InvalidInput:
    """A forward pass failed: find the first window that fails alone and name it (422)."""
    culprit = 0
    if len(inputs) > 1:
        for i, w in enumerate(inputs):
            try:
                loaded.predict([w], mat)
            except _NUMERICAL:
                culprit = i
                break
    where = f"windows[{culprit}]" if batch else "body"
    return InvalidInput(
        where,
        f"the model cannot compute this window ({type(exc).__name__}: {exc}); the inputs lie "
        "far outside the motions the model handles (check units: psi in rad, r and depth in m, "
        "dt in s, and that the derivatives belong to the positions)",
    )


def _check_outputs(pred: WindowPrediction, *, index: int, batch: bool) -> None:
    """Refuse a result with non-finite values (inputs far outside the model's range): a
    response full of nulls must not be served, nor stored."""
    for name in _OUTPUTS:
        value = getattr(pred, name)
        if value is None:
            continue
        bad = np.flatnonzero(~np.isfinite(value))
        if bad.size:
            where = f"windows[{index}]" if batch else "body"
            raise InvalidInput(
                where,
                f"the model's {name} is not finite at sample {int(bad[0])} of the window: the "
                "inputs lie far outside the range the model was trained on (check units: "
                "psi in rad, r and depth in m, dt in s)",
            )


def _material(version: ModelVersion, overrides: MaterialOverrides | None) -> MaterialConfig | None:
    if overrides is None:
        return None
    given = overrides.model_dump(exclude_none=True)
    if not given:
        return None
    merged = {**version.manifest["material"], **given}
    try:
        return MaterialConfig.from_dict(merged, source="material")
    except ConfigError as exc:
        key = exc.key or next(iter(given))
        raise InvalidInput(f"material.{key}", exc.detail) from exc


def model_selection(
    selector: ModelSelector | None, *, default_name: str | None, alias: str
) -> ModelSelection:
    """The version a request's ``model`` selector names: ``default_name`` when it names no
    model, ``alias`` (the configured default alias) when it names neither version nor alias.

    Raises:
        InvalidInput: (``model.name``) no model named and no default configured.
    """
    name = selector.name if selector is not None and selector.name else default_name
    if name is None:
        raise InvalidInput(
            "model.name", "no default model is configured: name the model (model.name)"
        )
    version = selector.version if selector is not None else None
    chosen_alias = selector.alias if selector is not None else None
    if version is None and chosen_alias is None:
        chosen_alias = alias
    return ModelSelection(name=name, version=version, alias=chosen_alias)


def _residuals(
    pred: WindowPrediction, measured: dict[str, FloatArray], *, prefix: str = ""
) -> Residuals | None:
    """Residual statistics of the measured channels; a non-finite statistic (measurements
    beyond float range) is a 422 naming the channel: nothing non-finite is stored."""
    if not measured:
        return None
    channels: dict[str, ChannelResidual] = {}
    for name, truth in measured.items():
        m = channel_metrics(
            torch.from_numpy(getattr(pred, name))[None], torch.from_numpy(truth)[None]
        )
        stats = (m.rmse, m.mae, m.r2 if m.r2 is not None else 0.0)
        if not all(np.isfinite(v) for v in stats):
            raise InvalidInput(
                f"{prefix}{name}",
                f"the residual of the measured {name} is not finite: the measurements lie "
                "beyond what can be compared (N, finite and within the shovel's force range)",
            )
        channels[name] = ChannelResidual(rmse=m.rmse, mae=m.mae, r2=m.r2)
    return Residuals(**channels)


def _window_warnings(version: ModelVersion, p: _Prepared, pred: WindowPrediction) -> list[str]:
    """Physics-consistency messages of one window with measured forces (`hpinn.guards`)."""
    if not p.measured:
        return []
    nan = np.full(len(pred.hoist_force), np.nan)
    measured = [p.measured.get("hoist_force", nan), p.measured.get("crowd_force", nan)]
    validation = (version.manifest.get("metrics") or {}).get("validation")
    predicted = np.stack([pred.hoist_force, pred.crowd_force], axis=-1)
    return consistency_check(predicted, np.stack(measured, axis=-1), p.arrays["depth"], validation)


def _check(values: FloatArray, limit: float | None) -> DriveLimitCheck | None:
    if limit is None:
        return None
    magnitude = np.abs(values)
    over = np.flatnonzero(magnitude > limit)
    return DriveLimitCheck(
        limit=float(limit),
        peak=float(magnitude.max()),
        exceeded=bool(over.size),
        first_index=int(over[0]) if over.size else None,
    )


def _hoist_speeds(prepared: Sequence[_Prepared], shovel: ShovelConfig) -> list[FloatArray]:
    """Rope pay-out rate d|S − P_b|/dt = −e·(ṙ u + r ψ̇ n) (m/s), P_b = r u (conventions §2), of
    every window, computed in one call on the concatenated samples."""

    def flat(name: str) -> torch.Tensor:
        return torch.from_numpy(np.concatenate([p.arrays[name] for p in prepared]))

    psi, r = flat("psi"), flat("r")
    e = rope_direction(psi, r, shovel.sheave_x, shovel.sheave_y)
    velocity = flat("r_dot")[:, None] * handle_direction(psi) + (r * flat("psi_dot"))[
        :, None
    ] * handle_normal(psi)
    speed = (-(e * velocity).sum(-1)).numpy()
    bounds = np.cumsum([p.arrays["psi"].shape[0] for p in prepared])[:-1]
    return np.split(speed, bounds)


def _drive_limits(
    pred: WindowPrediction,
    arrays: dict[str, FloatArray],
    shovel: ShovelConfig | None,
    hoist_speed: FloatArray | None,
) -> DriveLimits | None:
    if shovel is None:
        return None
    candidates: dict[str, DriveLimitCheck | None] = {
        "hoist_force": _check(pred.hoist_force, shovel.hoist_force_max),
        "crowd_force": _check(pred.crowd_force, shovel.crowd_force_max),
        "crowd_speed": _check(arrays["r_dot"], shovel.crowd_speed_max),
        "crowd_accel": _check(arrays["r_ddot"], shovel.crowd_accel_max),
    }
    if shovel.hoist_speed_max is not None and hoist_speed is not None:
        candidates["hoist_speed"] = _check(hoist_speed, shovel.hoist_speed_max)
    checks = {k: v for k, v in candidates.items() if v is not None}
    if not checks:
        return None
    return DriveLimits(exceeded=any(c.exceeded for c in checks.values()), checks=checks)


def _shovel(version: ModelVersion) -> ShovelConfig | None:
    try:
        return ShovelConfig.from_dict(version.manifest["shovel"], source="manifest.shovel")
    except (ConfigError, KeyError):
        return None


def _encode(prepared: _Prepared, pred: WindowPrediction) -> bytes:
    tensors: dict[str, FloatArray] = {
        k: np.ascontiguousarray(v) for k, v in prepared.arrays.items()
    }
    for name, arr in prepared.measured.items():
        tensors[_MEASURED_PREFIX + name] = np.ascontiguousarray(arr)
    for name in _OUTPUTS:
        value = getattr(pred, name)
        if value is not None:
            tensors["out_" + name] = np.ascontiguousarray(value, dtype=np.float64)
    return encode_arrays(tensors)


def encode_arrays(arrays: dict[str, FloatArray]) -> bytes:
    """1-D float64 arrays as a safetensors blob, byte for byte what ``safetensors.numpy.save``
    writes for them (tensors ordered by name, header padded with spaces to 8 bytes), without
    its per-tensor dtype introspection (~0.1 ms per window, a tenth of a 1024-window batch).
    Read back with :func:`decode_arrays`."""
    header: dict[str, dict[str, Any]] = {}
    chunks: list[bytes] = []
    offset = 0
    for name in sorted(arrays):
        data = np.ascontiguousarray(arrays[name], dtype="<f8")
        if data.ndim != 1:
            raise ValueError(f"encode_arrays: {name} must be 1-D, got shape {data.shape}")
        header[name] = {
            "dtype": "F64",
            "shape": [int(data.shape[0])],
            "data_offsets": [offset, offset + data.nbytes],
        }
        chunks.append(data.tobytes())
        offset += data.nbytes
    encoded = json.dumps(header, separators=(",", ":")).encode()
    encoded += b" " * (-len(encoded) % 8)
    return struct.pack("<Q", len(encoded)) + encoded + b"".join(chunks)


def decode_arrays(blob: bytes) -> dict[str, FloatArray]:
    """The arrays of a stored window (safetensors; no code can run)."""
    return dict(st_load(blob))


def predict(
    *,
    session: Session,
    cache: ModelCache,
    settings: Settings,
    default_model_name: str | None,
    windows: Sequence[WindowIn],
    selector: ModelSelector | None,
    material: MaterialOverrides | None,
    endpoint: str,
    api_key_id: int | None,
    started: float | None = None,
    executor: Executor | None = None,
) -> PredictionOutcome:
    """Predict ``windows`` in one forward pass and add the run to ``session`` (flushed).

    Raises:
        InvalidInput: a window or override is invalid (the field is named, with the window
            index for a batch: ``windows[3].depth[17]``).
        NotFound: unknown model, version or alias (``model.name``/``model.version``/
            ``model.alias``).
        Overloaded: the version's execution queue is full (429; with ``executor``).
        DeadlineExceeded: not predicted within the deadline (503; with ``executor``).
    """
    t0 = time.perf_counter() if started is None else started
    batch = endpoint == "batch"
    if batch and len(windows) > settings.max_batch_windows:
        raise InvalidInput(
            "windows",
            f"a batch holds at most {settings.max_batch_windows} windows "
            f"(HPINN_MAX_BATCH_WINDOWS), got {len(windows)}",
        )
    selection = model_selection(
        selector, default_name=default_model_name, alias=settings.default_alias
    )
    version = resolve_version(session=session, selection=selection)
    mat = _material(version, material)
    shovel = _shovel(version)
    bounds = bounds_for(shovel, settings) if shovel is not None else None
    prepared = [
        _prepare(w, prefix=f"windows[{i}]." if batch else "", settings=settings, bounds=bounds)
        for i, w in enumerate(windows)
    ]
    _complete_derivatives(prepared)
    inputs = [
        WindowInput(
            psi=p.arrays["psi"],
            r=p.arrays["r"],
            depth=p.arrays["depth"],
            dt=p.dt,
            psi_dot=p.arrays["psi_dot"],
            r_dot=p.arrays["r_dot"],
            psi_ddot=p.arrays["psi_ddot"],
            r_ddot=p.arrays["r_ddot"],
        )
        for p in prepared
    ]
    loaded = cache.for_version(version, settings.data_dir)
    t_model = time.perf_counter()
    try:
        if executor is None:
            predictions = loaded.predict(inputs, mat)
        else:  # the version's execution queue: micro-batched, chunked, admission, deadline
            check_request_size(
                sum(p.arrays["psi"].shape[0] for p in prepared),
                limit=settings.max_request_samples,
                field_name="windows" if batch else "psi",
            )
            predictions = executor.run(loaded, inputs, mat, started=t0)
    except InputError as exc:
        where = f"windows[{exc.window}]." if batch else ""
        index = f"[{exc.index}]" if exc.index is not None else ""
        raise InvalidInput(f"{where}{exc.field}{index}", str(exc)) from exc
    except _NUMERICAL as exc:
        refusal = _model_error(exc, batch=batch)
        if refusal is None:
            refusal = _numerical_failure(loaded, inputs, mat, exc, batch=batch)
        raise refusal from exc
    model_ms = (time.perf_counter() - t_model) * 1e3
    for i, pred in enumerate(predictions):
        _check_outputs(pred, index=i, batch=batch)

    speeds: Sequence[FloatArray | None] = [None] * len(prepared)
    if shovel is not None and shovel.hoist_speed_max is not None:
        speeds = _hoist_speeds(prepared, shovel)
    run_id = str(uuid.uuid4())
    results: list[WindowResult] = []
    rows: list[dict[str, Any]] = []
    for i, (p, pred, speed) in enumerate(zip(prepared, predictions, speeds, strict=True)):
        result = window_result(
            index=i,
            window=p.window,
            dt=p.dt,
            outputs=pred,
            residuals=_residuals(pred, p.measured, prefix=f"windows[{i}]." if batch else ""),
            limits=_drive_limits(pred, p.arrays, shovel, speed),
            warnings=_window_warnings(version, p, pred),
        )
        results.append(result)
        hoist = result.residuals.hoist_force if result.residuals else None
        crowd = result.residuals.crowd_force if result.residuals else None
        rows.append(
            dict(
                run_id=run_id,
                position=i,
                shovel_id=p.window.shovel_id,
                cycle_id=p.window.cycle_id,
                start_index=p.window.start_index,
                n_steps=result.steps,
                dt=p.dt,
                arrays=_encode(p, pred),
                hoist_rmse=hoist.rmse if hoist else None,
                hoist_mae=hoist.mae if hoist else None,
                hoist_r2=hoist.r2 if hoist else None,
                crowd_rmse=crowd.rmse if crowd else None,
                crowd_mae=crowd.mae if crowd else None,
                crowd_r2=crowd.r2 if crowd else None,
                limits=result.drive_limits.model_dump() if result.drive_limits else None,
                limit_exceeded=result.drive_limits.exceeded if result.drive_limits else None,
            )
        )
    flags = [r.drive_limits.exceeded for r in results if r.drive_limits is not None]
    run = PredictionRun(
        id=run_id,
        endpoint=endpoint,
        model_version_id=version.id,
        model_name=version.model.name,
        model_version=version.version,
        model_sha256=version.sha256,
        model_kind=version.kind,
        api_key_id=api_key_id,
        latency_ms=(time.perf_counter() - t0) * 1e3,
        model_ms=model_ms,
        n_windows=len(results),
        n_steps=sum(r.steps for r in results),
        material=material.model_dump(exclude_none=True) if material is not None else None,
        limit_exceeded=any(flags) if flags else None,
    )
    session.add(run)
    session.flush()
    # one executemany (not one ORM object and INSERT per window): a 1024-window batch stays fast
    session.execute(insert(PredictionWindow), rows)
    ref = ModelRef(
        name=version.model.name, version=version.version, sha256=version.sha256, kind=version.kind
    )
    return PredictionOutcome(run=run, model=ref, results=results)


def window_result(
    *,
    index: int,
    window: WindowIn | None,
    dt: float,
    outputs: WindowPrediction | dict[str, FloatArray],
    residuals: Residuals | None,
    limits: DriveLimits | None,
    warnings: Sequence[str] = (),
    shovel_id: str | None = None,
    cycle_id: str | None = None,
    start_index: int | None = None,
) -> WindowResult:
    """Assemble the response record of one window."""

    def out(name: str) -> list[float] | None:
        value = outputs.get("out_" + name) if isinstance(outputs, dict) else getattr(outputs, name)
        return None if value is None else np.asarray(value).tolist()

    hoist, crowd = out("hoist_force"), out("crowd_force")
    assert hoist is not None and crowd is not None
    return WindowResult(
        index=index,
        steps=len(hoist),
        dt=dt,
        shovel_id=window.shovel_id if window is not None else shovel_id,
        cycle_id=window.cycle_id if window is not None else cycle_id,
        start_index=window.start_index if window is not None else start_index,
        hoist_force=hoist,
        crowd_force=crowd,
        tangential_resistance=out("tangential_resistance"),
        normal_resistance=out("normal_resistance"),
        kinetic_energy=out("kinetic_energy"),
        potential_energy=out("potential_energy"),
        loaded_mass=out("loaded_mass"),
        residuals=residuals,
        drive_limits=limits,
        warnings=list(warnings),
    )


def _stored_result(row: PredictionWindow, *, include_arrays: bool) -> dict[str, Any]:
    arrays = decode_arrays(row.arrays)
    hoist = crowd = None
    if row.hoist_rmse is not None and row.hoist_mae is not None:
        hoist = ChannelResidual(rmse=row.hoist_rmse, mae=row.hoist_mae, r2=row.hoist_r2)
    if row.crowd_rmse is not None and row.crowd_mae is not None:
        crowd = ChannelResidual(rmse=row.crowd_rmse, mae=row.crowd_mae, r2=row.crowd_r2)
    residuals = Residuals(hoist_force=hoist, crowd_force=crowd) if hoist or crowd else None
    result = window_result(
        index=row.position,
        window=None,
        dt=row.dt,
        outputs=arrays,
        residuals=residuals,
        limits=DriveLimits.model_validate(row.limits) if row.limits else None,
        shovel_id=row.shovel_id,
        cycle_id=row.cycle_id,
        start_index=row.start_index,
    )
    inputs = None
    if include_arrays:
        inputs = {k: v.tolist() for k, v in arrays.items() if not k.startswith("out_")}
    return {**result.model_dump(), "inputs": inputs}


class _Served(Protocol):
    """A stored call with the identity of the model version that served it."""

    @property
    def model_name(self) -> str: ...

    @property
    def model_version(self) -> str: ...

    @property
    def model_sha256(self) -> str: ...

    @property
    def model_kind(self) -> str: ...


def model_ref(run: _Served) -> ModelRef:
    """The version that served ``run`` (a prediction run or a stored planner call)."""
    return ModelRef(
        name=run.model_name, version=run.model_version, sha256=run.model_sha256, kind=run.model_kind
    )


def run_windows(
    *, session: Session, run_id: str, window_offset: int, window_limit: int
) -> tuple[PredictionRun, Sequence[PredictionWindow]]:
    """A stored run and its window rows ``window_offset`` .. ``+window_limit`` (by position).

    Raises:
        NotFound: no run ``run_id``.
    """
    run = session.get(PredictionRun, run_id)
    if run is None:
        raise NotFound(f"no prediction with id {run_id!r}")
    rows = session.scalars(
        select(PredictionWindow)
        .where(PredictionWindow.run_id == run_id)
        .order_by(PredictionWindow.position)
        .offset(window_offset)
        .limit(window_limit)
    ).all()
    return run, rows


def get_run(
    *,
    session: Session,
    run_id: str,
    window_offset: int = 0,
    window_limit: int = 100,
    include_arrays: bool = True,
) -> tuple[PredictionRun, list[dict[str, Any]]]:
    """A stored run and a page of its windows (``window_offset``, ``window_limit``).

    Raises:
        NotFound: no run ``run_id``.
    """
    run, rows = run_windows(
        session=session, run_id=run_id, window_offset=window_offset, window_limit=window_limit
    )
    return run, [_stored_result(r, include_arrays=include_arrays) for r in rows]


@dataclass(frozen=True)
class RunFilter:
    """Filters of the listing and the summary (all optional, combined with AND)."""

    created_after: datetime | None = None
    created_before: datetime | None = None
    model_name: str | None = None
    model_version: str | None = None
    shovel_id: str | None = None
    cycle_id: str | None = None


def _filtered(stmt: _S, f: RunFilter) -> _S:
    if f.created_after is not None:
        stmt = stmt.where(PredictionRun.created_at >= f.created_after)
    if f.created_before is not None:
        stmt = stmt.where(PredictionRun.created_at < f.created_before)
    if f.model_name is not None:
        stmt = stmt.where(PredictionRun.model_name == f.model_name)
    if f.model_version is not None:
        stmt = stmt.where(PredictionRun.model_version == f.model_version)
    tagged = aliased(PredictionWindow)
    for column, value in ((tagged.shovel_id, f.shovel_id), (tagged.cycle_id, f.cycle_id)):
        if value is not None:
            stmt = stmt.where(
                exists()
                .where(tagged.run_id == PredictionRun.id, column == value)
                .correlate(PredictionRun)
            )
    return stmt


def list_runs(
    *, session: Session, filters: RunFilter, limit: int = 50, cursor: str | None = None
) -> tuple[list[PredictionRun], str | None]:
    """A page of runs, newest first (keyset pagination on ``(created_at, id)``)."""
    stmt = _filtered(select(PredictionRun), filters)
    return keyset_page(
        session=session,
        stmt=stmt,
        created_at=PredictionRun.created_at,
        id_=PredictionRun.id,
        limit=limit,
        cursor=cursor,
    )


_QUANTILES = (0.5, 0.9, 0.99)
_Key = tuple[str, str]
_OVERALL: _Key = ("", "")


def _interpolate(ranked: dict[int, float], n: int, q: float) -> float:
    """The ``q`` quantile of ``n`` sorted values of which ``ranked`` holds those at the two
    ranks around ``(n - 1) q``: linear interpolation, as ``numpy.percentile`` and PostgreSQL's
    ``percentile_cont``."""
    h = (n - 1) * q
    lo = int(h)
    low = ranked[lo]
    if lo + 1 >= n:
        return low
    return low + (h - lo) * (ranked[lo + 1] - low)


def _latency_quantiles(
    *, session: Session, filters: RunFilter, counts: dict[_Key, int], grouped: bool
) -> dict[_Key, tuple[float, ...]]:
    """Latency p50/p90/p99 of the filtered runs, by model version (``grouped``; ``counts``
    holds each version's number of runs) or overall (key ``("", "")``, ``counts`` holds the
    total under that key), computed in the database.

    PostgreSQL: ``percentile_cont(q) WITHIN GROUP (ORDER BY latency_ms)``. SQLite (no
    percentile aggregate): for each quantile the two values at ranks ``floor((n - 1) q)`` and the
    next, read with ``ORDER BY latency_ms LIMIT 2 OFFSET floor((n - 1) q)`` (walking the index
    ``ix_prediction_runs_version_latency``/``ix_prediction_runs_latency``, no sort), and
    interpolated linearly. No query returns more than two runs.
    """
    groups = [PredictionRun.model_name, PredictionRun.model_version] if grouped else []
    if session.get_bind().dialect.name == "postgresql":
        stmt = _filtered(
            select(
                *groups,
                *(
                    func.percentile_cont(q).within_group(PredictionRun.latency_ms)
                    for q in _QUANTILES
                ),
            ),
            filters,
        )
        if grouped:
            stmt = stmt.group_by(*groups)
        out: dict[_Key, tuple[float, ...]] = {}
        for row in session.execute(stmt).all():
            key = (row[0], row[1]) if grouped else _OVERALL
            if row[-1] is not None:
                out[key] = tuple(float(v) for v in row[-len(_QUANTILES) :])
        return out
    result: dict[_Key, tuple[float, ...]] = {}
    for key, n in counts.items():
        if n <= 0:
            continue
        stmt = _filtered(select(PredictionRun.latency_ms), filters)  # type: ignore[arg-type]
        if grouped:
            stmt = stmt.where(
                PredictionRun.model_name == key[0], PredictionRun.model_version == key[1]
            )
        stmt = stmt.order_by(PredictionRun.latency_ms)
        ranked: dict[int, float] = {}
        for q in _QUANTILES:
            lo = int((n - 1) * q)
            if lo in ranked and (lo + 1 in ranked or lo + 1 >= n):
                continue
            values = session.scalars(stmt.offset(lo).limit(2)).all()
            for i, value in enumerate(values):
                ranked[lo + i] = float(value)
        result[key] = tuple(_interpolate(ranked, n, q) for q in _QUANTILES)
    return result


def _latency(quantiles: tuple[float, ...] | None, mean: Any) -> LatencyStats:
    if quantiles is None or mean is None:
        return LatencyStats(p50=None, p90=None, p99=None, mean=None)
    p50, p90, p99 = quantiles
    return LatencyStats(p50=p50, p90=p90, p99=p99, mean=float(mean))


def optional_float(value: Any) -> float | None:
    """A SQL aggregate as a float, ``None`` kept (e.g. ``AVG`` over no rows)."""
    return None if value is None else float(value)


def run_totals() -> tuple[ColumnElement[Any], ColumnElement[Any], ColumnElement[Any]]:
    """The per-group run aggregates of ``prediction_runs``: runs, windows, mean latency (ms)."""
    return func.count(), func.sum(PredictionRun.n_windows), func.avg(PredictionRun.latency_ms)


def summarize(*, session: Session, filters: RunFilter) -> PredictionSummary:
    """Counts, latency percentiles and residual statistics, overall and by model version.

    Every figure is aggregated in the database (``GROUP BY`` model version; latency
    percentiles by :func:`_latency_quantiles`): the work in Python is per version, not per run.
    """
    counts_stmt = _filtered(
        select(PredictionRun.model_name, PredictionRun.model_version, *run_totals()),
        filters,
    ).group_by(PredictionRun.model_name, PredictionRun.model_version)
    counts = {(row[0], row[1]): row[2:] for row in session.execute(counts_stmt).all()}
    quantiles = _latency_quantiles(
        session=session,
        filters=filters,
        counts={key: int(c[0]) for key, c in counts.items()},
        grouped=True,
    )

    window_stats: dict[tuple[str, str], Any] = {}
    stats_stmt = _filtered(
        select(
            PredictionRun.model_name,
            PredictionRun.model_version,
            func.count(PredictionWindow.hoist_rmse),
            func.avg(PredictionWindow.hoist_rmse),
            func.avg(PredictionWindow.hoist_mae),
            func.avg(PredictionWindow.hoist_r2),
            func.count(PredictionWindow.crowd_rmse),
            func.avg(PredictionWindow.crowd_rmse),
            func.avg(PredictionWindow.crowd_mae),
            func.avg(PredictionWindow.crowd_r2),
            func.count().filter(PredictionWindow.limit_exceeded.is_(True)),
        ).join(PredictionWindow, PredictionWindow.run_id == PredictionRun.id),
        filters,
    ).group_by(PredictionRun.model_name, PredictionRun.model_version)
    for row in session.execute(stats_stmt).all():
        window_stats[(row[0], row[1])] = row[2:]

    versions: list[VersionSummary] = []
    for key in sorted(counts):
        n_runs, n_windows, mean_latency = counts[key]
        stats = window_stats.get(key)
        residuals: dict[str, ResidualStats] = {}
        exceeded = 0
        if stats is not None:
            h_n, h_rmse, h_mae, h_r2, c_n, c_rmse, c_mae, c_r2, exceeded = stats
            residuals["hoist_force"] = ResidualStats(
                windows=int(h_n),
                rmse_mean=optional_float(h_rmse),
                mae_mean=optional_float(h_mae),
                r2_mean=optional_float(h_r2),
            )
            residuals["crowd_force"] = ResidualStats(
                windows=int(c_n),
                rmse_mean=optional_float(c_rmse),
                mae_mean=optional_float(c_mae),
                r2_mean=optional_float(c_r2),
            )
        versions.append(
            VersionSummary(
                model_name=key[0],
                model_version=key[1],
                runs=int(n_runs),
                windows=int(n_windows or 0),
                limit_exceeded_windows=int(exceeded or 0),
                latency_ms=_latency(quantiles.get(key), mean_latency),
                residuals=residuals,
            )
        )
    total_runs = sum(int(c[0]) for c in counts.values())
    total_latency = sum(float(c[2]) * int(c[0]) for c in counts.values())
    overall = (
        _latency_quantiles(
            session=session, filters=filters, counts={_OVERALL: total_runs}, grouped=False
        ).get(_OVERALL)
        if total_runs
        else None
    )
    return PredictionSummary(
        runs=total_runs,
        windows=sum(int(c[1] or 0) for c in counts.values()),
        latency_ms=_latency(overall, total_latency / total_runs if total_runs else None),
        by_model_version=versions,
    )

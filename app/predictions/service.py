"""Prediction service functions (keyword-only, taking the session; the router commits).

One module (just over 400 lines): `predict` and the per-window steps it runs in order
(prepare, model call, numerical checks, residuals, guards, result); storage, limits, queries
and aggregates are their own modules.

Flow of a request: resolve the model selection in the registry (an alias is followed on every
request: hot reload), validate and complete the windows (uniform ``t`` -> ``dt``; missing
derivatives by ``hpinn.physics.differentiate``, the library's central differences, batched over
windows of one length and dt), apply the
material overrides, run ONE ``Predictor.predict`` call for all windows, compute residuals
(``hpinn.evaluate.metrics.channel_metrics``) and drive-limit flags, and add the run and its
window rows to the session (``app.predictions.storage``, with the run's share of the hourly
rollup). The caller commits before it returns the response, so a stored run always goes with a
response and a failed request stores nothing.

Elsewhere: window checks in ``validation``, drive limits in ``limits``, the blob encoding and
the write in ``storage``, reading runs and the summary in ``queries`` and ``aggregates``.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from sqlalchemy.orm import Session

from app.core.db import new_uuid, rollback, utcnow
from app.core.errors import FieldError, InvalidInput
from app.core.serving import ServedVersion, ServingCache, Stamp
from app.core.settings import Settings
from app.execution import Derive, Executed, Executor, check_request_size
from app.predictions.guards import configuration_warnings
from app.predictions.limits import (
    drive_limits_all,
    hoist_speeds,
    hoist_speeds_of_inputs,
    serving_shovel,
)
from app.predictions.models import PredictionRun
from app.predictions.render import record
from app.predictions.schemas import (
    ChannelResidual,
    DriveLimits,
    LatentInterval,
    MaterialOverrides,
    ModelRef,
    ModelSelector,
    Residuals,
    ShovelDescription,
    WindowIn,
    WindowResult,
)
from app.predictions.shovel_cases import shovel_histories
from app.predictions.storage import (
    RunRecord,
    decode_arrays,
    encode_arrays,
    encode_windows,
    model_ref,
    store_run,
    window_row,
)
from app.predictions.validation import (
    PreparedWindow,
    bounds_for,
    prepare_windows,
)
from app.registry.models import ModelVersion
from app.registry.runtime import ModelCache
from app.registry.service import ModelSelection, resolve_version
from hpinn.case_history import CaseHistory
from hpinn.evaluate.metrics import channel_metrics
from hpinn.guards import consistency_check
from hpinn.inference import InputError, WindowInput, WindowPrediction, complete_derivatives
from hpinn.names import OUTPUT_NAMES
from hpinn.physics.bounds import WindowBounds
from hpinn.physics.config import ConfigError, MaterialConfig, ShovelConfig
from hpinn.physics.dynamics import SingularConfigurationError

__all__ = [
    "MissingSession",
    "PredictionCall",
    "PredictionOutcome",
    "PreparedPrediction",
    "ServiceMeans",
    "decode_arrays",
    "encode_arrays",
    "finish_prediction",
    "finish_predictions",
    "model_ref",
    "model_refusal",
    "model_selection",
    "predict",
    "prepare_prediction",
    "prepare_predictions",
    "window_result",
]

FloatArray = npt.NDArray[np.float64]
_OUTPUTS = OUTPUT_NAMES
_DERIVATIVES = ("psi_dot", "r_dot", "psi_ddot", "r_ddot")
_Version = ModelVersion | ServedVersion
"""A registry row, or its snapshot served from the app's cache (``app.core.serving``)."""


class MissingSession(TypeError):  # noqa: N818
    """A service function was called without the session it needs (a programming error of
    the caller, not of the request): :func:`prepare_prediction` without a session and
    without a resolved version, :func:`finish_prediction` storing without a session."""


@dataclass(frozen=True)
class PredictionOutcome:
    """A stored (flushed, not yet committed) run and the per-window results to return."""

    run: PredictionRun | RunRecord
    """The run: the ORM row added to the session, or (``stored`` False) its values."""
    model: ModelRef
    results: list[WindowResult]
    warnings: list[str] = field(default_factory=list)
    """The run's configuration warnings (also at the head of each window's ``warnings``)."""
    replayed: bool = False
    """The run was stored by an earlier request with the same idempotency key (nothing new
    was predicted or stored; ``app.predictions.idempotency``)."""
    rows: list[dict[str, Any]] = field(default_factory=list)
    """The run's window rows, when :func:`predict` was asked to leave the storing to the
    caller (``defer_store``: the group commits of ``app.predictions.writer``)."""
    stored: bool = True
    """The run is in the session (flushed); False: the caller stores ``run`` and ``rows``."""


_Prepared = PreparedWindow


@dataclass(frozen=True)
class PredictionCall:
    """What one prediction request asks for: the arguments of :func:`predict` and
    :func:`prepare_prediction` that come from the request (built once by the route)."""

    windows: Sequence[WindowIn]
    endpoint: str
    """``single`` or ``batch`` (how the run is stored and how errors name a window)."""
    api_key_id: int | None
    selector: ModelSelector | None = None
    material: MaterialOverrides | None = None
    shovel: str | ShovelDescription | None = None
    intervals: bool = False
    started: float | None = None
    """``time.perf_counter()`` at the request's start (latency and deadline); None: now."""
    idempotency: tuple[str, str] | None = None
    """(scoped key, request sha256) stored with the run (``app.predictions.idempotency``)."""
    stamp: Stamp | None = None
    """The alias stamp read by the request's authentication (None: read it when needed)."""


@dataclass(frozen=True)
class ServiceMeans:
    """What the application lends a prediction: its model cache, settings and default model,
    and, in the service, its execution queue, request-path caches and group commits."""

    cache: ModelCache
    settings: Settings
    default_model_name: str | None
    executor: Executor | None = None
    """The execution queues (micro-batching, admission, deadline); None: a direct model
    call in the calling thread."""
    serving: ServingCache | None = None
    """Resolve the selection through the app's cache (``app.core.serving``)."""
    defer_store: bool = False
    """Leave the run to the caller (``PredictionOutcome.stored`` False:
    ``app.predictions.writer``) instead of adding it to the session."""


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
        if value is None or np.isfinite(value).all():  # the common case: one pass, no index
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


def _check_all_outputs(predictions: Sequence[WindowPrediction], *, batch: bool) -> None:
    """:func:`_check_outputs` of every window, in one ``isfinite`` pass per output over the
    concatenated windows (one numpy call instead of one per window and output); the windows
    are checked one by one only when that pass finds a non-finite value, to name the first."""
    if len(predictions) > 1 and _outputs_finite(predictions):
        return
    for i, pred in enumerate(predictions):
        _check_outputs(pred, index=i, batch=batch)


def _outputs_finite(predictions: Sequence[WindowPrediction]) -> bool:
    """Every output of every window is finite, by one ``isfinite`` pass per output over the
    concatenated windows (False also when an output is missing from some windows: they are
    then checked one by one)."""
    if not predictions:
        return True
    for name in _OUTPUTS:
        values = [getattr(p, name) for p in predictions]
        if any(v is None for v in values):
            return False
        if not np.isfinite(np.concatenate(values)).all():
            return False
    return True


def _material(version: _Version, overrides: MaterialOverrides | None) -> MaterialConfig | None:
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


def _serving_shovel(
    version: _Version, settings: Settings
) -> tuple[ShovelConfig | None, WindowBounds | None]:
    """The shovel of the version's manifest and the window bounds it sets (once per served
    snapshot: a version row never changes)."""
    extras = getattr(version, "extras", None)
    if extras is not None and "serving" in extras:
        cached: tuple[ShovelConfig | None, WindowBounds | None] = extras["serving"]
        return cached
    shovel = serving_shovel(version)
    found = shovel, (bounds_for(shovel, settings) if shovel is not None else None)
    if extras is not None:
        extras["serving"] = found
    return found


def _hoist_derive(version: _Version, shovel: ShovelConfig) -> Derive:
    """The hoist-speed ``derive`` of a version's shovel: one function object per served
    snapshot, so that the worker computes it once for all requests of a pass."""
    extras = getattr(version, "extras", None)
    if extras is not None and "hoist_derive" in extras:
        cached: Derive = extras["hoist_derive"]
        return cached
    derive: Derive = functools.partial(hoist_speeds_of_inputs, shovel=shovel)
    if extras is not None:
        extras["hoist_derive"] = derive
    return derive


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


def _measured_pair(p: _Prepared) -> tuple[FloatArray, FloatArray] | None:
    """A window's measured (hoist, crowd) forces, NaN for a channel not sent; None: neither."""
    if not p.measured:
        return None
    nan = np.full(len(p.arrays["psi"]), np.nan)
    return p.measured.get("hoist_force", nan), p.measured.get("crowd_force", nan)


def _window_warnings(version: _Version, p: _Prepared, pred: WindowPrediction) -> list[str]:
    """Physics-consistency messages of one window with measured forces (`hpinn.guards`)."""
    if not p.measured:
        return []
    nan = np.full(len(pred.hoist_force), np.nan)
    measured = [p.measured.get("hoist_force", nan), p.measured.get("crowd_force", nan)]
    validation = (version.manifest.get("metrics") or {}).get("validation")
    predicted = np.stack([pred.hoist_force, pred.crowd_force], axis=-1)
    return consistency_check(predicted, np.stack(measured, axis=-1), p.arrays["depth"], validation)


@dataclass
class PreparedPrediction:
    """A request made ready for its forward pass (:func:`prepare_prediction`): the resolved
    version, the checked windows, the model inputs, the loaded model."""

    t0: float
    batch: bool
    endpoint: str
    version: Any
    mat: Any
    material: MaterialOverrides | None
    run_warnings: list[str]
    shovel_config: ShovelConfig | None
    prepared: list[_Prepared]
    inputs: list[WindowInput]
    loaded: Any
    api_key_id: int | None
    intervals: bool
    idempotency: tuple[str, str] | None
    derive: Derive | None = None
    """The hoist speeds of the drive-limit checks, computed in the model's worker over the
    windows of the pass (None: the shovel has no hoist-speed limit, or no queue)."""


def prepare_prediction(
    call: PredictionCall,
    means: ServiceMeans,
    *,
    session: Session | None,
    version: _Version | None = None,
) -> PreparedPrediction:
    """The first half of :func:`predict`: resolve the version (``version``: already resolved
    by the caller, e.g. from the serving cache; then ``session`` may be None), check the
    windows, build the model inputs (with an executor, for the execution queue, which
    completes the derivatives a window lacks in the model's worker; else completed here) and
    load the model.

    Raises:
        MissingSession: neither ``session`` nor ``version`` given.
        InvalidInput, NotFound: as :func:`predict`.
    """
    settings, windows = means.settings, call.windows
    queued = means.executor is not None
    t0 = time.perf_counter() if call.started is None else call.started
    batch = call.endpoint == "batch"
    if batch and len(windows) > settings.max_batch_windows:
        raise InvalidInput(
            "windows",
            f"a batch holds at most {settings.max_batch_windows} windows "
            f"(HPINN_MAX_BATCH_WINDOWS), got {len(windows)}",
        )
    if version is None:
        if session is None:
            raise MissingSession(
                "prepare_prediction needs a session to resolve the model version, or the "
                "version already resolved (version=...)"
            )
        version = resolve_served(call, means, session)
    material, shovel = call.material, call.shovel
    mat = _material(version, material)
    run_warnings = (
        configuration_warnings(version.manifest, shovel, material)
        if shovel is not None or material is not None
        else []
    )
    shovel_config, bounds = _serving_shovel(version, settings)
    prepared = prepare_windows(windows, batch=batch, settings=settings, bounds=bounds)
    if not queued:
        _complete_derivatives(prepared)
    # with the execution queue, the derivatives a window lacks are completed in the model's
    # worker, batched over every window of the forward pass (app.execution), and come back
    inputs = [_window_input(p) for p in prepared]
    loaded = means.cache.for_version(version, settings.data_dir)
    if queued:
        check_request_size(
            sum(p.arrays["psi"].shape[0] for p in prepared),
            limit=settings.max_request_samples,
            field_name="windows" if batch else "psi",
        )
    return _plan(
        call,
        version,
        prepared,
        t0=t0,
        inputs=inputs,
        mat=mat,
        run_warnings=run_warnings,
        shovel_config=shovel_config,
        loaded=loaded,
        derive=_queued_derive(version, shovel_config) if queued else None,
    )


def _queued_derive(version: _Version, shovel_config: ShovelConfig | None) -> Derive | None:
    """The hoist-speed ``derive`` the model's worker computes for a plan of ``version``
    (None: the shovel has no hoist-speed limit)."""
    if shovel_config is not None and shovel_config.hoist_speed_max is not None:
        return _hoist_derive(version, shovel_config)
    return None


def _plan(
    call: PredictionCall,
    version: _Version,
    prepared: list[_Prepared],
    *,
    t0: float,
    inputs: list[WindowInput],
    mat: Any,
    run_warnings: list[str],
    shovel_config: ShovelConfig | None,
    loaded: Any,
    derive: Derive | None,
) -> PreparedPrediction:
    """The plan of ``call`` once its windows are checked (``prepared``) and its model
    loaded (``t0``: the request's start): what :func:`prepare_prediction` and
    :func:`prepare_predictions` both build."""
    return PreparedPrediction(
        derive=derive,
        t0=t0,
        batch=call.endpoint == "batch",
        endpoint=call.endpoint,
        version=version,
        mat=mat,
        material=call.material,
        run_warnings=run_warnings,
        shovel_config=shovel_config,
        prepared=prepared,
        inputs=inputs,
        loaded=loaded,
        api_key_id=call.api_key_id,
        intervals=call.intervals,
        idempotency=call.idempotency,
    )


def _window_input(p: _Prepared) -> WindowInput:
    """The model input of a checked window (the derivatives it carries; the others None)."""
    return WindowInput(
        psi=p.arrays["psi"],
        r=p.arrays["r"],
        depth=p.arrays["depth"],
        dt=p.dt,
        psi_dot=p.arrays.get("psi_dot"),
        r_dot=p.arrays.get("r_dot"),
        psi_ddot=p.arrays.get("psi_ddot"),
        r_ddot=p.arrays.get("r_ddot"),
    )


def prepare_predictions(
    calls: Sequence[PredictionCall], means: ServiceMeans, *, version: _Version
) -> list[PreparedPrediction | Exception]:
    """:func:`prepare_prediction` (``session=None``, ``version`` resolved) of each of
    ``calls`` — requests that arrived together — each with its own plan or its own error (the
    exception :func:`prepare_prediction` would raise for it, returned in its place). The
    single-window requests without material or shovel overrides are checked together: one
    :func:`~app.predictions.validation.prepare_windows` over all their windows (its sample
    checks one numpy pass over the concatenation: every check is per sample, so it passes
    exactly when each window does); when it refuses any window, each request is prepared
    alone, so each gets its own error. Needs the execution queue (``means.executor``: the
    derivatives are completed in the model's worker); without it each is prepared alone."""
    out: list[PreparedPrediction | Exception | None] = [None] * len(calls)
    plain = [
        k
        for k, c in enumerate(calls)
        if c.endpoint == "single"
        and len(c.windows) == 1
        and c.material is None
        and c.shovel is None
        and not c.intervals
    ]
    if len(plain) >= 2 and means.executor is not None:
        settings = means.settings
        shovel_config, bounds = _serving_shovel(version, settings)
        try:
            prepared = prepare_windows(
                [calls[k].windows[0] for k in plain], batch=True, settings=settings, bounds=bounds
            )
        except InvalidInput:  # a refusal: each request alone, its own answer
            prepared = []
        loaded = means.cache.for_version(version, settings.data_dir) if prepared else None
        derive = _queued_derive(version, shovel_config)
        for k, p in zip(plain, prepared, strict=False):
            call = calls[k]
            try:
                check_request_size(
                    p.arrays["psi"].shape[0], limit=settings.max_request_samples, field_name="psi"
                )
            except InvalidInput as exc:
                out[k] = exc
                continue
            out[k] = _plan(
                call,
                version,
                [p],
                t0=time.perf_counter() if call.started is None else call.started,
                inputs=[_window_input(p)],
                mat=None,
                run_warnings=[],
                shovel_config=shovel_config,
                loaded=loaded,
                derive=derive,
            )
    done: list[PreparedPrediction | Exception] = []
    for call, plan in zip(calls, out, strict=True):
        if plan is None:
            try:
                plan = prepare_prediction(call, means, session=None, version=version)
            except Exception as exc:  # this request's own error; the others are served
                plan = exc
        done.append(plan)
    return done


def call_selection(call: PredictionCall, means: ServiceMeans) -> ModelSelection:
    """The registry selection ``call`` names (:func:`model_selection` with the app's default
    model and alias)."""
    return model_selection(
        call.selector, default_name=means.default_model_name, alias=means.settings.default_alias
    )


def resolve_served(call: PredictionCall, means: ServiceMeans, session: Session) -> _Version:
    """The version ``call`` is served by: through the app's serving cache (under the call's
    alias stamp, read here when it has none), else from the registry."""
    selection = call_selection(call, means)
    serving = means.serving
    if serving is None:
        return resolve_version(session=session, selection=selection)
    stamp = call.stamp if call.stamp is not None else serving.check(session, None).stamp
    return serving.version(session, selection, stamp)


def model_refusal(plan: PreparedPrediction, exc: Exception) -> InvalidInput | None:
    """The 422 of a model call that refused ``plan``'s windows (an ``InputError``, a numerical
    failure: the window named), or None for another error (re-raised by the caller)."""
    batch = plan.batch
    if isinstance(exc, InputError):
        where = f"windows[{exc.window}]." if batch else ""
        index = f"[{exc.index}]" if exc.index is not None else ""
        return InvalidInput(f"{where}{exc.field}{index}", str(exc))
    if isinstance(exc, _NUMERICAL):
        refusal = _model_error(exc, batch=batch)
        if refusal is None:
            refusal = _numerical_failure(plan.loaded, plan.inputs, plan.mat, exc, batch=batch)
        return refusal
    return None


def finish_prediction(
    plan: PreparedPrediction,
    executed: Executed | list[WindowPrediction],
    *,
    model_ms: float,
    session: Session | None = None,
    defer_store: bool = False,
) -> PredictionOutcome:
    """The second half of :func:`predict`: check the outputs, build the results and the run
    (added to ``session``, flushed; or, with ``defer_store``, left to the caller).

    ``executed``: what the execution queue returned (the windows with their completed
    derivatives, and the predictions), or the predictions of a direct model call.
    """
    predictions = _absorbed(plan, executed)
    _check_all_outputs(predictions, batch=plan.batch)
    speeds = _speeds_of(plan, executed)
    limits = drive_limits_all(
        predictions, [p.arrays for p in plan.prepared], plan.shovel_config, speeds
    )
    return _finished(
        plan, predictions, limits, model_ms=model_ms, session=session, defer_store=defer_store
    )


def finish_predictions(
    plans: Sequence[PreparedPrediction],
    executed: Sequence[Executed],
    *,
    model_ms: Sequence[float],
) -> list[PredictionOutcome | Exception]:
    """:func:`finish_prediction` (``defer_store``) of the requests of one forward pass,
    each with its own outcome or its own error (the exception :func:`finish_prediction`
    would raise for it, returned in its place), as if each were finished alone — but with the
    output checks and the drive limits made once over the windows of all of them: one
    ``isfinite`` pass per output over every window (a request whose windows are not all
    finite is checked alone, to name its window and sample) and one
    :func:`~app.predictions.limits.drive_limits_all` per shovel (every check is per window:
    the same values as one call per request)."""
    predictions = [_absorbed(p, e) for p, e in zip(plans, executed, strict=True)]
    flat = [w for ws in predictions for w in ws]
    finite = _outputs_finite(flat)
    speeds = [_speeds_of(p, e) for p, e in zip(plans, executed, strict=True)]
    limits: list[list[DriveLimits | None] | None] = [None] * len(plans)
    groups: dict[int, list[int]] = {}
    for k, plan in enumerate(plans):
        groups.setdefault(id(plan.shovel_config), []).append(k)
    for members in groups.values():
        shovel = plans[members[0]].shovel_config
        found = drive_limits_all(
            [w for k in members for w in predictions[k]],
            [p.arrays for k in members for p in plans[k].prepared],
            shovel,
            [s for k in members for s in speeds[k]],
        )
        at = 0
        for k in members:
            n = len(predictions[k])
            limits[k] = found[at : at + n]
            at += n
    out: list[PredictionOutcome | Exception] = []
    for k, plan in enumerate(plans):
        try:
            if not finite:
                _check_all_outputs(predictions[k], batch=plan.batch)
            window_limits = limits[k]
            assert window_limits is not None
            out.append(
                _finished(
                    plan, predictions[k], window_limits, model_ms=model_ms[k], defer_store=True
                )
            )
        except Exception as exc:  # this request's own error (a 422), the others are served
            out.append(exc)
    return out


def _absorbed(
    plan: PreparedPrediction, executed: Executed | list[WindowPrediction]
) -> list[WindowPrediction]:
    """The predictions of ``executed``; the derivatives the model's worker completed are
    put into the plan's window arrays (they are stored with the run)."""
    if not isinstance(executed, Executed):
        return executed
    for p, w in zip(plan.prepared, executed.inputs, strict=True):
        for name in _DERIVATIVES:
            if name not in p.arrays:
                p.arrays[name] = np.asarray(getattr(w, name), dtype=np.float64)
    return executed.predictions


def _speeds_of(
    plan: PreparedPrediction, executed: Executed | list[WindowPrediction]
) -> Sequence[FloatArray | None]:
    """The hoist rope speeds of the plan's windows for the drive limits (None each: no
    hoist-speed limit)."""
    shovel_config = plan.shovel_config
    if isinstance(executed, Executed) and executed.derived is not None:
        speeds: Sequence[FloatArray | None] = executed.derived  # computed in the worker
        return speeds
    if shovel_config is not None and shovel_config.hoist_speed_max is not None:
        return hoist_speeds(plan.prepared, shovel_config)
    return [None] * len(plan.prepared)


def _finished(
    plan: PreparedPrediction,
    predictions: Sequence[WindowPrediction],
    limits: Sequence[DriveLimits | None],
    *,
    model_ms: float,
    session: Session | None = None,
    defer_store: bool = False,
) -> PredictionOutcome:
    """The results and the run of a plan whose outputs are checked and whose drive limits
    are ``limits`` (:func:`finish_prediction`)."""
    batch = plan.batch
    prepared = plan.prepared
    version = plan.version
    run_warnings = plan.run_warnings
    run_id = new_uuid()
    results: list[WindowResult] = []
    rows: list[dict[str, Any]] = []
    blobs = encode_windows(prepared, predictions)  # together: one buffer for a batch's blobs
    for i, (p, pred, limit, blob) in enumerate(
        zip(prepared, predictions, limits, blobs, strict=True)
    ):
        own = _window_warnings(version, p, pred)
        result = window_result(
            index=i,
            window=p.window,
            dt=p.dt,
            outputs=pred,
            residuals=_residuals(pred, p.measured, prefix=f"windows[{i}]." if batch else ""),
            limits=limit,
            warnings=[*run_warnings, *own],
            as_arrays=True,
        )
        results.append(result)
        rows.append(
            window_row(run_id=run_id, prepared=p, pred=pred, result=result, warnings=own, blob=blob)
        )
    flags = [r.drive_limits.exceeded for r in results if r.drive_limits is not None]
    material = plan.material
    idempotency = plan.idempotency
    record = RunRecord(
        id=run_id,
        endpoint=plan.endpoint,
        model_version_id=version.id,
        model_name=version.model.name,
        model_version=version.version,
        model_sha256=version.sha256,
        model_kind=version.kind,
        api_key_id=plan.api_key_id,
        latency_ms=(time.perf_counter() - plan.t0) * 1e3,
        model_ms=model_ms,
        n_windows=len(results),
        n_steps=sum(r.steps for r in results),
        material=material.model_dump(exclude_none=True) if material is not None else None,
        limit_exceeded=any(flags) if flags else None,
        warnings=run_warnings or None,
        idempotency_key=idempotency[0] if idempotency else None,
        request_sha256=idempotency[1] if idempotency else None,
        created_at=utcnow(),
    )
    ref = ModelRef(
        name=version.model.name, version=version.version, sha256=version.sha256, kind=version.kind
    )
    if defer_store:  # the group commits insert the values: no ORM object
        return PredictionOutcome(
            run=record, model=ref, results=results, warnings=run_warnings, rows=rows, stored=False
        )
    if session is None:
        raise MissingSession(
            "finish_prediction stores the run in a session: pass session=..., or "
            "defer_store=True to leave the run to the caller"
        )
    run = store_run(session, run=record.orm(), rows=rows)
    return PredictionOutcome(run=run, model=ref, results=results, warnings=run_warnings)


def predict(call: PredictionCall, means: ServiceMeans, *, session: Session) -> PredictionOutcome:
    """Predict ``call.windows`` in one forward pass and add the run to ``session`` (flushed):
    :func:`prepare_prediction`, the model call, :func:`finish_prediction`.

    ``call``: the request (:class:`PredictionCall`); ``means``: the app's (:class:`ServiceMeans`;
    with ``defer_store`` the run is not added to the session: the outcome carries it and its
    window rows, ``stored=False``, for the caller to store, ``app.predictions.writer``).
    ``call.intervals``: also the calibrated latent intervals (:func:`_with_intervals`).
    ``call.idempotency``: (scoped key, request sha256) stored with the run; a second run with
    the same key fails the flush with an ``IntegrityError`` (``app.predictions.idempotency``
    answers it with the stored run).

    Raises:
        InvalidInput: a window or override is invalid (the field is named, with the window
            index for a batch: ``windows[3].depth[17]``).
        NotFound: unknown model, version or alias (``model.name``/``model.version``/
            ``model.alias``).
        Overloaded: the version's execution queue is full (429; with ``executor``).
        DeadlineExceeded: not predicted within the deadline (503; with ``executor``).
    """
    plan = prepare_prediction(call, means, session=session)
    defer_store, executor = means.defer_store, means.executor
    if defer_store and session.in_transaction():
        # nothing of this request is in the session: give its connection back to the pool
        # before the model's wait (the run is stored by the caller, in another transaction)
        rollback(session)
    t_model = time.perf_counter()
    executed: Executed | list[WindowPrediction]
    try:
        if executor is None:
            executed = plan.loaded.predict(plan.inputs, plan.mat)
        else:  # the version's execution queue: micro-batched, chunked, admission, deadline
            executed = executor.run_completing(
                plan.loaded, plan.inputs, plan.mat, started=plan.t0, derive=plan.derive
            )
        if call.intervals:
            executed = with_intervals(plan, executed)
    except Exception as exc:
        refusal = model_refusal(plan, exc)
        if refusal is None:
            raise
        raise refusal from exc
    return finish_prediction(
        plan,
        executed,
        model_ms=(time.perf_counter() - t_model) * 1e3,
        session=session,
        defer_store=defer_store,
    )


def with_intervals(
    plan: PreparedPrediction, executed: Executed | list[WindowPrediction]
) -> Executed | list[WindowPrediction]:
    """``executed`` with the calibrated latent intervals of its predictions
    (:func:`_with_intervals`), with its shovels' case histories (``shovel_cases``)."""
    measured = [_measured_pair(p) for p in plan.prepared]
    histories = shovel_histories(plan.version, plan.loaded, plan.prepared, measured)
    if isinstance(executed, Executed):
        return Executed(
            inputs=executed.inputs,
            predictions=_with_intervals(plan.loaded, plan.version, executed.inputs,
                                        executed.predictions, plan.mat, measured, histories),
        )  # fmt: skip
    return _with_intervals(plan.loaded, plan.version, plan.inputs, executed, plan.mat, measured,
                           histories)  # fmt: skip


def _with_intervals(
    loaded: Any,
    version: _Version,
    inputs: Sequence[WindowInput],
    predictions: Sequence[WindowPrediction],
    mat: Any,
    measured: Sequence[tuple[FloatArray, FloatArray] | None] | None = None,
    histories: Sequence[CaseHistory | None] | None = None,
) -> list[WindowPrediction]:
    """The predictions with their calibrated latent intervals (``hpinn.uncertainty``; K more
    forward passes, under the model's lock); ``measured``: per window, its measured (hoist,
    crowd) forces (NaN where absent) or None, which widen the intervals where the model
    explains them worse. A 422 on ``intervals`` if the version is not calibrated."""
    if loaded.predictor.calibration is None:
        raise InvalidInput(
            "intervals",
            f"model {version.model.name} version {version.version} has no interval calibration: "
            "calibrate its checkpoint (`hpinn calibrate --checkpoint DIR --data FILE`) and "
            "register it again, or leave intervals out",
        )
    with loaded.lock:
        out: list[WindowPrediction] = loaded.predictor.predict_intervals(
            inputs, predictions, mat, measured=measured, histories=histories
        )
        return out


def _interval(outputs: WindowPrediction | dict[str, FloatArray], name: str) -> Any:
    """The response record of one latent's interval, or None (not asked, not stored)."""
    if isinstance(outputs, dict):
        lower, upper = outputs.get(f"out_{name}_lower"), outputs.get(f"out_{name}_upper")
        level = outputs.get("out_interval_level")
        if lower is None or upper is None or level is None:
            return None
        return LatentInterval(level=float(level[0]), lower=lower.tolist(), upper=upper.tolist())
    iv = (outputs.intervals or {}).get(name)
    if iv is None:
        return None
    kind = (outputs.case_types or {}).get(name)  # from the shovel's history, if any
    return LatentInterval(level=iv.level, lower=iv.lower.tolist(), upper=iv.upper.tolist(),
                          case_type=None if kind is None else kind.kind,
                          case_z=None if kind is None else kind.z)  # fmt: skip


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
    as_arrays: bool = False,
) -> WindowResult:
    """Assemble the response record of one window (``as_arrays``: its output series as
    float64 numpy arrays, for :func:`app.predictions.render.dumps` and the Arrow form; else
    Python lists)."""

    stored = outputs if isinstance(outputs, dict) else None
    predicted = outputs if not isinstance(outputs, dict) else None

    def out(name: str) -> Any:
        value = stored.get("out_" + name) if stored is not None else getattr(predicted, name)
        if value is None:
            return None
        if as_arrays:
            return np.ascontiguousarray(value, dtype=np.float64)
        return np.asarray(value).tolist()

    hoist, crowd = out("hoist_force"), out("crowd_force")
    assert hoist is not None and crowd is not None
    asked = stored is not None or (predicted is not None and bool(predicted.intervals))
    # built from the service's own checked values (finite floats, models): not validated
    # again; every field of WindowResult, in its declaration order
    return record(
        WindowResult,
        {
            "index": index,
            "steps": len(hoist),
            "dt": dt,
            "shovel_id": window.shovel_id if window is not None else shovel_id,
            "cycle_id": window.cycle_id if window is not None else cycle_id,
            "start_index": window.start_index if window is not None else start_index,
            "hoist_force": hoist,
            "crowd_force": crowd,
            "tangential_resistance": out("tangential_resistance"),
            "normal_resistance": out("normal_resistance"),
            "kinetic_energy": out("kinetic_energy"),
            "potential_energy": out("potential_energy"),
            "loaded_mass": out("loaded_mass"),
            "residuals": residuals,
            "drive_limits": limits,
            "warnings": list(warnings),
            "tangential_resistance_interval": (
                _interval(outputs, "tangential_resistance") if asked else None
            ),
            "normal_resistance_interval": _interval(outputs, "normal_resistance")
            if asked
            else None,
            "loaded_mass_interval": _interval(outputs, "loaded_mass") if asked else None,
        },
    )

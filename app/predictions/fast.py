"""The hot prediction routes served outside the FastAPI stack, as the outermost ASGI layer.

``POST /v1/predictions`` and ``POST /v1/predictions:batch`` with a JSON body that validates and
no ``Idempotency-Key`` — nearly every prediction request — are served by :func:`serve`, called
by the application object itself (``app.main``) before Starlette's routing and middleware
stack: the body is read and parsed once by pydantic's JSON parser (``model_validate_json`` of
the declared request model), and the request then runs as a coroutine on the event loop:

* its key and the alias stamp are checked by the app's coalesced check (``app.core.serving``),
  awaited, not waited for in a thread;
* its windows are checked and its inputs built on the loop, together with the other
  requests that reach this step in the same loop iteration (a burst read from the sockets
  together: ``service.prepare_predictions``, one numpy pass over all their windows; a
  refusal: each alone, with its own error);
* it is queued for the model (``Executor.run_async``): the worker thread completes the
  request's future, and the loop learns of it through ``loop.call_soon_threadsafe``, once
  per pass;
* its results are built with those of the other requests of its pass, once for the pass,
  before they are woken (``run_async``'s ``settle``: ``service.finish_predictions``, the
  output checks and drive limits over all the pass's windows at once), its response is
  rendered, then its run is handed to the group commits (``RunWriter.store_now``: a lone
  request on SQLite writes it itself; the writer wakes the coroutines of a group commit
  once) and the response is sent once that commit is done.

So a single-window request costs no pool thread and no thread hop of its own: the 32 pool
threads of the former route each took the GIL in turn for every step. A request that the loop
should not carry — an unknown key or a model selection not in the serving cache (a database
read), a model not loaded yet, calibrated intervals (more forward passes under the model's
lock), a batch of more than :data:`LOOP_MAX_WINDOWS` windows (its per-window checks and
results would hold the loop for others), no group commits — is served in a pool thread by
:func:`app.predictions.router.predict_lean`, as before.

What the middleware stack does for these requests is done here with the same functions: the
security headers (``app.core.http.secure_headers``), the request metrics by route template
(``app.core.metrics.observe_http``), and errors answered by the app's one mapping
(``app.core.errors.error_response``). Anything else — another media type, an idempotency key,
a query string, a body over the limit, a ``\\u0000`` escape, a body that does not parse or
validate — goes to the full application with the body replayed, so its answers (the 422
documents, 413, 415) are those of the declared routes, whose OpenAPI description is unchanged.
"""

from __future__ import annotations

import asyncio
import time
import weakref
from collections.abc import Awaitable, Callable, Sequence
from typing import TYPE_CHECKING, Any, cast

from fastapi.concurrency import run_in_threadpool
from pydantic import BaseModel, ValidationError
from starlette.requests import Request
from starlette.responses import Response
from starlette.types import Message, Receive, Scope, Send

from app.core.auth import ANONYMOUS_ADMIN, authorize, extract_key, missing_key, unknown_key
from app.core.errors import InvalidInput, error_response
from app.core.http import nul_in_json, secure_headers
from app.core.metrics import observe_http
from app.core.serving import AliasMoved, Presumed, ServingCache, Stamp
from app.core.state import AppState
from app.execution import Executed
from app.predictions import arrow, service
from app.predictions.router import (
    body_call,
    observe,
    predict_lean,
    render_outcome,
    service_means,
)
from app.predictions.schemas import BatchPredictionRequest, PredictionRequest

if TYPE_CHECKING:
    from app.core.auth import Principal
    from app.registry.service import ModelSelection

__all__ = ["LOOP_MAX_WINDOWS", "PATHS", "serve"]

ASGIFallback = Callable[[Scope, Receive, Send], Awaitable[None]]
_Body = PredictionRequest | BatchPredictionRequest

PATHS: dict[str, type[BaseModel]] = {
    "/v1/predictions": PredictionRequest,
    "/v1/predictions:batch": BatchPredictionRequest,
}
"""The paths served here (POST), with their declared request models; also their route
templates in ``hpinn_http_requests_total``."""

LOOP_MAX_WINDOWS = 8
"""Largest batch served on the event loop; bigger ones run in a pool thread."""

_JSON = b"application/json"


def _replaying(messages: list[Message], receive: Receive) -> Receive:
    """``receive`` that first gives back ``messages`` (the body read here)."""
    pending = list(messages)

    async def replay() -> Message:
        if pending:
            return pending.pop(0)
        return await receive()

    return replay


async def serve(app: Any, scope: Scope, receive: Receive, send: Send, full: ASGIFallback) -> None:
    """Serve a ``POST`` to one of :data:`PATHS` (module docstring); ``full``: the whole
    application, for everything this path does not answer itself."""
    started = time.perf_counter()
    state: AppState = app.state.hpinn
    model = PATHS[scope["path"]]
    media = b""
    declared = 0
    keyed = False
    for name, value in scope["headers"]:
        if name == b"content-type":
            media = value
        elif name == b"content-length":
            declared = int(value) if value.isdigit() else -1
        elif name == b"idempotency-key":
            keyed = True
    limit = state.settings.max_body_bytes
    if (
        keyed
        or scope.get("query_string")
        or declared < 0
        or declared > limit
        or media.split(b";", 1)[0].strip().lower() != _JSON
    ):
        await full(scope, receive, send)
        return
    messages: list[Message] = []
    chunks: list[bytes] = []
    size = 0
    while True:
        message = await receive()
        messages.append(message)
        if message["type"] != "http.request":  # a disconnect: the full app's answer
            await full(scope, _replaying(messages, receive), send)
            return
        chunk = message.get("body", b"")
        chunks.append(chunk)
        size += len(chunk)
        if size > limit:  # the body limit's 413, from the full app
            await full(scope, _replaying(messages, receive), send)
            return
        if not message.get("more_body", False):
            break
    raw = b"".join(chunks)
    try:
        if nul_in_json(raw):
            raise ValueError("a \\u0000 escape: the input guard's 422")
        body = cast(_Body, model.model_validate_json(raw))
    except (ValueError, ValidationError):  # not JSON, or invalid: the declared route's answer
        await full(scope, _replaying(messages, receive), send)
        return
    scope["app"] = app
    request = Request(scope, receive)
    writer = state.run_writer
    try:
        if writer is None:
            response = await _predict(state, request, body, started)
        else:
            with writer.expecting():  # counted: only a lone request writes its own run
                response = await _predict(state, request, body, started)
    except Exception as exc:
        response = await error_response(request, exc)
    await send(
        {
            "type": "http.response.start",
            "status": response.status_code,
            "headers": secure_headers(response.raw_headers, api=True),
        }
    )
    await send({"type": "http.response.body", "body": response.body})
    observe_http(
        state.metrics, "POST", scope["path"], response.status_code, time.perf_counter() - started
    )


class _Preparer:
    """The requests of one event loop whose checks and model inputs are still to be made:
    those that reach this point in the same loop iteration (a burst of requests read from
    the sockets together) are prepared together by one call soon after
    (:func:`service.prepare_predictions`: their windows checked in one numpy pass), each
    getting its own plan or its own error."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop
        self.waiting: list[tuple[Any, Any, Any, asyncio.Future[Any]]] = []

    def add(
        self, call: Any, means: Any, version: Any
    ) -> asyncio.Future[service.PreparedPrediction]:
        future: asyncio.Future[service.PreparedPrediction] = self.loop.create_future()
        if not self.waiting:
            self.loop.call_soon(self.flush)
        self.waiting.append((call, means, version, future))
        return future

    def flush(self) -> None:
        waiting, self.waiting = self.waiting, []
        groups: dict[tuple[int, int], list[tuple[Any, Any, Any, asyncio.Future[Any]]]] = {}
        for item in waiting:  # one group per model version and app (its ServiceMeans)
            groups.setdefault((id(item[2]), id(item[1])), []).append(item)
        for members in groups.values():
            _, means, version, _ = members[0]
            calls = [call for call, _, _, _ in members]
            try:
                plans: Sequence[Any] = service.prepare_predictions(calls, means, version=version)
            except Exception:  # each alone: its own plan or error
                plans = [_prepare_alone(call, means, version) for call in calls]
            for (_, _, _, future), plan in zip(members, plans, strict=True):
                if future.done():  # its request was cancelled meanwhile
                    continue
                if isinstance(plan, Exception):
                    future.set_exception(plan)
                else:
                    future.set_result(plan)


def _prepare_alone(call: Any, means: Any, version: Any) -> service.PreparedPrediction | Exception:
    try:
        return service.prepare_prediction(call, means, session=None, version=version)
    except Exception as exc:
        return exc


_PREPARERS: weakref.WeakKeyDictionary[asyncio.AbstractEventLoop, _Preparer] = (
    weakref.WeakKeyDictionary()
)


async def _prepared(call: Any, means: Any, version: Any) -> service.PreparedPrediction:
    """``service.prepare_prediction(call, means, session=None, version=version)``, made with
    the other requests of this loop iteration (:class:`_Preparer`)."""
    loop = asyncio.get_running_loop()
    preparer = _PREPARERS.get(loop)
    if preparer is None:
        preparer = _PREPARERS[loop] = _Preparer(loop)
    return await preparer.add(call, means, version)


def _settle_pass(
    contexts: Sequence[tuple[service.PreparedPrediction, float]],
    executed: Sequence[Executed],
) -> list[service.PredictionOutcome | Exception]:
    """The results and runs of the requests of one forward pass served here, made once for
    all of them on the loop before they are woken (``Executor.run_async``'s ``settle``):
    :func:`service.finish_predictions`, each request's outcome or its own error."""
    now = time.perf_counter()
    return service.finish_predictions(
        [plan for plan, _ in contexts],
        executed,
        model_ms=[(now - t_model) * 1e3 for _, t_model in contexts],
    )


def _means(state: AppState) -> service.ServiceMeans:
    """``service_means(state)``, built again only when what it is made of has changed (the
    default model is named at start-up; the rest is fixed for the app's life)."""
    made_of = (
        state.model_cache,
        state.settings,
        state.default_model_name,
        state.executor,
        state.serving,
        state.run_writer is not None,
    )
    found = state.hot_means
    if found is not None and all(a is b for a, b in zip(found[0], made_of, strict=True)):
        means: service.ServiceMeans = found[1]
        return means
    means = service_means(state)
    state.hot_means = (made_of, means)
    return means


async def _principal(
    state: AppState, serving: ServingCache, request: Request
) -> tuple[Principal, Stamp] | None:
    """The request's key and the alias stamp from the coalesced check, awaited; None when the
    key is not in the app's cache (its first request: looked up in a pool thread)."""
    if not state.settings.auth_enabled:
        checked = await asyncio.wrap_future(serving.check_soon(None))
        return ANONYMOUS_ADMIN, checked.stamp
    presented = extract_key(request)
    if presented is None:
        raise missing_key()
    digest, known = serving.known_key(presented)
    if known is None:
        return None
    checked = await asyncio.wrap_future(serving.check_soon(known.key_id))
    principal = serving.settle(digest, known, checked)
    if principal is None:
        raise unknown_key()
    return principal, checked.stamp


async def _predict(state: AppState, request: Request, body: _Body, started: float) -> Response:
    """The prediction of a parsed body: on the loop where it may, else in a pool thread.

    A request whose key is remembered and whose model selection is cached under the latest
    alias stamp is served presuming both still hold, verified by its run's group commit
    (``app.core.serving``, "Verified at the commit"); if the verification refuses it, or its
    prediction fails, it is checked as any other request (the check awaited: a revoked key's
    401 comes first, as before) and served again only if the stamp has moved (the version or
    its bounds may differ), else answered with its own error."""
    writer, serving = state.run_writer, state.serving
    if (
        writer is None
        or serving is None
        or body.intervals
        or (isinstance(body, BatchPredictionRequest) and len(body.windows) > LOOP_MAX_WINDOWS)
    ):
        return await run_in_threadpool(predict_lean, request, body, started)
    means = _means(state)
    presented = extract_key(request) if state.settings.auth_enabled else None
    if state.settings.auth_enabled and presented is None:
        raise missing_key()
    try:
        selection = service.model_selection(
            body.model, default_name=means.default_model_name, alias=means.settings.default_alias
        )
    except InvalidInput:  # no model named and none configured: answered after the check
        presumption, selection = None, None
    else:
        presumption = serving.presume(presented, selection)
    if presumption is not None:
        principal, presumed = presumption
        try:
            return await _serve(
                state,
                request,
                body,
                started,
                principal,
                presumed.stamp,
                presumed=presumed,
                means=means,
                selection=selection,
            )
        except Exception as exc:
            found = await _principal(state, serving, request)  # 401 if the key was revoked
            if found is None:  # forgotten meanwhile: the key is looked up in a pool thread
                return await run_in_threadpool(predict_lean, request, body, started)
            if found[1] == presumed.stamp and not isinstance(exc, AliasMoved):
                raise  # the request's own error: a check would not have changed it
            return await _checked(state, request, body, started, found)
    found = await _principal(state, serving, request)
    if found is None:
        return await run_in_threadpool(predict_lean, request, body, started)
    return await _checked(state, request, body, started, found)


async def _checked(
    state: AppState,
    request: Request,
    body: _Body,
    started: float,
    found: tuple[Principal, Stamp],
) -> Response:
    """A request served after its key and stamp were checked (:func:`_principal`)."""
    principal, stamp = found
    return await _serve(state, request, body, started, principal, stamp, presumed=None)


async def _serve(
    state: AppState,
    request: Request,
    body: _Body,
    started: float,
    principal: Principal,
    stamp: Stamp,
    *,
    presumed: Presumed | None,
    means: service.ServiceMeans | None = None,
    selection: ModelSelection | None = None,
) -> Response:
    """Predict, render, store a request on the loop (or hand it to a pool thread when its
    version is not cached and loaded), its key ``principal`` and the alias stamp ``stamp``
    checked, or ``presumed`` (then verified by the group commit); ``means`` and
    ``selection``: the app's means and the body's model selection, when already made."""
    writer, serving = state.run_writer, state.serving
    assert writer is not None and serving is not None
    batch = isinstance(body, BatchPredictionRequest)
    request.state.principal = principal
    key = authorize(principal, "predict")
    call = body_call(body, api_key_id=key.key_id, started=started, stamp=stamp)
    if means is None:
        means = _means(state)
    if selection is None:
        selection = service.call_selection(call, means)
    version = serving.cached_version(selection, stamp)
    if version is None or not state.model_cache.is_loaded(
        version.sha256, version.kind, version.manifest_sha256
    ):  # a registry read or a model load: not on the loop
        return await run_in_threadpool(predict_lean, request, body, started)
    plan = await _prepared(call, means, version)
    t_model = time.perf_counter()
    try:
        executed = await state.executor.run_async(
            plan.loaded,
            plan.inputs,
            plan.mat,
            started=plan.t0,
            derive=plan.derive,
            settle=_settle_pass,
            context=(plan, t_model),
        )
    except Exception as exc:
        refusal = await run_in_threadpool(service.model_refusal, plan, exc)
        if refusal is None:
            raise
        raise refusal from exc
    outcome = executed.settled  # finished with the other requests of its pass
    if outcome is None:
        outcome = service.finish_prediction(
            plan, executed, model_ms=(time.perf_counter() - t_model) * 1e3, defer_store=True
        )
    elif isinstance(outcome, Exception):
        raise outcome
    as_arrow = batch and arrow.wants_arrow(request.headers.get("accept"))
    response = render_outcome(outcome, as_arrow=as_arrow)
    # a lone request writes its own run here (SQLite), else the writer thread groups it and
    # wakes the coroutines of a group commit together (one self-pipe write per group)
    loop = asyncio.get_running_loop()
    waiter: asyncio.Future[None] = loop.create_future()
    stored = writer.store_now(outcome.run, outcome.rows, presumed=presumed, waiter=(loop, waiter))
    if not stored.done():
        await waiter
    if not stored.done():  # woken without a verdict (the writer thread ended): wait for it
        await asyncio.wrap_future(stored)
    stored.result()
    observe(state.metrics, outcome)
    return response

"""Where a prediction request's time goes in the service, stage by stage (docs/results.md,
"Fifth round: request path").

The app runs in this process (Starlette's TestClient runs its lifespan); each request is
handed to the ASGI application directly on the app's event loop, as ``bench_api.py``'s asgi
transport does, and timed there. The service's own functions are wrapped by timers for the
run (nothing else is changed): the body's parsing (``model_validate_json`` of the request
model), the presumption of key and selection (``ServingCache.presume``), the checks and model
inputs (``service.prepare_prediction``), the model's queue (``Executor.run_async`` on the
loop, ``Executor.run_completing`` in a pool thread), the results (``service.finish_prediction``,
or ``service.finish_predictions`` for the requests of a pass on the loop; inside it
``drive_limits_all``, ``encode_windows`` (the blobs of a batch, written together),
``window_result``, ``window_row``), the rendering
(``render_outcome``), the stored run (``RunWriter.store_now`` / ``RunWriter.store``; inside
them each SQL statement, ``Connection.execute``, and the commit), and the garbage
collector's passes (``gc.callbacks``, in any thread: the model's, and the raw model calls'
between the requests too). Printed: per stage the
median over requests of its wall time per request and its share of the request's wall time,
beside the request's wall time, the model time it reports (``model_ms``) and the process's CPU
time per request (all its threads: the loop's, the model worker's, the benchmark's own call;
less moved by other processes' load than the wall time), and the raw model call of the same
windows (``hpinn.inference.Predictor.predict`` of the checkpoint, in the benchmark's thread,
one after each request) with the ratio of the request's wall time to it.

    OMP_NUM_THREADS=1 python benchmarks/bench_request_path.py [--windows 1 256 1024] [--repeats N]
        [--app-root DIR]
"""

from __future__ import annotations

import argparse
import collections
import functools
import gc
import os
import statistics
import sys
import tempfile
import time
import warnings
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.bench_api import (
    BOOTSTRAP_KEY,
    Case,
    _asgi_post,
    _checkpoint,
    _cycles,
    _headers,
    _inputs,
    _payload,
    _reported,
    _settings_env,
)

Timings = dict[str, list[float]]


def _timed(timings: Timings, label: str, f: Callable[..., Any]) -> Callable[..., Any]:
    @functools.wraps(f)
    def timed(*args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return f(*args, **kwargs)
        finally:
            timings[label].append(time.perf_counter() - t0)

    return timed


def _timed_async(timings: Timings, label: str, f: Callable[..., Any]) -> Callable[..., Any]:
    @functools.wraps(f)
    async def timed(*args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return await f(*args, **kwargs)
        finally:
            timings[label].append(time.perf_counter() - t0)

    return timed


def _instrument(timings: Timings) -> None:
    """Wrap the stages (module docstring) by timers."""
    from sqlalchemy.engine import Connection
    from sqlalchemy.engine.base import Transaction

    from app.core.serving import ServingCache
    from app.execution.queue import Executor
    from app.predictions import fast, router, service, writer
    from app.predictions.schemas import BatchPredictionRequest, PredictionRequest

    for model in (PredictionRequest, BatchPredictionRequest):
        parse = model.model_validate_json.__func__  # type: ignore[attr-defined]

        def parsed(cls: Any, *args: Any, _parse: Any = parse, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return _parse(cls, *args, **kwargs)
            finally:
                timings["parse (model_validate_json)"].append(time.perf_counter() - t0)

        model.model_validate_json = classmethod(parsed)  # type: ignore[method-assign,assignment]
    for owner, name, label in (
        (ServingCache, "presume", "presume key and selection"),
        (service, "prepare_prediction", "prepare (checks, model inputs)"),
        (Executor, "run_completing", "model queue (pool thread)"),
        (service, "finish_prediction", "finish (results, window rows)"),
        (service, "finish_predictions", "finish (results, window rows)"),
        (service, "drive_limits_all", "  of which drive limits"),
        (service, "window_result", "  of which window records"),
        (service, "encode_windows", "  of which window blobs (together)"),
        (service, "window_row", "  of which window rows (blobs)"),
        (fast, "render_outcome", "render"),
        (router, "render_outcome", "render"),
        (writer.RunWriter, "store_now", "store (lone: in the caller)"),
        (writer.RunWriter, "store", "store (writer thread)"),
        (Connection, "execute", "  SQL statements"),
        (Transaction, "commit", "  commit"),
    ):
        if hasattr(owner, name):  # a stage the code under test does not have: not timed
            setattr(owner, name, _timed(timings, label, getattr(owner, name)))
    Executor.run_async = _timed_async(  # type: ignore[method-assign]
        timings, "model queue (on the loop)", Executor.run_async
    )
    fast._principal = _timed_async(  # type: ignore[attr-defined]
        timings,
        "key and stamp check (awaited)",
        fast._principal,  # type: ignore[attr-defined]
    )
    submit = writer.RunWriter.submit

    def submitted(self: Any, *args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        future = submit(self, *args, **kwargs)
        label = "store (writer thread: submit to commit)"
        future.add_done_callback(lambda _: timings[label].append(time.perf_counter() - t0))
        return future

    writer.RunWriter.submit = submitted  # type: ignore[method-assign]
    started: list[float] = []

    def collected(phase: str, info: dict[str, Any]) -> None:  # in whichever thread collects
        if phase == "start":
            started.append(time.perf_counter())
        elif started:
            label = f"garbage collection, generation {info['generation']} (any thread)"
            timings[label].append(time.perf_counter() - started.pop())

    gc.callbacks.append(collected)


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--windows", type=int, nargs="+", default=[1, 256, 1024])
    parser.add_argument("--repeats", type=int, default=None, help="default: 300 / 10 / 5")
    parser.add_argument("--steps", type=int, default=120)
    parser.add_argument(
        "--app-root",
        type=Path,
        default=None,
        metavar="DIR",
        help="import the service (app/) from checkout DIR, e.g. the code before a change",
    )
    args = parser.parse_args()
    if args.app_root is not None:
        sys.path.insert(0, str(args.app_root.resolve()))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from fastapi.testclient import TestClient

    from app.core.settings import Settings
    from app.main import create_app
    from hpinn.inference import Predictor

    timings: Timings = collections.defaultdict(list)
    _instrument(timings)
    load_before = os.getloadavg()[0]
    lines: list[str] = []
    with tempfile.TemporaryDirectory(prefix="hpinn-bench-") as tmp:
        work = Path(tmp)
        checkpoint, described = _checkpoint(None, work)
        bodies = _cycles(args.steps, max(args.windows))
        env = _settings_env(work / "data", checkpoint)
        fields = {k.removeprefix("HPINN_").lower(): v for k, v in env.items()}
        app = create_app(Settings.model_validate(fields))
        predictor = Predictor.from_checkpoint(checkpoint)  # the raw model call, this thread
        with warnings.catch_warnings(), TestClient(app) as client:
            warnings.simplefilter("ignore")
            post = _asgi_post(app, client.portal, {"Authorization": f"Bearer {BOOTSTRAP_KEY}"})
            for n in args.windows:
                path = "/v1/predictions" if n == 1 else "/v1/predictions:batch"
                repeats = args.repeats or (300 if n == 1 else 10 if n <= 256 else 5)
                case = Case(f"{n}", path, n, repeats)
                payload = _payload(case, bodies)
                for _ in range(3):  # warm: the key, the selection, the model
                    post(path, payload, _headers(case))
                timings.clear()
                walls: list[float] = []
                models: list[float] = []
                cpus: list[float] = []
                raws: list[float] = []
                inputs = _inputs(bodies[:n])
                for _ in range(3):
                    predictor.predict(inputs)
                for _ in range(repeats):
                    c0 = time.process_time()
                    reply = post(path, payload, _headers(case))
                    cpus.append(time.process_time() - c0)
                    t0 = time.perf_counter()  # the raw model call, alternating with requests
                    predictor.predict(inputs)
                    raws.append(time.perf_counter() - t0)
                    assert reply.status_code == 200, reply.content[:300]
                    walls.append(reply.seconds)
                    models.append(float(_reported(reply)["model_ms"]) / 1e3)
                wall = statistics.median(walls)
                in_request = statistics.median(w / m for w, m in zip(walls, models, strict=True))
                cpu = statistics.median(cpus)
                raw = statistics.median(raws)
                lines.append(
                    f"| {n} | request wall time | {wall * 1e3:.3f} | 100 % | |\n"
                    f"| {n} | model_ms reported | {statistics.median(models) * 1e3:.3f} "
                    f"| {statistics.median(models) / wall:.0%} | in request "
                    f"{in_request:.2f} |\n"
                    f"| {n} | request CPU time (all threads of the process) | "
                    f"{cpu * 1e3:.3f} | {cpu / wall:.0%} | |\n"
                    f"| {n} | raw model call (Predictor.predict, alternating) | "
                    f"{raw * 1e3:.3f} | {raw / wall:.0%} | request / raw {wall / raw:.2f} |"
                )
                for label, seconds in timings.items():
                    k = len(seconds) // repeats
                    if k and len(seconds) == k * repeats:  # k calls in each request, in turn
                        per_request = [sum(seconds[i * k : (i + 1) * k]) for i in range(repeats)]
                    else:  # calls per request vary: the total over the requests
                        per_request = [sum(seconds) / repeats]
                    value = statistics.median(per_request)
                    calls = len(seconds) / repeats
                    lines.append(
                        f"| {n} | {label} | {value * 1e3:.3f} | {value / wall:.0%} "
                        f"| {calls:g} calls / request |"
                    )
    load_after = os.getloadavg()[0]
    print(
        f"# bench_request_path  {datetime.now(UTC):%Y-%m-%d %H:%M} UTC  app from "
        f"{Path(sys.modules['app'].__file__ or '').parent.parent}; checkpoint {described}; "
        f"windows of {args.steps} samples; 1-min load {load_before:.2f} -> {load_after:.2f}"
    )
    print("| windows | stage | p50 ms / request | of the request | |")
    print("|---:|---|---:|---:|---|")
    print("\n".join(lines))


if __name__ == "__main__":
    main()

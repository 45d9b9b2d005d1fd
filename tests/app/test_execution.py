"""The execution queue (``app.execution``): merged forward passes, own results and errors,
chunks interleaved fairly, request-size bound, load shedding (429) and deadlines (503)."""

from __future__ import annotations

import asyncio
import json
import re
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.core.errors import DeadlineExceeded
from app.core.metrics import make_metrics, render
from app.core.settings import Settings
from app.execution import ExecutionConfig, Executor
from app.registry.runtime import LoadedModel, ModelCache, manifest_digest
from hpinn.inference import InputError, WindowInput, WindowPrediction, complete_derivatives
from tests.app.conftest import manifest_of
from tests.app.test_predictions import count_runs, window


def _loaded(cache: ModelCache, checkpoint: Path) -> LoadedModel:
    m = manifest_of(checkpoint)
    digest = manifest_digest(json.loads((checkpoint / "manifest.json").read_text()))
    return cache.get(sha256=m.weights_sha256, kind=m.kind, path=checkpoint, manifest_sha256=digest)


def _inputs(n: int, steps: int = 40, seed: int = 0) -> list[WindowInput]:
    out = []
    for i in range(n):
        w = window(steps, seed=seed + i)
        out.append(WindowInput(psi=w["psi"], r=w["r"], depth=w["depth"], dt=w["dt"]))
    return out


@contextmanager
def _held(model: LoadedModel) -> Iterator[None]:
    """Block the model (its worker waits on the lock) while requests queue up."""
    model.lock.acquire()
    try:
        yield
    finally:
        model.lock.release()


def _wait_for(condition: Callable[[], bool], timeout: float = 60.0) -> None:
    end = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < end, "condition not reached"
        time.sleep(0.005)


def _queued(executor: Executor, model: LoadedModel) -> int:
    return len(executor.queue(model)._jobs)


def _taken(executor: Executor, model: LoadedModel, n: int = 1) -> None:
    """Wait until the worker took ``n`` chunks (it then waits on the held model lock)."""
    _wait_for(lambda: executor.queue(model).taken >= n)


def _same(a: WindowPrediction, b: WindowPrediction) -> None:
    np.testing.assert_allclose(a.hoist_force, b.hoist_force, rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(a.crowd_force, b.crowd_force, rtol=1e-5, atol=1e-3)


def test_concurrent_requests_share_one_forward_pass_and_keep_their_own_results(
    model_cache: ModelCache, checkpoint: Path
) -> None:
    model = _loaded(model_cache, checkpoint)
    metrics = make_metrics()
    executor = Executor(ExecutionConfig(batch_max_wait_s=0.0), metrics)
    requests = [_inputs(1, seed=10 * i) for i in range(6)]
    alone = [model.predict(r)[0] for r in requests]
    try:
        with ThreadPoolExecutor(6) as pool, _held(model):
            first = pool.submit(executor.run, model, requests[0])
            _taken(executor, model)  # the worker now waits on the held lock with request 0
            rest = [pool.submit(executor.run, model, r) for r in requests[1:]]
            _wait_for(lambda: _queued(executor, model) == 5)
        results = [first.result(10)[0]] + [f.result(10)[0] for f in rest]
    finally:
        executor.close()
    text = render(metrics).decode()
    assert "hpinn_batch_windows_count 2.0" in text  # two passes: 1 window, then 5 merged
    assert "hpinn_batch_windows_sum 6.0" in text
    assert "hpinn_queue_wait_seconds_count 6.0" in text
    for got, expected in zip(results, alone, strict=True):
        _same(got, expected)


def test_a_failing_request_does_not_fail_the_requests_merged_with_it(
    model_cache: ModelCache, checkpoint: Path
) -> None:
    model = _loaded(model_cache, checkpoint)
    executor = Executor(ExecutionConfig(batch_max_windows=2, batch_max_wait_s=0.0))
    good = _inputs(2, seed=1)
    bad = _inputs(3, seed=5)
    bad[2] = WindowInput(psi=bad[2].psi, r=bad[2].r, depth=[-1.0] * 40, dt=0.1)
    try:
        with ThreadPoolExecutor(3) as pool, _held(model):
            blocker = pool.submit(executor.run, model, _inputs(1, seed=9))
            _taken(executor, model)
            f_good = pool.submit(executor.run, model, good)
            f_bad = pool.submit(executor.run, model, bad)
            _wait_for(lambda: _queued(executor, model) == 2)
        blocker.result(10)
        with pytest.raises(InputError) as err:
            f_bad.result(10)
        got = f_good.result(10)
    finally:
        executor.close()
    # the bad window is window 2 of ITS request (its second chunk: batch_max_windows = 2)
    assert err.value.window == 2 and err.value.field == "depth"
    assert str(err.value).startswith("window 2:")
    for g, w in zip(got, good, strict=True):
        _same(g, model.predict([w])[0])


def test_a_big_request_is_chunked_and_a_small_one_overtakes_it(
    model_cache: ModelCache, checkpoint: Path
) -> None:
    model = _loaded(model_cache, checkpoint)
    executor = Executor(ExecutionConfig(batch_max_windows=64, batch_max_samples=80))
    big, small = _inputs(10, seed=20), _inputs(1, seed=40)
    q = executor.queue(model)
    passes: list[list[int]] = []  # per forward pass, the size of each request served in it
    execute = q._execute

    def logged(batch: Any) -> None:
        passes.append([job.n_windows for job, _ in batch])
        execute(batch)

    q._execute = logged  # type: ignore[method-assign]
    try:
        with ThreadPoolExecutor(2) as pool, _held(model):
            f_big = pool.submit(executor.run, model, big)  # 5 chunks of 2 windows x 40
            _taken(executor, model)
            f_small = pool.submit(executor.run, model, small)
            _wait_for(lambda: _queued(executor, model) == 2)
        big_out, small_out = f_big.result(10), f_small.result(10)
    finally:
        executor.close()
    # passes: big 1 (in flight when small came), small (not served yet: first), big 2 ... 5.
    # (Read from the passes, not from the pool futures' callbacks: a pool thread may return
    # a few passes after its request was served.)
    assert passes == [[10], [1], [10], [10], [10], [10]]
    assert len(big_out) == 10
    for g, w in zip(big_out + small_out, big + small, strict=True):
        _same(g, model.predict([w])[0])


def test_a_lone_request_does_not_wait(model_cache: ModelCache, checkpoint: Path) -> None:
    model = _loaded(model_cache, checkpoint)
    executor = Executor(ExecutionConfig(batch_max_wait_s=0.5))  # a long wait, never used
    try:
        one = _inputs(1)
        executor.run(model, one)
        time.sleep(0.6)
        t0 = time.perf_counter()
        for _ in range(5):
            executor.run(model, one)
            time.sleep(0.6)  # further apart than the wait: the worker must not wait
        per_request = (time.perf_counter() - t0) / 5 - 0.6
    finally:
        executor.close()
    assert per_request < 0.25  # far below the 0.5 s wait (the model takes a few ms)


def _problem(resp: Any) -> dict[str, Any]:
    assert resp.headers["content-type"].startswith("application/problem+json")
    body: dict[str, Any] = resp.json()
    return body


def test_http_requests_are_merged_and_each_stores_its_own_run(
    make_client: Any,
    settings: Settings,
    predict_headers: dict[str, str],
    model_cache: ModelCache,
    checkpoint: Path,
) -> None:
    client: TestClient = make_client(settings.model_copy(update={"batch_max_wait_ms": 0.0}))
    model = _loaded(model_cache, checkpoint)
    executor = client.app.state.hpinn.executor  # type: ignore[attr-defined]
    bodies = [window(30, seed=50 + i) for i in range(6)]
    bad = window(30, seed=60)
    bad["psi"][7] = float(np.arctan2(*_sheave()))  # the rope along the handle: model refuses
    bodies = [*bodies[:2], bad, *bodies[2:]]
    before = count_runs(settings)
    with ThreadPoolExecutor(8) as pool, _held(model):
        lead = pool.submit(client.post, "/v1/predictions", json=bodies[0], headers=predict_headers)
        _taken(executor, model)  # request 0 reaches the worker, which waits on the held lock
        futures = [
            pool.submit(client.post, "/v1/predictions", json=b, headers=predict_headers)
            for b in bodies[1:]
        ]
        _wait_for(lambda: _queued(executor, model) == 6)
    responses = [lead.result(30)] + [f.result(30) for f in futures]
    assert [r.status_code for r in responses] == [200, 200, 422, 200, 200, 200, 200]
    assert [e["field"] for e in _problem(responses[2])["errors"]] == ["psi[7]", "r[7]"]
    served = [(b, r) for b, r in zip(bodies, responses, strict=True) if r.status_code == 200]
    assert len({r.json()["id"] for _, r in served}) == 6
    assert count_runs(settings) == (before[0] + 6, before[1] + 6)
    for body, resp in served:
        alone = client.post("/v1/predictions", json=body, headers=predict_headers).json()
        assert resp.json()["hoist_force"] == pytest.approx(alone["hoist_force"], rel=1e-5)
        stored = client.get(f"/v1/predictions/{resp.json()['id']}", headers=predict_headers)
        assert stored.json()["windows"][0]["hoist_force"] == resp.json()["hoist_force"]
    text = client.get("/metrics").text
    sizes = re.findall(r'hpinn_batch_windows_bucket\{le="([0-9.]+)"\} ([0-9.]+)', text)
    counts = {float(le): float(n) for le, n in sizes}
    # the 6 queued ones failed together (the refused one among them), then were bisected:
    # [1, 2, bad] and [3, 4, 5]; the latter is one forward pass of 3 windows
    assert counts[2.0] < counts[4.0]


def _sheave() -> tuple[float, float]:
    from hpinn.physics.config import load_shovel

    shovel = load_shovel("wk55")
    return shovel.sheave_x, -shovel.sheave_y


def test_request_size_bound_is_422(
    make_client: Any, settings: Settings, predict_headers: dict[str, str]
) -> None:
    client = make_client(settings.model_copy(update={"max_request_samples": 100}))
    resp = client.post(
        "/v1/predictions:batch",
        json={"windows": [window(60), window(60)]},
        headers=predict_headers,
    )
    assert resp.status_code == 422
    problem = _problem(resp)
    assert problem["errors"][0]["field"] == "windows"
    assert "HPINN_MAX_REQUEST_SAMPLES" in problem["detail"]
    assert client.post("/v1/predictions", json=window(60), headers=predict_headers).is_success


def test_a_full_queue_sheds_with_429_and_retry_after(
    make_client: Any,
    settings: Settings,
    predict_headers: dict[str, str],
    model_cache: ModelCache,
    checkpoint: Path,
) -> None:
    client = make_client(settings.model_copy(update={"queue_max_samples": 100}))
    model = _loaded(model_cache, checkpoint)
    executor = client.app.state.hpinn.executor
    before = count_runs(settings)
    with ThreadPoolExecutor(3) as pool, _held(model):
        running = pool.submit(
            client.post, "/v1/predictions", json=window(60), headers=predict_headers
        )
        _taken(executor, model)  # taken by the worker, which waits on the lock: queue empty
        queued = pool.submit(
            client.post, "/v1/predictions", json=window(60), headers=predict_headers
        )
        _wait_for(lambda: _queued(executor, model) == 1)
        shed = client.post("/v1/predictions", json=window(60), headers=predict_headers)
    assert shed.status_code == 429
    assert int(shed.headers["retry-after"]) >= 1
    assert "HPINN_QUEUE_MAX_SAMPLES" in _problem(shed)["detail"]
    assert running.result(30).status_code == 200 and queued.result(30).status_code == 200
    assert count_runs(settings)[0] == before[0] + 2  # the shed request stored nothing
    assert 'hpinn_shed_requests_total{reason="queue_full"} 1.0' in client.get("/metrics").text


def test_a_request_past_its_deadline_is_503_with_retry_after_and_stores_nothing(
    make_client: Any,
    settings: Settings,
    predict_headers: dict[str, str],
    model_cache: ModelCache,
    checkpoint: Path,
) -> None:
    client = make_client(settings.model_copy(update={"prediction_deadline_s": 0.3}))
    model = _loaded(model_cache, checkpoint)
    before = count_runs(settings)
    with _held(model):
        t0 = time.perf_counter()
        resp = client.post("/v1/predictions", json=window(40), headers=predict_headers)
        waited = time.perf_counter() - t0
    assert resp.status_code == 503
    assert int(resp.headers["retry-after"]) >= 1
    assert "HPINN_PREDICTION_DEADLINE_S" in _problem(resp)["detail"]
    assert 0.3 <= waited < 5
    assert count_runs(settings) == before
    ok = client.post("/v1/predictions", json=window(40), headers=predict_headers)
    assert ok.status_code == 200  # the queue works on once the model is free


def test_worker_threads_stop_with_the_app(
    make_client: Any, settings: Settings, predict_headers: dict[str, str]
) -> None:
    client = make_client(settings)
    assert client.post("/v1/predictions", json=window(20), headers=predict_headers).is_success
    executor = client.app.state.hpinn.executor
    threads = [q._thread for q in executor._queues.values()]
    assert threads and all(t.is_alive() for t in threads)
    executor.close()
    for t in threads:
        t.join(timeout=5)
    assert not any(t.is_alive() for t in threads)


def test_derivatives_are_completed_in_the_worker_over_the_merged_windows(
    model_cache: ModelCache, checkpoint: Path
) -> None:
    """Windows sent without derivatives come back from one merged pass with the derivatives
    the library computes for each alone (hpinn.inference.complete_derivatives), given ones
    kept as they were, and the predictions of each window alone."""
    model = _loaded(model_cache, checkpoint)
    executor = Executor(ExecutionConfig(batch_max_wait_s=0.0))
    plain = _inputs(3, seed=40) + _inputs(1, steps=55, seed=50)  # two lengths in one pass
    given = _inputs(1, seed=60)[0]
    psi_dot = np.full(len(np.asarray(given.psi)), 0.25)  # not what differences would give
    with_one = WindowInput(
        psi=given.psi, r=given.r, depth=given.depth, dt=given.dt, psi_dot=psi_dot
    )
    requests = [[w] for w in plain] + [[with_one]]
    alone = [model.predict(r)[0] for r in requests]
    try:
        with ThreadPoolExecutor(len(requests)) as pool, _held(model):
            first = pool.submit(executor.run_completing, model, requests[0])
            _taken(executor, model)
            rest = [pool.submit(executor.run_completing, model, r) for r in requests[1:]]
            _wait_for(lambda: _queued(executor, model) == len(requests) - 1)
        done = [first.result(10)] + [f.result(10) for f in rest]
    finally:
        executor.close()
    for request, executed, expected in zip(requests, done, alone, strict=True):
        (w,) = request
        (got,) = executed.inputs
        arrays = {"psi": np.asarray(w.psi, float), "r": np.asarray(w.r, float)}
        if w.psi_dot is not None:
            arrays["psi_dot"] = np.asarray(w.psi_dot, float)
        (reference,) = complete_derivatives([arrays], [w.dt])
        for name in ("psi_dot", "r_dot", "psi_ddot", "r_ddot"):
            np.testing.assert_allclose(getattr(got, name), reference[name], rtol=1e-12, atol=1e-12)
        _same(executed.predictions[0], expected)
    np.testing.assert_array_equal(done[-1].inputs[0].psi_dot, psi_dot)  # given: kept


def _pass_sizes(metrics: Any) -> tuple[float, float]:
    """(windows, forward passes) counted by ``hpinn_batch_windows``."""
    text = render(metrics).decode()
    found = {
        m.group(1): float(m.group(2))
        for m in re.finditer(r"^hpinn_batch_windows_(sum|count) (\S+)$", text, re.MULTILINE)
    }
    return found["sum"], found["count"]


def test_a_pass_waits_for_the_requests_the_latest_pass_answered(
    model_cache: ModelCache, checkpoint: Path
) -> None:
    """Closed-loop clients: the pass after one that answered a request waits for that
    request's client to come back (up to the wait), so the passes fill up instead of halving."""
    model = _loaded(model_cache, checkpoint)
    metrics = make_metrics()
    executor = Executor(ExecutionConfig(batch_max_wait_s=60.0), metrics)  # never reached
    requests = [_inputs(1, seed=10 * i) for i in range(4)]
    alone = [model.predict(r)[0] for r in requests]
    try:
        with ThreadPoolExecutor(4) as pool:
            with _held(model):
                first = pool.submit(executor.run, model, requests[0])
                _taken(executor, model)  # pass 1: request 0, waiting on the held lock
                queued = [pool.submit(executor.run, model, r) for r in requests[1:3]]
                _wait_for(lambda: _queued(executor, model) == 2)
            first.result(30)
            # pass 1 answered one request with two queued: the next pass takes the two and
            # waits for one more (the answered client's next request) instead of running
            _taken(executor, model, 3)
            assert executor.queue(model).forwards == 1
            back = pool.submit(executor.run, model, requests[3])
            results = [first.result(30)] + [f.result(30) for f in queued] + [back.result(30)]
    finally:
        executor.close()
    assert _pass_sizes(metrics) == (4.0, 2.0)  # passes of 1 and 3 windows, not 1, 2, 1
    for got, expected in zip(results, alone, strict=True):
        _same(got[0], expected)


def test_a_lone_client_back_to_back_never_waits_and_a_missing_client_costs_the_wait(
    model_cache: ModelCache, checkpoint: Path
) -> None:
    """A lone client's requests (each sent once the previous one is answered, so they arrive
    far faster than the wait) are predicted at once: the pass expects no one else. A pass
    whose expected request never comes runs once the wait is over."""
    model = _loaded(model_cache, checkpoint)
    metrics = make_metrics()
    executor = Executor(ExecutionConfig(batch_max_wait_s=60.0), metrics)
    try:
        with ThreadPoolExecutor(1) as pool:
            for i in range(5):  # a 60 s wait would time these out
                pool.submit(executor.run, model, _inputs(1, seed=i)).result(30)
    finally:
        executor.close()
    assert _pass_sizes(metrics) == (5.0, 5.0)

    metrics = make_metrics()
    executor = Executor(ExecutionConfig(batch_max_wait_s=0.2), metrics)
    try:
        with ThreadPoolExecutor(3) as pool:
            with _held(model):
                first = pool.submit(executor.run, model, _inputs(1, seed=1))
                _taken(executor, model)
                queued = [pool.submit(executor.run, model, _inputs(1, seed=s)) for s in (2, 3)]
                _wait_for(lambda: _queued(executor, model) == 2)
            # request 1's client does not come back: the pass of 2 runs after the wait
            assert all(len(f.result(30)) == 1 for f in [first, *queued])
    finally:
        executor.close()
    assert _pass_sizes(metrics) == (3.0, 2.0)


def test_coroutines_are_woken_once_per_pass_with_their_own_results(
    model_cache: ModelCache, checkpoint: Path
) -> None:
    """``run_async``: the worker wakes the event loop once per pass for all its requests
    (one ``call_soon_threadsafe``), each coroutine gets its own result or its own error, and
    a request past its deadline is 503 while the others are served."""
    model = _loaded(model_cache, checkpoint)
    executor = Executor(ExecutionConfig(batch_max_wait_s=0.0, deadline_s=30.0))
    requests = [_inputs(1, seed=10 * i) for i in range(6)]
    bad = _inputs(1, seed=7)
    bad[0] = WindowInput(psi=bad[0].psi, r=bad[0].r, depth=[-1.0] * 40, dt=0.1)
    alone = [model.predict(r)[0] for r in requests]
    wakes: list[int] = []

    async def main() -> list[Any]:
        loop = asyncio.get_running_loop()
        plain = loop.call_soon_threadsafe

        def counted(callback: Any, *args: Any, **kwargs: Any) -> Any:
            if args and isinstance(args[0], list):  # the executor's (not asyncio's own)
                wakes.append(len(args[0]))
            return plain(callback, *args, **kwargs)

        loop.call_soon_threadsafe = counted  # type: ignore[method-assign]
        model.lock.acquire()
        try:
            first = asyncio.ensure_future(executor.run_async(model, requests[0]))
            await asyncio.to_thread(_taken, executor, model)
            rest = [asyncio.ensure_future(executor.run_async(model, r)) for r in requests[1:]]
            rest.append(asyncio.ensure_future(executor.run_async(model, bad)))
            await asyncio.to_thread(_wait_for, lambda: _queued(executor, model) == 6)
            wakes.clear()  # asyncio.to_thread's own wake-ups
        finally:
            model.lock.release()
        return list(await asyncio.gather(first, *rest, return_exceptions=True))

    try:
        results = asyncio.run(main())
    finally:
        executor.close()
    # pass 1 (request 0) and pass 2 (the six queued: fails, bisected: 3 + 3, then 1 + 2, ...)
    assert wakes[0] == 1 and sum(wakes) == 7 and len(wakes) < 7
    assert isinstance(results[-1], InputError) and results[-1].window == 0
    for got, expected in zip(results[:-1], alone, strict=True):
        _same(got.predictions[0], expected)

    executor = Executor(ExecutionConfig(batch_max_wait_s=0.0, deadline_s=0.2))

    async def late() -> Any:
        with _held(model):
            return await asyncio.gather(
                executor.run_async(model, requests[0]), return_exceptions=True
            )

    try:
        (outcome,) = asyncio.run(late())
        served = executor.run(model, requests[1])  # the queue works on
    finally:
        executor.close()
    assert isinstance(outcome, DeadlineExceeded) and outcome.retry_after >= 1
    _same(served[0], alone[1])


def test_answered_windows_are_matched_by_arrivals_and_forgotten_after_the_horizon(
    model_cache: ModelCache, checkpoint: Path
) -> None:
    """The expected returns: an arrival matches the oldest answered windows; windows answered
    more than five waits ago are no longer waited for (a client that left costs one wait)."""
    model = _loaded(model_cache, checkpoint)
    executor = Executor(ExecutionConfig(batch_max_wait_s=0.02))
    try:
        q = executor.queue(model)
        now = time.perf_counter()
        with q._cond:
            q._answered_locked(3, now - 0.2)  # beyond 5 x 20 ms
            assert not q._expecting_locked(now)
            q._answered_locked(2, now - 0.05)
            q._answered_locked(1, now)
            assert q._expecting_locked(now)
            q._arrived_locked(2)  # matches the older entry
            assert q._expecting_locked(now) and q._expected_windows == 1
            q._arrived_locked(5)  # more than expected: nothing left, never negative
            assert not q._expecting_locked(now) and q._expected_windows == 0
    finally:
        executor.close()

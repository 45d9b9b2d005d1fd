"""The hot path's work done once per pass or per burst of requests (issue 9, seventh round):
the results of a pass finished together (``Executor.run_async``'s ``settle``,
``service.finish_predictions``), the requests of one loop iteration prepared together
(``service.prepare_predictions``), the group commit's one wake-up, the run ids — each request
still with its own outcome or its own error, the same as when it is handled alone."""

from __future__ import annotations

import asyncio
import gc
import time
import uuid
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.core import heap
from app.core.db import new_uuid
from app.core.errors import InvalidInput
from app.execution import Executed, ExecutionConfig, Executor
from app.predictions import fast, router, service
from app.predictions.schemas import PredictionRequest
from app.registry.runtime import ModelCache
from tests.app.test_execution import _held, _inputs, _loaded, _queued, _taken, _wait_for
from tests.app.test_predictions import window


def _calls(client: TestClient, headers: dict[str, str], bodies: list[dict[str, Any]]) -> Any:
    """The app's means, the served version and the calls of ``bodies`` (single windows), as
    the fast path builds them (the caches warmed by one request)."""
    assert client.post("/v1/predictions", json=bodies[0], headers=headers).status_code == 200
    state = client.app.state.hpinn  # type: ignore[attr-defined]
    means = router.service_means(state)
    stamp = state.serving._stamp
    calls = [
        router.body_call(
            PredictionRequest.model_validate(b),
            api_key_id=1,
            started=time.perf_counter(),
            stamp=stamp,
        )
        for b in bodies
    ]
    version = state.serving.cached_version(service.call_selection(calls[0], means), stamp)
    assert version is not None
    return state, means, version, calls


def _rows_alike(a: list[dict[str, Any]], b: list[dict[str, Any]]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert {k: v for k, v in x.items() if k != "run_id"} == {
            k: v for k, v in y.items() if k != "run_id"
        }


def test_a_pass_is_finished_as_each_request_alone_and_keeps_each_error(
    client: TestClient, admin_headers: dict[str, str]
) -> None:
    """``finish_predictions`` of a pass: every request's results and window rows as
    ``finish_prediction`` of it alone (drive limits, outputs, blobs), and a request whose
    outputs are not finite gets the 422 it would get alone while the others are served."""
    bodies = [window(60, seed=s) for s in range(5)]
    state, means, version, calls = _calls(client, admin_headers, bodies)
    plans = [service.prepare_prediction(c, means, session=None, version=version) for c in calls]
    executed = [
        state.executor.run_completing(p.loaded, p.inputs, p.mat, derive=p.derive) for p in plans
    ]
    bad = executed[2].predictions[0]
    spoiled = replace(bad, crowd_force=np.where(np.arange(60) == 7, np.nan, bad.crowd_force))
    executed[2] = executed[2]._replace(predictions=[spoiled])
    together = service.finish_predictions(plans, executed, model_ms=[1.0] * 5)
    for k, (plan, done) in enumerate(zip(plans, executed, strict=True)):
        if k == 2:
            with pytest.raises(InvalidInput) as alone:
                service.finish_prediction(plan, done, model_ms=1.0, defer_store=True)
            assert isinstance(together[k], InvalidInput)
            assert str(together[k]) == str(alone.value) and "sample 7" in str(alone.value)
            continue
        one = service.finish_prediction(plan, done, model_ms=1.0, defer_store=True)
        got = together[k]
        assert isinstance(got, service.PredictionOutcome)
        assert got.run.id != one.run.id  # each its own run
        _rows_alike(got.rows, one.rows)
        for a, b in zip(got.results, one.results, strict=True):
            assert a.drive_limits == b.drive_limits and a.drive_limits is not None
            np.testing.assert_array_equal(a.hoist_force, b.hoist_force)
        assert got.run.n_windows == 1 and got.run.limit_exceeded == one.run.limit_exceeded


def test_requests_prepared_together_get_their_own_plans_and_errors(
    client: TestClient, admin_headers: dict[str, str]
) -> None:
    """``prepare_predictions``: the plans of single-window requests checked together are
    those of each alone; a request with a bad window gets its own 422 (named as a single
    window's, ``r[3]``), the others are served."""
    bodies = [window(60, seed=s) for s in range(4)]
    _, means, version, calls = _calls(client, admin_headers, bodies)
    alone = [service.prepare_prediction(c, means, session=None, version=version) for c in calls]
    together = service.prepare_predictions(calls, means, version=version)
    for a, b in zip(together, alone, strict=True):
        assert isinstance(a, service.PreparedPrediction)
        assert a.loaded is b.loaded and a.derive is b.derive and a.endpoint == "single"
        assert a.run_warnings == b.run_warnings == [] and a.mat is None
        assert a.prepared[0].arrays.keys() == b.prepared[0].arrays.keys()
        for name, values in a.prepared[0].arrays.items():
            np.testing.assert_array_equal(values, b.prepared[0].arrays[name])
        assert a.prepared[0].dt == b.prepared[0].dt
    broken = window(60, seed=9)
    broken["r"][3] = -1.0
    _, _, _, more = _calls(client, admin_headers, [bodies[0], broken, bodies[1]])
    got = service.prepare_predictions(more, means, version=version)
    with pytest.raises(InvalidInput) as refused:
        service.prepare_prediction(more[1], means, session=None, version=version)
    assert isinstance(got[1], InvalidInput) and refused.value.field == "r[3]"
    assert got[1].field == "r[3]" and str(got[1]) == str(refused.value)
    assert isinstance(got[0], service.PreparedPrediction)
    assert isinstance(got[2], service.PreparedPrediction)


def test_a_pass_is_settled_once_on_the_loop_and_a_failing_settle_settles_nothing(
    model_cache: ModelCache, checkpoint: Path
) -> None:
    """``run_async(settle=...)``: one call per pass for all its requests (with each one's
    context and result), before they are woken; if it raises, each gets its plain result."""
    model = _loaded(model_cache, checkpoint)
    requests = [_inputs(1, seed=10 * i) for i in range(4)]
    calls: list[list[Any]] = []

    def settle(contexts: Any, executed: Any) -> list[Any]:
        calls.append(list(contexts))
        assert all(isinstance(e, Executed) for e in executed)
        return [("settled", c, len(e.predictions)) for c, e in zip(contexts, executed, strict=True)]

    def broken(contexts: Any, executed: Any) -> list[Any]:
        raise RuntimeError("a settle that fails")

    async def main(fn: Any, executor: Executor) -> list[Any]:
        # an executor of its own per run: its worker's ``taken`` counts this run's chunks only
        # (with one executor for both runs, the second run's ``_taken`` held from the start
        # and the worker could take all four requests in one pass: never three queued)
        with _held(model):
            first = asyncio.ensure_future(
                executor.run_async(model, requests[0], settle=fn, context=0)
            )
            await asyncio.to_thread(_taken, executor, model)
            rest = [
                asyncio.ensure_future(executor.run_async(model, r, settle=fn, context=k))
                for k, r in enumerate(requests[1:], start=1)
            ]
            await asyncio.to_thread(_wait_for, lambda: _queued(executor, model) == 3)
        return list(await asyncio.gather(first, *rest))

    outcomes = []
    for fn in (settle, broken):
        executor = Executor(ExecutionConfig(batch_max_wait_s=0.0, deadline_s=30.0))
        try:
            outcomes.append(asyncio.run(main(fn, executor)))
        finally:
            executor.close()
    done, plain = outcomes
    assert calls == [[0], [1, 2, 3]]  # one call per pass: the first alone, then the three
    assert [d.settled for d in done] == [("settled", k, 1) for k in range(4)]
    assert all(d.settled is None and len(d.predictions) == 1 for d in plain)


def test_concurrent_requests_are_prepared_and_finished_together_over_http(
    client: TestClient, admin_headers: dict[str, str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Requests that reach the loop together are prepared by one call and finished by one
    settle per pass; each is answered with its own window's results and its own stored run."""
    sizes: dict[str, list[int]] = {"prepare": [], "finish": []}
    prepare, finish = service.prepare_predictions, service.finish_predictions

    def prepared(calls: Any, *args: Any, **kwargs: Any) -> Any:
        sizes["prepare"].append(len(calls))
        return prepare(calls, *args, **kwargs)

    def finished(plans: Any, *args: Any, **kwargs: Any) -> Any:
        sizes["finish"].append(len(plans))
        return finish(plans, *args, **kwargs)

    monkeypatch.setattr(service, "prepare_predictions", prepared)
    monkeypatch.setattr(service, "finish_predictions", finished)
    bodies = [window(40, seed=s) for s in range(6)]
    client.post("/v1/predictions", json=bodies[0], headers=admin_headers)
    alone = [client.post("/v1/predictions", json=b, headers=admin_headers).json() for b in bodies]
    sizes["prepare"].clear()
    sizes["finish"].clear()
    app = client.app

    async def together() -> list[Any]:
        import httpx

        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://t") as c:
            return list(
                await asyncio.gather(
                    *[c.post("/v1/predictions", json=b, headers=admin_headers) for b in bodies]
                )
            )

    answers = client.portal.call(together)  # type: ignore[union-attr]
    assert [a.status_code for a in answers] == [200] * 6
    assert max(sizes["prepare"]) > 1 and sum(sizes["prepare"]) == 6
    assert sum(sizes["finish"]) == 6 and len(sizes["finish"]) < 6
    ids = {a.json()["id"] for a in answers}
    assert len(ids) == 6
    for got, one in zip(answers, alone, strict=True):
        np.testing.assert_allclose(got.json()["hoist_force"], one["hoist_force"], rtol=1e-9)
        stored = client.get(f"/v1/predictions/{got.json()['id']}", headers=admin_headers)
        assert stored.status_code == 200 and stored.json()["n_windows"] == 1


def test_new_uuid_is_a_random_version_4_uuid() -> None:
    seen = {new_uuid() for _ in range(5000)}
    assert len(seen) == 5000
    for text in list(seen)[:500]:
        parsed = uuid.UUID(text)
        assert parsed.version == 4 and parsed.variant == uuid.RFC_4122 and str(parsed) == text


def test_the_fast_path_builds_its_service_means_once(
    client: TestClient, admin_headers: dict[str, str]
) -> None:
    state = client.app.state.hpinn  # type: ignore[attr-defined]
    first = fast._means(state)
    assert fast._means(state) is first and first.executor is state.executor


def test_serving_collects_the_young_generation_after_more_objects(client: TestClient) -> None:
    """The started app (its lifespan settled the heap) raised the young generation's
    threshold from Python's 700 (``app.core.heap.settle_heap``, once per process)."""
    assert client.get("/readyz").status_code == 200
    assert gc.get_threshold()[0] >= heap.YOUNG_COLLECTION_THRESHOLD > 700


def test_the_fast_path_makes_the_model_selection_once_per_request(
    client: TestClient, admin_headers: dict[str, str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """A request served on the loop under its presumption makes its model selection once
    (``service.model_selection``: in the presumption; ``_serve`` reuses it), and is answered
    as before."""
    body = window(40, seed=3)
    first = client.post("/v1/predictions", json=body, headers=admin_headers)
    assert first.status_code == 200  # the key and the selection are cached now
    made: list[Any] = []
    selection = service.model_selection

    def counted(*args: Any, **kwargs: Any) -> Any:
        made.append(args)
        return selection(*args, **kwargs)

    monkeypatch.setattr(service, "model_selection", counted)
    again = client.post("/v1/predictions", json=body, headers=admin_headers)
    assert again.status_code == 200 and len(made) == 1
    np.testing.assert_allclose(again.json()["hoist_force"], first.json()["hoist_force"])

"""The hot prediction routes served outside the FastAPI stack (``app.predictions.fast``, issue
9, fourth round): the same answers, headers, metrics and stored runs as the declared routes,
served on the event loop, with the JSON written by orjson as pydantic writes it."""

from __future__ import annotations

import re
from datetime import UTC, datetime
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import inspect

from app.predictions import fast, render
from app.predictions.models import PredictionRun
from app.predictions.schemas import (
    BatchPredictionOut,
    ChannelResidual,
    DriveLimitCheck,
    DriveLimits,
    LatentInterval,
    ModelRef,
    PredictionOut,
    Residuals,
    WindowResult,
)
from app.predictions.service import window_result
from app.predictions.storage import RunRecord

WINDOW: dict[str, Any] = {
    "psi": [0.3 + 0.01 * i for i in range(20)],
    "r": [9.5 + 0.05 * i for i in range(20)],
    "depth": [0.5] * 20,
    "dt": 0.1,
}
_SECURITY = {
    "x-content-type-options": "nosniff",
    "referrer-policy": "no-referrer",
    "x-frame-options": "DENY",
    "content-security-policy": "frame-ancestors 'none'",
    "cache-control": "no-store",
}
_VARYING = {"id", "created_at", "latency_ms", "model_ms"}


@pytest.fixture
def fast_calls(monkeypatch: pytest.MonkeyPatch) -> dict[str, int]:
    """Counts of requests served by the fast path, and of those it handed to a pool thread."""
    calls = {"fast": 0, "threaded": 0}
    served, threaded = fast._predict, fast.predict_lean

    async def spy(*args: Any) -> Any:
        calls["fast"] += 1
        return await served(*args)

    def spy_threaded(*args: Any) -> Any:
        calls["threaded"] += 1
        return threaded(*args)

    monkeypatch.setattr(fast, "_predict", spy)
    monkeypatch.setattr(fast, "predict_lean", spy_threaded)
    return calls


def _keyed(headers: dict[str, str], key: str) -> dict[str, str]:
    """The same request through the declared FastAPI route (an idempotency key)."""
    return {**headers, "Idempotency-Key": key}


def _same_answer(a: Any, b: Any) -> None:
    assert a.status_code == b.status_code, (a.text, b.text)
    for name in (*_SECURITY, "content-type", "www-authenticate", "retry-after"):
        assert a.headers.get(name) == b.headers.get(name), name
    ja, jb = a.json(), b.json()
    if a.status_code == 200:
        ja = {k: v for k, v in ja.items() if k not in _VARYING}
        jb = {k: v for k, v in jb.items() if k not in _VARYING}
    assert ja == jb


def test_fast_path_answers_as_the_declared_route(
    client: TestClient, admin_headers: dict[str, str], fast_calls: dict[str, int]
) -> None:
    cases: list[tuple[str, dict[str, Any], dict[str, str]]] = [
        ("/v1/predictions", WINDOW, admin_headers),
        ("/v1/predictions:batch", {"windows": [WINDOW, {**WINDOW, "dt": 0.2}]}, admin_headers),
        ("/v1/predictions", {**WINDOW, "model": {"name": "no-such-model"}}, admin_headers),
        ("/v1/predictions", {**WINDOW, "r": WINDOW["r"][:-1]}, admin_headers),  # 422: lengths
        ("/v1/predictions", WINDOW, {}),  # 401: no key
        ("/v1/predictions", WINDOW, {"Authorization": "Bearer hpinn_00000000_nope"}),  # 401
    ]
    for i, (path, body, headers) in enumerate(cases):
        before = fast_calls["fast"]
        served = client.post(path, json=body, headers=headers)
        assert fast_calls["fast"] == before + 1, path  # served by the fast path...
        declared = client.post(path, json=body, headers=_keyed(headers, f"fast-{i}"))
        assert fast_calls["fast"] == before + 1  # ...and the keyed one by FastAPI's route
        _same_answer(served, declared)
        for name, value in _SECURITY.items():
            assert served.headers[name] == value
    assert client.post("/v1/predictions", json=WINDOW, headers={}).headers["www-authenticate"] == (
        "Bearer"
    )


def test_a_known_key_is_served_on_the_event_loop_and_its_run_stored(
    client: TestClient, admin_headers: dict[str, str], fast_calls: dict[str, int]
) -> None:
    client.post("/v1/predictions", json=WINDOW, headers=admin_headers)  # the key's first use
    threaded = fast_calls["threaded"]
    writer = client.app.state.hpinn.run_writer  # type: ignore[attr-defined]
    commits = writer.commits
    answer = client.post("/v1/predictions", json=WINDOW, headers=admin_headers)
    assert answer.status_code == 200
    assert fast_calls["threaded"] == threaded  # no pool thread: on the loop
    assert writer.commits == commits + 1  # committed (group commits) before the answer
    stored = client.get(f"/v1/predictions/{answer.json()['id']}", headers=admin_headers).json()
    assert stored["windows"][0]["hoist_force"] == answer.json()["hoist_force"]
    assert stored["endpoint"] == "single" and stored["n_windows"] == 1
    big = {"windows": [WINDOW] * (fast.LOOP_MAX_WINDOWS + 1)}  # a big batch: a pool thread
    assert client.post("/v1/predictions:batch", json=big, headers=admin_headers).status_code == 200
    assert fast_calls["threaded"] == threaded + 1


def _count(client: TestClient, route: str, status: int) -> float:
    text = client.get("/metrics").text
    pattern = (
        r'^hpinn_http_requests_total\{method="POST",route="'
        + re.escape(route)
        + r'",status="'
        + str(status)
        + r'"\} (\S+)$'
    )
    found = re.search(pattern, text, re.MULTILINE)
    return float(found.group(1)) if found else 0.0


def test_each_request_is_counted_once_under_its_route_template(
    client: TestClient, admin_headers: dict[str, str]
) -> None:
    ok, bad = _count(client, "/v1/predictions", 200), _count(client, "/v1/predictions", 422)
    client.post("/v1/predictions", json=WINDOW, headers=admin_headers)  # the fast path
    client.post("/v1/predictions", json={**WINDOW, "dt": "soon"}, headers=admin_headers)  # stack
    client.post("/v1/predictions", json={**WINDOW, "r": [1.0]}, headers=admin_headers)  # fast 422
    assert _count(client, "/v1/predictions", 200) == ok + 1
    assert _count(client, "/v1/predictions", 422) == bad + 2


def test_bodies_the_fast_path_leaves_get_the_stacks_answers(
    client: TestClient, admin_headers: dict[str, str], fast_calls: dict[str, int]
) -> None:
    nul = client.post(
        "/v1/predictions",
        content=b'{"psi": [0.1], "shovel_id": "a\\u0000b"}',
        headers={**admin_headers, "content-type": "application/json"},
    )
    assert nul.status_code == 422 and "NUL" in nul.json()["detail"]
    query = client.post("/v1/predictions?x=%00", json=WINDOW, headers=admin_headers)
    assert query.status_code == 422 and query.json()["errors"][0]["field"] == "query.x"
    text = client.post(
        "/v1/predictions", content=b"{}", headers={**admin_headers, "content-type": "text/plain"}
    )
    assert text.status_code == 415
    assert fast_calls["fast"] == 0  # none of them reached the prediction


def test_run_record_has_the_columns_of_prediction_run() -> None:
    columns = [a.key for a in inspect(PredictionRun).column_attrs]
    assert sorted(RunRecord.__dataclass_fields__) == sorted(columns)


def _result(as_arrays: bool, rng: np.random.Generator, index: int) -> WindowResult:
    n = 7
    values = rng.normal(size=(7, n)) * 10.0 ** rng.integers(-8, 17, size=(7, n))
    values[0, :4] = (1e16, -0.0, 0.1, 2.0)
    outputs = {
        "out_hoist_force": values[0].astype(np.float32),  # float32 model output, as served
        "out_crowd_force": values[1],
        "out_tangential_resistance": values[2][::-1],  # not contiguous
        "out_normal_resistance": values[3],
        "out_kinetic_energy": values[4],
        "out_potential_energy": values[5],
        "out_loaded_mass": values[6],
    }
    limits = DriveLimits.model_construct(
        exceeded=True,
        checks={
            "hoist_force": DriveLimitCheck.model_construct(
                limit=1500000, peak=np.float64(1.7e6), exceeded=np.bool_(True), first_index=3
            ),
            "crowd_speed": DriveLimitCheck.model_construct(
                limit=1.5, peak=0.25, exceeded=False, first_index=None
            ),
        },
    )
    residuals = Residuals.model_construct(
        hoist_force=ChannelResidual.model_construct(rmse=12.5, mae=3, r2=None), crowd_force=None
    )
    result = window_result(
        index=index,
        window=None,
        dt=1 if index else 0.1,  # an integer in a float field: written 1.0
        outputs=outputs,
        residuals=residuals,
        limits=limits,
        warnings=["shovel differs", "naïve ünïcode ✓"],
        shovel_id="wk55",
        cycle_id=None,
        start_index=4,
        as_arrays=as_arrays,
    )
    interval = LatentInterval.model_construct(level=0.9, lower=[1.0, 2.5], upper=[3.0, 1e300])
    return result.model_copy(update={"loaded_mass_interval": interval})


@pytest.mark.parametrize("microsecond", [0, 123456])
def test_orjson_rendering_writes_the_bytes_pydantic_writes(microsecond: int) -> None:
    created = datetime(2026, 12, 17, 2, 1, 2, microsecond, tzinfo=UTC)
    model = ModelRef(name="m", version="1", sha256="0" * 64, kind="hpinn")
    meta = {"id": "run-1", "created_at": created, "model": model, "latency_ms": 3, "model_ms": 1.5}
    for as_arrays in (True, False):
        series = _result(as_arrays, np.random.default_rng(0), 0).hoist_force
        assert isinstance(series, np.ndarray) is as_arrays
    arrays = [_result(True, np.random.default_rng(i), i) for i in range(3)]
    lists = [_result(False, np.random.default_rng(i), i) for i in range(3)]
    for a, b in zip(arrays, lists, strict=True):
        single_a = PredictionOut.model_construct(**dict(a), **meta)
        single_b = PredictionOut.model_construct(**dict(b), **meta)
        assert render.dumps(single_a) == single_b.model_dump_json().encode()
    batch_a = BatchPredictionOut.model_construct(**meta, windows=arrays, warnings=["w"])
    batch_b = BatchPredictionOut.model_construct(**meta, windows=lists, warnings=["w"])
    assert render.dumps(batch_a) == batch_b.model_dump_json().encode()


def test_construct_builds_what_model_construct_builds() -> None:
    from app.predictions.render import construct

    values = _result(False, np.random.default_rng(3), 1).__dict__
    fast_built = construct(WindowResult, **values)
    reference = WindowResult.model_construct(**values)
    assert fast_built == reference
    assert fast_built.model_fields_set == reference.model_fields_set
    assert list(fast_built.__dict__) == list(WindowResult.model_fields)
    assert fast_built.model_dump_json() == reference.model_dump_json()
    partial = construct(ModelRef, name="m", version="1", sha256="0", kind="hpinn")
    assert partial == ModelRef(name="m", version="1", sha256="0", kind="hpinn")

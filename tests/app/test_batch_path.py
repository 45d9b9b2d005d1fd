"""The batch request path (issue 9, seventh round): what a big batch's results, blobs and
rows are built by together gives what building them window by window gives."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from app.predictions.schemas import WindowIn
from app.predictions.storage import (
    decode_arrays,
    encode_window,
    encode_windows,
    limits_value,
)
from app.predictions.validation import PreparedWindow
from hpinn.inference import WindowPrediction
from hpinn.uncertainty import Interval


def _window(
    rng: np.random.Generator, n: int, *, measured: bool = False, extra: bool = False
) -> Any:
    arrays = {name: rng.normal(size=n) for name in ("psi", "r", "depth", "psi_dot", "r_dot")}
    arrays["psi_ddot"] = rng.normal(size=n)
    arrays["r_ddot"] = rng.normal(size=n)
    if extra:
        del arrays["psi_ddot"]
    forces = {"hoist_force": rng.normal(size=n)} if measured else {}
    window = WindowIn.model_construct(psi=arrays["psi"], r=arrays["r"], depth=arrays["depth"])
    prepared = PreparedWindow(arrays=arrays, measured=forces, dt=0.1, window=window)
    pred = WindowPrediction(
        hoist_force=rng.normal(size=n) * 1e6,
        crowd_force=rng.normal(size=n)[::-1],  # not contiguous
        loaded_mass=np.abs(rng.normal(size=n)),
        kinetic_energy=rng.integers(0, 9, size=n),  # integers: stored as float64
    )
    return prepared, pred


@pytest.mark.parametrize(
    "layout",
    ["uniform", "lengths differ", "one window measured", "arrays differ", "all measured"],
)
def test_blobs_written_together_are_the_bytes_of_each_window_alone(layout: str) -> None:
    rng = np.random.default_rng(5)
    windows = []
    for i in range(6):
        n = 120 + (i if layout == "lengths differ" else 0)
        measured = layout == "all measured" or (layout == "one window measured" and i == 3)
        extra = layout == "arrays differ" and i == 2
        windows.append(_window(rng, n, measured=measured, extra=extra))
    prepared = [p for p, _ in windows]
    predictions = [w for _, w in windows]
    together = encode_windows(prepared, predictions)
    assert together == [encode_window(p, w) for p, w in windows]
    decoded = decode_arrays(bytes(together[1]))  # a row of the buffer: a memoryview
    np.testing.assert_array_equal(decoded["out_crowd_force"], predictions[1].crowd_force)
    assert decoded["out_kinetic_energy"].dtype == np.float64


def test_blobs_with_intervals_are_written_window_by_window() -> None:
    rng = np.random.default_rng(6)
    windows = [_window(rng, 50) for _ in range(3)]
    iv = Interval(level=0.9, lower=np.zeros(50), upper=np.ones(50))
    with_interval = {**windows[1][1].__dict__, "intervals": {"loaded_mass": iv}}
    windows[1] = (windows[1][0], WindowPrediction(**with_interval))
    together = encode_windows([p for p, _ in windows], [w for _, w in windows])
    assert together == [encode_window(p, w) for p, w in windows]
    assert "out_loaded_mass_upper" in decode_arrays(together[1])


def test_stored_limits_are_the_records_model_dump() -> None:
    from app.predictions.limits import drive_limits_all
    from hpinn.physics.config import load_shovel

    shovel = load_shovel("wk55")
    rng = np.random.default_rng(2)
    preds = [
        WindowPrediction(
            hoist_force=rng.uniform(-1.5, 1.5, 40) * (shovel.hoist_force_max or 1.0),
            crowd_force=rng.uniform(-1, 1, 40),
        )
        for _ in range(4)
    ]
    arrays = [{"r_dot": rng.uniform(-1, 1, 40), "r_ddot": rng.uniform(-1, 1, 40)} for _ in range(4)]
    speeds = [rng.uniform(-1, 1, 40) for _ in range(4)]
    limits = drive_limits_all(preds, arrays, shovel, speeds)
    assert all(lim is not None for lim in limits)
    stored = [limits_value(lim) for lim in limits if lim]
    assert stored == [lim.model_dump() for lim in limits if lim]


def test_arrow_metadata_is_the_text_of_model_dump_json_without_the_series() -> None:
    from datetime import UTC, datetime

    from app.predictions import arrow, render
    from app.predictions.schemas import BatchPredictionOut, ModelRef
    from tests.app.test_fast_path import _result

    created = datetime(2026, 12, 17, 2, 1, 2, 5, tzinfo=UTC)
    model = ModelRef(name="m", version="1", sha256="0" * 64, kind="hpinn")
    windows = [_result(True, np.random.default_rng(i), i) for i in range(3)]
    out = BatchPredictionOut.model_construct(
        id="run-1", created_at=created, model=model, latency_ms=3, model_ms=1.5,
        windows=windows, warnings=["w"],
    )  # fmt: skip
    excluded: dict[str, Any] = dict.fromkeys(arrow.OUTPUT_ARRAYS, True)
    excluded |= {f"{name}_interval": {"lower", "upper"} for name in arrow.INTERVAL_LATENTS}
    reference = out.model_dump_json(exclude={"windows": {"__all__": excluded}}).encode()
    assert render.dumps(out, omit=arrow._METADATA_OMITS) == reference
    assert b'"loaded_mass_interval":{"level":0.9,' in reference  # the level is kept


def test_arrow_windows_are_what_model_construct_builds() -> None:
    import pyarrow as pa

    from app.predictions import arrow
    from benchmarks.bench_api import _arrow_payload

    rng = np.random.default_rng(4)
    bodies = [
        {"psi": rng.uniform(0.2, 0.5, 9).tolist(), "r": rng.uniform(1, 2, 9).tolist(),
         "depth": rng.uniform(0, 1, 9).tolist(), "dt": 0.1, "shovel_id": "s", "cycle_id": f"c{i}"}
        for i in range(3)
    ]  # fmt: skip
    decoded = arrow.read_batch(_arrow_payload(bodies))
    for window, body in zip(decoded.windows, bodies, strict=True):
        given = {k: np.asarray(v) if isinstance(v, list) else v for k, v in body.items()}
        reference = WindowIn.model_construct(**given)
        assert list(window.__dict__) == list(reference.__dict__)
        assert window.model_fields_set == reference.model_fields_set
        assert window.__pydantic_extra__ == reference.__pydantic_extra__
        assert window.__pydantic_private__ == reference.__pydantic_private__
        for name, value in reference.__dict__.items():
            np.testing.assert_array_equal(window.__dict__[name], value)
    assert pa is not None


def test_uniform_windows_are_collected_as_one_by_one(settings: Any) -> None:
    from app.core.errors import InvalidInput
    from app.predictions import validation

    rng = np.random.default_rng(8)
    n = 12

    def body(i: int, **changes: Any) -> WindowIn:
        values = {
            "psi": rng.uniform(0.2, 0.5, n).tolist(), "r": rng.uniform(1, 2, n).tolist(),
            "depth": rng.uniform(0, 1, n).tolist(), "dt": 0.1, "start_index": i,
            "hoist_force": rng.uniform(1e5, 2e5, n).tolist(),
        }  # fmt: skip
        return WindowIn.model_validate({**values, **changes})

    windows = [body(i) for i in range(5)]
    uniform = validation._collect_uniform(windows, settings)
    assert uniform is not None
    collected, dts = uniform
    for (arrays, forces), dt, w in zip(collected, dts, windows, strict=True):
        alone = validation._collect(w, prefix="", settings=settings)
        assert arrays.keys() == alone[0].keys() and forces.keys() == alone[1].keys()
        for name in arrays:
            np.testing.assert_array_equal(arrays[name], alone[0][name])
        np.testing.assert_array_equal(forces["hoist_force"], alone[1]["hoist_force"])
        assert dt == validation._sampling_interval(w, prefix="")
    # anything else is left to the one-by-one checks, which name the first refusal
    short = [*windows[:2], body(2, psi=[0.3] * 3, r=[1.0] * 3, depth=[0.0] * 3, hoist_force=None)]
    assert validation._collect_uniform(short, settings) is None
    timed = [*windows[:2], body(2, dt=None, t=[0.1 * k for k in range(n)])]
    assert validation._collect_uniform(timed, settings) is None
    with pytest.raises(InvalidInput) as caught:
        validation.prepare_windows(short, batch=True, settings=settings, bounds=None)
    assert caught.value.field == "windows[2].psi"


def test_collector_pauses_are_counted_and_restore_the_collector() -> None:
    import gc

    from app.core.heap import PAUSE_COLLECTIONS_WINDOWS, collections_paused

    assert gc.isenabled()
    with collections_paused(PAUSE_COLLECTIONS_WINDOWS - 1):
        assert gc.isenabled()  # a small request: not paused
    with collections_paused(PAUSE_COLLECTIONS_WINDOWS):
        assert not gc.isenabled()
        with collections_paused(1024):  # nested (another thread's big request): counted
            assert not gc.isenabled()
        assert not gc.isenabled()  # the outer pause still holds
    assert gc.isenabled()
    gc.disable()  # disabled by someone else: left disabled
    try:
        with collections_paused(1024):
            assert not gc.isenabled()
        assert not gc.isenabled()
    finally:
        gc.enable()


def test_a_big_batch_is_parsed_and_served_with_the_collector_paused(
    client: Any, admin_headers: dict[str, str], monkeypatch: pytest.MonkeyPatch
) -> None:
    import gc

    from app.core import heap
    from app.predictions import service
    from app.predictions.schemas import BatchPredictionRequest
    from tests.app.test_serving_path import WINDOW

    seen: dict[str, list[bool]] = {"parse": [], "finish": []}
    parse = BatchPredictionRequest.model_validate_json.__func__  # type: ignore[attr-defined]
    finish = service.finish_prediction

    def parsed(cls: Any, *args: Any, **kwargs: Any) -> Any:
        seen["parse"].append(gc.isenabled())
        return parse(cls, *args, **kwargs)

    def finished(*args: Any, **kwargs: Any) -> Any:
        seen["finish"].append(gc.isenabled())
        return finish(*args, **kwargs)

    monkeypatch.setattr(BatchPredictionRequest, "model_validate_json", classmethod(parsed))
    monkeypatch.setattr(service, "finish_prediction", finished)
    body = {"windows": [WINDOW] * heap.PAUSE_COLLECTIONS_WINDOWS}
    small = client.post("/v1/predictions:batch", json={"windows": [WINDOW] * 9},
                        headers=admin_headers)  # fmt: skip
    assert small.status_code == 200, small.text
    assert seen == {"parse": [True], "finish": [True]}  # below both thresholds: not paused
    monkeypatch.setattr(heap, "PAUSE_COLLECTIONS_BYTES", 1024)
    big = client.post("/v1/predictions:batch", json=body, headers=admin_headers)
    assert big.status_code == 200, big.text
    assert seen == {"parse": [True, False], "finish": [True, False]}
    assert gc.isenabled()


def test_window_records_are_what_model_construct_builds() -> None:
    from app.predictions.schemas import WindowResult
    from tests.app.test_fast_path import _result

    for as_arrays in (True, False):
        built = _result(as_arrays, np.random.default_rng(1), 2)
        reference = WindowResult.model_construct(**built.__dict__)
        assert list(built.__dict__) == list(WindowResult.model_fields)
        assert built.model_fields_set == reference.model_fields_set
        from app.predictions import render

        assert render.dumps(built) == render.dumps(reference)


def test_a_big_requests_pause_lasts_from_its_body_to_its_response() -> None:
    import asyncio
    import gc

    from app.core.heap import PAUSE_COLLECTIONS_BYTES, BodyPause

    def scope(size: int) -> dict[str, Any]:
        return {"headers": [(b"content-length", str(size).encode())]}

    seen: list[tuple[str, bool]] = []

    async def receive_from(chunks: list[dict[str, Any]]) -> dict[str, Any]:
        return chunks.pop(0)

    async def send(message: dict[str, Any]) -> None:
        seen.append((message["type"], gc.isenabled()))

    async def request(size: int) -> None:
        chunks = [
            {"type": "http.request", "body": b"a", "more_body": True},
            {"type": "http.request", "body": b"b", "more_body": False},
        ]
        with BodyPause(scope(size)) as pause:
            receive, sending = pause.receive(lambda: receive_from(chunks)), pause.send(send)
            await receive()
            seen.append(("first chunk", gc.isenabled()))  # a slow upload: not paused yet
            await receive()
            seen.append(("whole body", gc.isenabled()))
            await sending({"type": "http.response.start"})
            await sending({"type": "http.response.body"})  # a slow reader: not paused
        seen.append(("after", gc.isenabled()))

    asyncio.run(request(PAUSE_COLLECTIONS_BYTES))
    assert seen == [
        ("first chunk", True), ("whole body", False), ("http.response.start", True),
        ("http.response.body", True), ("after", True),
    ]  # fmt: skip
    seen.clear()
    asyncio.run(request(PAUSE_COLLECTIONS_BYTES - 1))  # a small body: never paused
    assert all(enabled for _, enabled in seen)


def _limited_batch(n: int) -> tuple[Any, list[Any], list[dict[str, Any]]]:
    """A batch response of ``n`` windows with drive limits (as a pass builds them) and the
    windows' rows."""
    from datetime import UTC, datetime

    from app.predictions import storage
    from app.predictions.limits import drive_limits_all
    from app.predictions.schemas import BatchPredictionOut, ModelRef
    from app.predictions.service import window_result
    from hpinn.physics.config import load_shovel

    shovel = load_shovel("wk55")
    rng = np.random.default_rng(9)
    windows = [_window(rng, 30) for _ in range(n)]
    preds = [w for _, w in windows]
    for i, w in enumerate(preds):  # every other window past the hoist force limit
        scale = 1.2 if i % 2 else 0.8
        w.hoist_force[:] = rng.uniform(-scale, scale, 30) * (shovel.hoist_force_max or 1.0)
    arrays = [p.arrays for p, _ in windows]
    for a in arrays:  # within the crowd's limits
        a["r_dot"] *= 1e-3
        a["r_ddot"] *= 1e-3
    speeds = [rng.uniform(-1, 1, 30) * 1e-3 for _ in range(n)]
    limits = drive_limits_all(preds, arrays, shovel, speeds)
    results = [
        window_result(
            index=i, window=p.window, dt=p.dt, outputs=w, residuals=None, limits=lim,
            warnings=["w"], as_arrays=True,
        )
        for i, ((p, w), lim) in enumerate(zip(windows, limits, strict=True))
    ]  # fmt: skip
    rows = [
        storage.window_row(run_id="run-1", prepared=p, pred=w, result=r)
        for (p, w), r in zip(windows, results, strict=True)
    ]
    out = BatchPredictionOut.model_construct(
        id="run-1", created_at=datetime(2026, 12, 17, tzinfo=UTC),
        model=ModelRef(name="m", version="1", sha256="0" * 64, kind="hpinn"),
        latency_ms=3.0, model_ms=1.5, windows=results, warnings=[],
    )  # fmt: skip
    return out, results, rows


def test_stored_limits_text_is_what_the_response_and_json_write() -> None:
    import json

    import orjson

    from app.core.json_text import StoredJSON
    from app.predictions import render
    from app.predictions.storage import stored_limits
    from tests.app.test_fast_path import _result

    _, results, rows = _limited_batch(5)
    assert any(r.drive_limits.exceeded for r in results)
    assert not all(r.drive_limits.exceeded for r in results)
    for result, row in zip(results, rows, strict=True):
        stored = row["limits"]
        assert type(stored) is StoredJSON and stored.text is not None
        assert stored == result.drive_limits.model_dump()  # the value, as before
        assert json.loads(stored.text) == json.loads(json.dumps(stored))  # read back the same
        assert stored.text.encode() == render.dumps(result.drive_limits)  # the response's text
        assert stored.text.encode() == orjson.dumps(result.drive_limits.model_dump())
    # an integer limit, numpy scalars: no text (the serializer and the walk write them)
    odd = _result(True, np.random.default_rng(1), 0).drive_limits
    assert odd is not None and stored_limits(odd).text is None
    assert stored_limits(odd) == limits_value(odd)


def test_responses_written_with_the_stored_limits_text_are_the_same_bytes() -> None:
    from app.predictions import arrow, render, router
    from app.predictions.service import PredictionOutcome
    from app.predictions.storage import RunRecord, limits_fragments

    out, results, rows = _limited_batch(4)
    fragments = limits_fragments(results, rows)
    assert len(fragments) == 4
    assert render.dumps(out, fragments=fragments) == render.dumps(out)
    metadata = arrow.write_batch(out, fragments=fragments)
    assert metadata == arrow.write_batch(out)
    # the route's rendering takes the rows' text (a text marked here to see it used)
    rows[2]["limits"].text = rows[2]["limits"].text.replace('{"exceeded"', '{ "exceeded"', 1)
    run = RunRecord(
        id=out.id, created_at=out.created_at, endpoint="batch", model_version_id=1,
        model_name="m", model_version="1", model_sha256="0" * 64, model_kind="hpinn",
        api_key_id=None, latency_ms=3.0, model_ms=1.5, n_windows=4, n_steps=120,
        material=None, limit_exceeded=None, warnings=None, idempotency_key=None,
        request_sha256=None,
    )  # fmt: skip
    outcome = PredictionOutcome(run=run, model=out.model, results=results, rows=rows, stored=False)
    body = bytes(router.render_outcome(outcome).body)
    assert body.count(b'{ "exceeded"') == 1
    reference = render.dumps(router.to_batch_response(outcome))
    assert body.replace(b'{ "exceeded"', b'{"exceeded"') == reference


def test_a_uniform_batch_is_stored_and_read_back_as_it_was_answered(
    client: Any, predict_headers: dict[str, str], settings: Any
) -> None:
    """The blobs written together (rows of one buffer) and the limits' written text, stored
    by the group commits and read back by the GET route and from the table, on SQLite and
    PostgreSQL."""
    from sqlalchemy import select

    from app.core.db import make_engine
    from app.predictions.models import PredictionWindow
    from tests.app.test_predictions import window

    windows = [window(40, seed=s, cycle_id=f"u-{s}") for s in range(4)]
    resp = client.post("/v1/predictions:batch", json={"windows": windows}, headers=predict_headers)
    assert resp.status_code == 200, resp.text
    out = resp.json()
    assert all(w["drive_limits"] is not None for w in out["windows"])
    run = client.get(f"/v1/predictions/{out['id']}", headers=predict_headers).json()
    assert len(run["windows"]) == 4
    for answered, stored, sent in zip(out["windows"], run["windows"], windows, strict=True):
        assert stored["drive_limits"] == answered["drive_limits"]
        assert stored["hoist_force"] == answered["hoist_force"]
        assert stored["inputs"]["psi"] == sent["psi"]
    engine = make_engine(settings.database_url)
    try:
        with engine.connect() as conn:
            rows = conn.execute(
                select(PredictionWindow.arrays, PredictionWindow.limits)
                .where(PredictionWindow.run_id == out["id"])
                .order_by(PredictionWindow.position)
            ).all()
    finally:
        engine.dispose()
    for (blob, limits), answered in zip(rows, out["windows"], strict=True):
        assert isinstance(blob, bytes)
        decoded = decode_arrays(blob)
        assert decoded["out_hoist_force"].tolist() == answered["hoist_force"]
        assert limits == answered["drive_limits"]

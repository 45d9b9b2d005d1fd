"""The service path of issue 9, third round: group commits of prediction runs
(``app.predictions.writer``), the request-path caches of keys and model selections
(``app.core.serving``) and the JSON routes served in front of the stack
(``app.predictions.fast``; more in ``test_fast_path.py``) — each keeping its contract:
one durable run per answered request, revocations and alias moves effective at once (in
this app and in another replica), FastAPI's own answers for invalid bodies."""

from __future__ import annotations

import threading
import time
import uuid
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from app.core.db import utcnow
from app.core.settings import Settings
from app.predictions.models import PredictionRun, PredictionWindow
from tests.app.conftest import RunStore

WINDOW: dict[str, Any] = {
    "psi": [0.3 + 0.01 * i for i in range(20)],
    "r": [9.5 + 0.05 * i for i in range(20)],
    "depth": [0.5] * 20,
    "dt": 0.1,
}


def _files(checkpoint: Path) -> dict[str, Any]:
    return {
        "manifest": ("manifest.json", (checkpoint / "manifest.json").read_bytes()),
        "weights": ("model.safetensors", (checkpoint / "model.safetensors").read_bytes()),
    }


def _upload(
    client: TestClient, headers: dict[str, str], checkpoint: Path, name: str, **data: str
) -> Any:
    resp = client.post(
        "/v1/models", files=_files(checkpoint), data={"name": name, **data}, headers=headers
    )
    assert resp.status_code == 201, resp.text
    return resp.json()


def _run(version_id: int, run_id: str | None = None) -> PredictionRun:
    return PredictionRun(
        id=run_id or str(uuid.uuid4()),
        endpoint="single",
        model_version_id=version_id,
        model_name="m",
        model_version="1",
        model_sha256="0" * 64,
        model_kind="hpinn",
        api_key_id=None,
        latency_ms=1.0,
        model_ms=0.5,
        n_windows=1,
        n_steps=3,
        material=None,
        limit_exceeded=None,
        warnings=None,
        idempotency_key=None,
        request_sha256=None,
        created_at=utcnow(),
    )


def _row(run_id: str) -> dict[str, Any]:
    return dict(
        run_id=run_id,
        position=0,
        shovel_id=None,
        cycle_id=None,
        start_index=None,
        n_steps=3,
        dt=0.1,
        arrays=b"blob",
        hoist_rmse=None,
        hoist_mae=None,
        hoist_r2=None,
        crowd_rmse=None,
        crowd_mae=None,
        crowd_r2=None,
        limits=None,
        limit_exceeded=None,
        warnings=None,
    )


def test_concurrent_runs_are_committed_together_and_each_is_durable_on_return(
    run_store: RunStore,
) -> None:
    _, factory, version_id, writer = run_store
    release = threading.Event()
    seen: dict[str, bool] = {}
    errors: list[BaseException] = []

    def request(run: PredictionRun) -> None:
        release.wait()
        try:
            writer.store(run, [_row(run.id)])
            with factory() as s:  # committed when store returns: visible to another session
                seen[run.id] = s.get(PredictionRun, run.id) is not None
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)

    runs = [_run(version_id) for _ in range(24)]
    threads = [threading.Thread(target=request, args=(r,)) for r in runs]
    for t in threads:
        t.start()
    release.set()
    for t in threads:
        t.join()
    writer.close()
    assert not errors
    assert seen == {r.id: True for r in runs}
    assert writer.commits < len(runs)  # grouped: fewer transactions than runs
    with factory() as s:
        windows = s.scalar(
            select(func.count())
            .select_from(PredictionWindow)
            .where(PredictionWindow.run_id.in_([r.id for r in runs]))
        )
    assert windows == len(runs)


def test_a_failing_run_fails_alone_and_the_others_of_its_group_are_stored(
    run_store: RunStore,
) -> None:
    _, factory, version_id, writer = run_store
    duplicate = str(uuid.uuid4())
    good = [_run(version_id) for _ in range(6)]
    writer.store(_run(version_id, duplicate), [_row(duplicate)])  # stored first
    bad = _run(version_id, duplicate)  # the same primary key again: its insert must fail
    outcome: dict[str, BaseException | None] = {}
    release = threading.Event()

    def request(run: PredictionRun, tag: str) -> None:
        release.wait()
        try:
            writer.store(run, [_row(run.id)])
            outcome[tag] = None
        except Exception as exc:
            outcome[tag] = exc

    threads = [threading.Thread(target=request, args=(r, r.id)) for r in good]
    threads.append(threading.Thread(target=request, args=(bad, "bad")))
    for t in threads:
        t.start()
    release.set()
    for t in threads:
        t.join()
    writer.close()
    assert outcome["bad"] is not None
    assert all(outcome[r.id] is None for r in good)
    with factory() as s:
        stored = s.scalars(
            select(PredictionRun.id).where(PredictionRun.id.in_([r.id for r in good]))
        ).all()
    assert sorted(stored) == sorted(r.id for r in good)


def test_predictions_are_stored_with_their_own_ids_and_counted_in_metrics(
    client: TestClient, admin_headers: dict[str, str]
) -> None:
    answers: list[dict[str, Any]] = []
    lock = threading.Lock()

    def post() -> None:
        resp = client.post("/v1/predictions", json=WINDOW, headers=admin_headers)
        assert resp.status_code == 200, resp.text
        with lock:
            answers.append(resp.json())

    threads = [threading.Thread(target=post) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    ids = {a["id"] for a in answers}
    assert len(ids) == 8
    for answer in answers:
        stored = client.get(f"/v1/predictions/{answer['id']}", headers=admin_headers)
        assert stored.status_code == 200
        assert stored.json()["windows"][0]["hoist_force"] == pytest.approx(answer["hoist_force"])
        # the derivatives completed in the model's worker are the ones stored
        assert len(stored.json()["windows"][0]["inputs"]["psi_dot"]) == len(WINDOW["psi"])
    metrics = client.get("/metrics").text
    assert "hpinn_commit_runs_count" in metrics


def test_revoked_key_is_refused_by_the_next_single_window_prediction(
    client: TestClient, admin_headers: dict[str, str]
) -> None:
    created = client.post(
        "/v1/keys", json={"scope": "predict", "name": "revoked soon"}, headers=admin_headers
    ).json()
    headers = {"Authorization": f"Bearer {created['key']}"}
    assert client.post("/v1/predictions", json=WINDOW, headers=headers).status_code == 200
    assert client.post("/v1/predictions", json=WINDOW, headers=headers).status_code == 200
    assert client.delete(f"/v1/keys/{created['id']}", headers=admin_headers).status_code == 200
    refused = client.post("/v1/predictions", json=WINDOW, headers=headers)
    assert refused.status_code == 401
    assert refused.json()["detail"] == "the API key is unknown or revoked"
    wrong = {"Authorization": "Bearer hpinn_00000000_" + "x" * 40}
    assert client.post("/v1/predictions", json=WINDOW, headers=wrong).status_code == 401
    assert client.post("/v1/predictions", json=WINDOW).status_code == 401


def test_an_alias_moved_by_another_replica_is_served_at_the_next_request_and_stored_once(
    client: TestClient,
    make_client: Any,
    settings: Settings,
    admin_headers: dict[str, str],
    checkpoint: Path,
    other_checkpoint: Path,
) -> None:
    replica = make_client(settings)  # a second app on the same database
    name = f"m-{uuid.uuid4().hex[:10]}"
    _upload(client, admin_headers, checkpoint, name, version="1", aliases="production")
    _upload(client, admin_headers, other_checkpoint, name, version="2")
    body = {**WINDOW, "model": {"name": name}}
    for _ in range(2):  # cached in this app now
        assert (
            client.post("/v1/predictions", json=body, headers=admin_headers).json()["model"][
                "version"
            ]
            == "1"
        )
    moved = replica.put(
        f"/v1/models/{name}/aliases/production", json={"version": "2"}, headers=admin_headers
    )
    assert moved.status_code == 200
    served = client.post("/v1/predictions", json=body, headers=admin_headers).json()
    assert served["model"]["version"] == "2"
    batch = client.post(
        "/v1/predictions:batch", json={"windows": [WINDOW], "model": {"name": name}},
        headers=admin_headers,
    )  # fmt: skip
    assert batch.json()["model"]["version"] == "2"
    state = client.app.state.hpinn  # type: ignore[attr-defined]
    with state.session_factory() as session:
        stored = session.scalars(
            select(PredictionRun.model_version).where(PredictionRun.model_name == name)
        ).all()
    # one run per answered request: the try presumed on the old version was not stored
    assert sorted(stored) == ["1", "1", "2", "2"]


def test_invalid_bodies_get_fastapi_answers_from_the_lean_route(
    client: TestClient, admin_headers: dict[str, str]
) -> None:
    bad = client.post("/v1/predictions", json={**WINDOW, "dt": "soon"}, headers=admin_headers)
    assert bad.status_code == 422
    assert [e["field"] for e in bad.json()["errors"]] == ["dt"], bad.json()
    broken = client.post(
        "/v1/predictions",
        content=b'{"psi": [0.1,',
        headers={**admin_headers, "content-type": "application/json"},
    )
    assert broken.status_code == 422
    keyed = client.post(
        "/v1/predictions", json=WINDOW, headers={**admin_headers, "Idempotency-Key": "k-1"}
    )
    again = client.post(
        "/v1/predictions", json=WINDOW, headers={**admin_headers, "Idempotency-Key": "k-1"}
    )
    assert keyed.status_code == again.status_code == 200
    assert again.headers.get("Idempotent-Replayed") == "true"
    assert again.json()["id"] == keyed.json()["id"]


def test_sqlite_wal_is_checkpointed_by_its_own_thread_not_by_commits(
    client: TestClient, settings: Settings, admin_headers: dict[str, str]
) -> None:
    if not settings.is_sqlite:
        pytest.skip("SQLite only: PostgreSQL has no WAL file of the service's")
    state = client.app.state.hpinn  # type: ignore[attr-defined]
    assert state.checkpointer is not None
    with state.engine.connect() as connection:  # the service's connections do not checkpoint
        assert connection.exec_driver_sql("PRAGMA wal_autocheckpoint").scalar() == 0
    before, pokes = state.checkpointer.checkpoints, state.checkpointer.pokes
    assert client.post("/v1/predictions", json=WINDOW, headers=admin_headers).status_code == 200
    assert state.checkpointer.pokes > pokes  # the run's commit woke the checkpointer...
    # ...which checkpoints soon (on a loaded machine its connection may first wait for the
    # busy timeout, 30 s, behind another connection's lock)
    deadline = time.monotonic() + 45
    while state.checkpointer.checkpoints == before:
        assert time.monotonic() < deadline, "no checkpoint after a commit"
        time.sleep(0.01)


def test_hoist_speed_computed_in_the_worker_equals_the_direct_computation(
    client: TestClient, admin_headers: dict[str, str], checkpoint: Path
) -> None:
    import json

    import numpy as np

    from app.predictions.limits import hoist_speeds
    from app.predictions.validation import PreparedWindow
    from hpinn.physics.config import ShovelConfig

    shovel = ShovelConfig.from_dict(
        json.loads((checkpoint / "manifest.json").read_text())["shovel"], source="test"
    )
    assert shovel.hoist_speed_max is not None  # the check is on: the worker computes it
    answer = client.post("/v1/predictions", json=WINDOW, headers=admin_headers).json()
    stored = client.get(f"/v1/predictions/{answer['id']}", headers=admin_headers).json()
    inputs = stored["windows"][0]["inputs"]
    arrays = {k: np.asarray(inputs[k], dtype=np.float64) for k in ("psi", "r", "psi_dot", "r_dot")}
    window = PreparedWindow(arrays=arrays, measured={}, dt=0.1, window=None)  # type: ignore[arg-type]
    (speed,) = hoist_speeds([window], shovel)
    check = answer["drive_limits"]["checks"]["hoist_speed"]
    assert check["peak"] == pytest.approx(float(np.abs(speed).max()), rel=1e-12)


def _v2_body(windows: int = 2) -> dict[str, Any]:
    n = len(WINDOW["psi"])
    return {
        "inputs": [
            {
                "name": name,
                "datatype": "FP64",
                "shape": [windows, n],
                "data": WINDOW[name] * windows,
            }
            for name in ("psi", "r", "depth")
        ]
        + [{"name": "dt", "datatype": "FP64", "shape": [windows], "data": [0.1] * windows}]
    }


def test_v2_infer_stores_its_run_through_the_group_writer(
    client: TestClient, admin_headers: dict[str, str]
) -> None:
    writer = client.app.state.hpinn.run_writer  # type: ignore[attr-defined]
    before = writer.commits
    resp = client.post("/v2/models/test-hpinn/infer", json=_v2_body(), headers=admin_headers)
    assert resp.status_code == 200, resp.text
    assert writer.commits == before + 1  # committed by the run writer, as /v1's runs are
    run_id = resp.json()["parameters"]["prediction_id"]
    stored = client.get(f"/v1/predictions/{run_id}", headers=admin_headers)
    assert stored.status_code == 200 and stored.json()["n_windows"] == 2
    hoist = next(o for o in resp.json()["outputs"] if o["name"] == "hoist_force")["data"]
    assert stored.json()["windows"][1]["hoist_force"] == pytest.approx(hoist[len(WINDOW["psi"]) :])


def test_json_batches_are_parsed_once_by_the_fast_path_with_fastapis_answers_otherwise(
    client: TestClient, admin_headers: dict[str, str], monkeypatch: pytest.MonkeyPatch
) -> None:
    import app.predictions.fast as fast_path

    lean_calls: list[int] = []
    lean = fast_path._predict

    async def spy(state: Any, request: Any, body: Any, started: float) -> Any:
        lean_calls.append(len(body.windows))
        return await lean(state, request, body, started)

    monkeypatch.setattr(fast_path, "_predict", spy)
    body = {"windows": [WINDOW, {**WINDOW, "dt": 0.2}]}
    fast = client.post("/v1/predictions:batch", json=body, headers=admin_headers)
    assert fast.status_code == 200, fast.text
    assert lean_calls == [2]
    keyed = client.post(  # an idempotency key: the declared FastAPI route
        "/v1/predictions:batch", json=body, headers={**admin_headers, "Idempotency-Key": "b-1"}
    )
    assert keyed.status_code == 200 and lean_calls == [2]
    for a, b in zip(fast.json()["windows"], keyed.json()["windows"], strict=True):
        assert a["hoist_force"] == pytest.approx(b["hoist_force"])
        assert a["drive_limits"] == b["drive_limits"]
    assert fast.json()["id"] != keyed.json()["id"]
    assert (
        client.get(f"/v1/predictions/{fast.json()['id']}", headers=admin_headers).json()[
            "n_windows"
        ]
        == 2
    )
    bad = client.post(
        "/v1/predictions:batch",
        json={"windows": [WINDOW, {**WINDOW, "dt": "soon"}]},
        headers=admin_headers,
    )
    assert bad.status_code == 422 and lean_calls == [2]
    assert [e["field"] for e in bad.json()["errors"]] == ["windows[1].dt"], bad.json()


def test_non_finite_outputs_are_found_in_one_pass_and_the_window_is_named() -> None:
    import numpy as np

    from app.core.errors import InvalidInput
    from app.predictions.service import _check_all_outputs
    from hpinn.inference import WindowPrediction

    def pred(bad: int | None = None, n: int = 6) -> WindowPrediction:
        hoist = np.ones(n)
        if bad is not None:
            hoist[bad] = np.nan
        return WindowPrediction(hoist_force=hoist, crowd_force=np.ones(n), loaded_mass=np.ones(n))

    _check_all_outputs([pred(), pred(), pred()], batch=True)  # all finite: no error
    with pytest.raises(InvalidInput) as caught:
        _check_all_outputs([pred(), pred(), pred(bad=4)], batch=True)
    assert caught.value.field == "windows[2]" and "sample 4" in str(caught.value)
    with pytest.raises(InvalidInput) as single:
        _check_all_outputs([pred(bad=0)], batch=False)
    assert single.value.field == "body"


def _windows_in(n: int = 6, **changes: Any) -> list[Any]:
    from app.predictions.schemas import WindowIn

    windows = [dict(WINDOW, dt=0.1 + 0.01 * i) for i in range(n)]
    for key, value in changes.items():  # "w3_psi_dot": [...] sets window 3's psi_dot
        index, name = key[1:].split("_", 1)
        windows[int(index)][name] = value
    return [WindowIn.model_validate(w) for w in windows]


def test_batch_sample_checks_run_once_over_the_batch_and_refuse_like_one_by_one(
    settings: Settings, monkeypatch: pytest.MonkeyPatch
) -> None:
    import numpy as np

    import app.predictions.validation as validation
    from app.core.errors import InvalidInput
    from hpinn.physics.bounds import check_window as bounds_check_window
    from hpinn.physics.config import load_shovel

    bounds = validation.bounds_for(load_shovel("wk55"), settings)
    calls: list[int] = []
    check = bounds_check_window

    def counted(arrays: Any, dt: float, b: Any) -> Any:
        calls.append(len(arrays["psi"]))
        return check(arrays, dt, b)

    monkeypatch.setattr(validation, "check_window", counted)
    good = _windows_in()
    together = validation.prepare_windows(good, batch=True, settings=settings, bounds=bounds)
    assert calls == [6 * len(WINDOW["psi"])]  # one pass over the concatenated samples
    for i, (p, w) in enumerate(zip(together, good, strict=True)):
        alone = validation.prepare_window(
            w, prefix=f"windows[{i}].", settings=settings, bounds=bounds
        )
        assert p.dt == alone.dt and p.arrays.keys() == alone.arrays.keys()
        for name in p.arrays:
            np.testing.assert_array_equal(p.arrays[name], alone.arrays[name])

    n = len(WINDOW["psi"])
    cases = [
        # a bound broken in window 4, geometry in window 2: window 2 is named
        (_windows_in(w4_psi_dot=[50.0] * n, w2_r=[-1.0] * n), "windows[2].r[0]"),
        (_windows_in(w4_psi_dot=[0.0] * 5 + [50.0] * (n - 5)), "windows[4].psi_dot[5]"),
        # a sample check of window 0 comes before the dt of window 1
        (_windows_in(w0_depth=[1e6] * n, w1_dt=1e-9), "windows[0].depth[0]"),
        (_windows_in(w3_dt=50.0), "windows[3].dt"),
    ]
    for windows, field in cases:
        with pytest.raises(InvalidInput) as caught:
            validation.prepare_windows(windows, batch=True, settings=settings, bounds=bounds)
        assert caught.value.field == field
        for i, w in enumerate(windows):  # the same refusal as checking them in order
            try:
                validation.prepare_window(
                    w, prefix=f"windows[{i}].", settings=settings, bounds=bounds
                )
            except InvalidInput as exc:
                assert exc.field == field and str(exc) == str(caught.value)
                break


def test_drive_limits_of_a_pass_equal_the_per_window_checks() -> None:
    import numpy as np

    from app.predictions.limits import drive_limits, drive_limits_all
    from hpinn.inference import WindowPrediction
    from hpinn.physics.config import load_shovel

    shovel = load_shovel("wk55")
    assert shovel.hoist_force_max is not None and shovel.crowd_speed_max is not None
    rng = np.random.default_rng(3)
    preds, arrays, speeds = [], [], []
    for i in range(7):
        n = 10 + i
        scale = 1.3 if i % 3 == 0 else 0.5  # some windows past the limits, some not
        preds.append(
            WindowPrediction(
                hoist_force=rng.uniform(-1, 1, n) * scale * shovel.hoist_force_max,
                crowd_force=rng.uniform(-1, 1, n) * scale * (shovel.crowd_force_max or 1.0),
            )
        )
        arrays.append(
            {
                "r_dot": rng.uniform(-1, 1, n) * scale * shovel.crowd_speed_max,
                "r_ddot": rng.uniform(-1, 1, n) * scale * (shovel.crowd_accel_max or 1.0),
            }
        )
        speeds.append(rng.uniform(-1, 1, n) * scale * (shovel.hoist_speed_max or 1.0))
    together = drive_limits_all(preds, arrays, shovel, speeds)
    alone = [drive_limits(p, a, shovel, s) for p, a, s in zip(preds, arrays, speeds, strict=True)]
    assert [t.model_dump() if t else None for t in together] == [
        a.model_dump() if a else None for a in alone
    ]
    assert any(a is not None and a.exceeded for a in alone)
    assert any(a is not None and not a.exceeded for a in alone)


def test_wal_checkpointer_outlives_a_nested_lifespan_of_the_same_app(tmp_path: Path) -> None:
    # the executor and the run writer count the lifespans of one app; so does the checkpointer
    from sqlalchemy import create_engine

    from app.core.db import WalCheckpointer

    engine = create_engine(f"sqlite:///{tmp_path / 'wal.db'}")
    checkpointer = WalCheckpointer(engine, min_interval_s=0.0)
    checkpointer.start()
    checkpointer.start()  # a second run of the lifespan...
    checkpointer.close()  # ...ends: the first still runs
    before = checkpointer.checkpoints
    checkpointer.poke()
    deadline = time.monotonic() + 30
    while checkpointer.checkpoints == before:
        assert time.monotonic() < deadline, "the checkpointer stopped with the inner lifespan"
        time.sleep(0.01)
    checkpointer.close()
    assert checkpointer._thread is None or not checkpointer._thread.is_alive()
    engine.dispose()

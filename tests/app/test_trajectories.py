"""POST /v1/trajectories:score and :optimize, the stored calls, bad input."""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from app.core.db import make_engine, make_session_factory
from app.core.settings import Settings
from app.jobs.models import TrainingJob
from app.registry.runtime import ModelCache
from app.trajectories.models import TrajectoryCall
from tests.app.conftest import MakeClient
from tests.app.dashboard.test_dashboard import _browser, _sign_in
from tests.app.test_execution import _held, _loaded

L_D = 3.22  # WK-55 dipper length of the test checkpoint's shovel (m)
TOE, FLOOR, CREST_X, CREST_Y = 5.5, -11.6, 11.5, -7.1
PILE = {"x": [0.0, TOE, CREST_X, 30.0], "y": [FLOOR, FLOOR, CREST_Y, CREST_Y]}


def tips(k: int, steps: int = 40) -> tuple[np.ndarray, np.ndarray]:
    s = np.linspace(0.0, 1.0, steps)
    x = TOE + 6.5 * s
    y = FLOOR + 4.6 * s**1.5 - (0.4 + 0.3 * k) * np.sin(np.pi * s)
    return x, y


def joint(k: int, steps: int = 40, dt: float = 0.25) -> dict[str, Any]:
    x, y = tips(k, steps)
    return {
        "id": f"j{k}",
        "dt": dt,
        "psi": np.arctan2(x, -y).tolist(),
        "r": (np.hypot(x, y) - L_D).tolist(),
    }


def tip(k: int, steps: int = 40, dt: float = 0.25) -> dict[str, Any]:
    x, y = tips(k, steps)
    return {"id": f"j{k}", "dt": dt, "tip_x": x.tolist(), "tip_y": y.tolist()}


def count_calls(settings: Settings) -> int:
    engine = make_engine(settings.database_url)
    try:
        with make_session_factory(engine)() as session:
            return int(session.scalar(select(func.count()).select_from(TrajectoryCall)) or 0)
    finally:
        engine.dispose()


def post_score(client: TestClient, headers: dict[str, str], **body: Any) -> Any:
    payload = {"pile": PILE, "candidates": [joint(0), joint(1), joint(2)], **body}
    return client.post("/v1/trajectories:score", json=payload, headers=headers)


def test_score_returns_the_contract_and_a_feasible_first_ranking(
    client: TestClient, predict_headers: dict[str, str], settings: Settings
) -> None:
    before = count_calls(settings)
    resp = post_score(client, predict_headers)
    assert resp.status_code == 200, resp.text
    out = resp.json()
    assert set(out["model"]) >= {"name", "version", "sha256"}
    assert sorted(out["ranking"]) == ["j0", "j1", "j2"]
    by_id = {c["id"]: c for c in out["candidates"]}
    for c in out["candidates"]:
        assert set(c) >= {
            "id",
            "feasible",
            "violations",
            "payload",
            "fill",
            "energy",
            "net_energy",
            "energy_per_tonne",
            "peak_hoist_force",
            "peak_crowd_force",
            "duration",
        }
        assert c["series"] is None
        assert c["feasible"] == (not c["violations"])
        assert c["duration"] == pytest.approx(39 * 0.25)
    feasible = [by_id[i]["feasible"] for i in out["ranking"]]
    assert feasible == sorted(feasible, reverse=True)
    assert count_calls(settings) == before + 1


def test_forces_equal_predictions_batch_on_the_same_windows(
    client: TestClient, predict_headers: dict[str, str]
) -> None:
    resp = post_score(client, predict_headers, include_series=True)
    assert resp.status_code == 200, resp.text
    scored = resp.json()["candidates"]
    sent = [joint(0), joint(1), joint(2)]
    windows = [
        {"psi": c["psi"], "r": c["r"], "depth": s["series"]["depth"], "dt": c["dt"]}
        for c, s in zip(sent, scored, strict=True)
    ]
    batch = client.post("/v1/predictions:batch", json={"windows": windows}, headers=predict_headers)
    assert batch.status_code == 200, batch.text
    for s, w in zip(scored, batch.json()["windows"], strict=True):
        assert s["series"]["hoist_force"] == pytest.approx(w["hoist_force"], rel=1e-12)
        assert s["series"]["crowd_force"] == pytest.approx(w["crowd_force"], rel=1e-12)
        assert s["series"]["normal_resistance"] == pytest.approx(w["normal_resistance"], rel=1e-12)
        assert s["payload"] == pytest.approx(w["loaded_mass"][-1], rel=1e-12)
    # the depth is max(0, y_s(x_tip) − y_tip) on the profile
    for k, s in enumerate(scored):
        x, y = tips(k)
        ys = np.interp(x, PILE["x"], PILE["y"])
        assert s["series"]["depth"] == pytest.approx(np.maximum(0.0, ys - y), abs=1e-9)


def test_tip_space_equals_joint_space(client: TestClient, predict_headers: dict[str, str]) -> None:
    a = post_score(client, predict_headers).json()
    b = post_score(client, predict_headers, candidates=[tip(0), tip(1), tip(2)]).json()
    assert a["ranking"] == b["ranking"]
    for x, y in zip(a["candidates"], b["candidates"], strict=True):
        for name in ("energy", "payload", "peak_hoist_force", "peak_crowd_force"):
            assert x[name] == pytest.approx(y[name], rel=1e-4)
        assert [v["kind"] for v in x["violations"]] == [v["kind"] for v in y["violations"]]


def test_heightmap_along_the_swing_equals_the_profile(
    client: TestClient, predict_headers: dict[str, str]
) -> None:
    swing = 0.3
    xs = np.arange(0.0, 30.5, 0.5)
    zs = np.arange(-10.0, 10.5, 0.5)
    # a bank whose face runs perpendicular to the digging plane at this swing
    along = xs[:, None] * math.cos(swing) + zs[None, :] * math.sin(swing)
    heights = np.interp(along, PILE["x"], PILE["y"])
    grid = {"x0": 0.0, "z0": -10.0, "dx": 0.5, "dz": 0.5, "heights": heights.tolist()}
    a = post_score(client, predict_headers, include_series=True).json()
    b = post_score(
        client, predict_headers, include_series=True, pile={"heightmap": grid, "swing": swing}
    ).json()
    for x, y in zip(a["candidates"], b["candidates"], strict=True):
        # bilinear on a 0.5 m grid rounds the kinks of the profile (toe, crest) off
        assert y["series"]["depth"] == pytest.approx(x["series"]["depth"], abs=0.15)
        diff = np.abs(np.subtract(y["series"]["depth"], x["series"]["depth"]))
        assert float(np.median(diff)) < 0.01


def _field(resp: Any) -> str:
    assert resp.status_code == 422, resp.text
    assert resp.headers["content-type"].startswith("application/problem+json")
    return str(resp.json()["errors"][0]["field"])


def _with(k: int, **change: Any) -> dict[str, Any]:
    return {**joint(k), **change}


@pytest.mark.parametrize(
    ("body", "field", "says"),
    [
        ({"pile": {"x": [0.0, 5.0, 5.0], "y": [0.0, 1.0, 2.0]}}, "pile.x[2]", "increase"),
        ({"pile": {"x": [0.0, 5.0], "y": [0.0]}}, "pile.y", "one y per x"),
        ({"candidates": [joint(0), _with(1, r=[9.0] * 5)]}, "candidates[1].r", "j1"),
        ({"candidates": [joint(0), _with(1, psi=[0.1, 0.2])]}, "candidates[1].r", "j1"),
        (
            {
                "candidates": [
                    joint(0),
                    {"id": "far", "dt": 0.1, "tip_x": [6, 7, 60, 8], "tip_y": [-11, -10, -9, -8]},
                ]
            },
            "candidates[1].tip_x[2]",
            "out of reach",
        ),
        ({"candidates": [joint(0), {"id": "x", "dt": 0.1}]}, "candidates[1].tip_x", "x"),
        ({"candidates": [joint(0), joint(0)]}, "candidates[1].id", "unique"),
        ({"objective": "speed"}, "objective", ""),
        (
            {
                "pile": {
                    "heightmap": {"x0": 0, "z0": 0, "dx": 1, "dz": 1, "heights": [[0, 1], [0]]},
                    "swing": 0.0,
                }
            },
            "pile.heightmap.heights[1]",
            "rectangular",
        ),
        (
            {
                "pile": {
                    "heightmap": {"x0": 0, "z0": 0, "dx": 1, "dz": 1, "heights": [[0, 1], [0, 1]]}
                }
            },
            "pile.swing",
            "swing",
        ),
    ],
)
def test_bad_input_names_the_candidate_and_field(
    client: TestClient,
    predict_headers: dict[str, str],
    settings: Settings,
    body: dict[str, Any],
    field: str,
    says: str,
) -> None:
    before = count_calls(settings)
    resp = post_score(client, predict_headers, **body)
    assert _field(resp) == field
    assert says in resp.json()["detail"]
    assert count_calls(settings) == before


def test_nan_is_refused_naming_candidate_and_step(
    client: TestClient, predict_headers: dict[str, str]
) -> None:
    bad = joint(1)
    text = (
        '{"pile": {"x": [0, 5, 11, 30], "y": [-11.6, -11.6, -7.1, -7.1]}, "candidates": '
        f'[{{"id": "a", "dt": 0.25, "psi": [0.1, NaN, 0.3], "r": {bad["r"][:3]}}}]}}'
    )
    resp = client.post(
        "/v1/trajectories:score",
        content=text,
        headers={**predict_headers, "content-type": "application/json"},
    )
    assert _field(resp) == "candidates[0].psi[1]"


def test_too_many_candidates(
    make_client: Any, settings: Settings, predict_headers: dict[str, str]
) -> None:
    small = make_client(settings.model_copy(update={"max_trajectory_candidates": 2}))
    resp = post_score(small, predict_headers)
    assert _field(resp) == "candidates"
    assert "HPINN_MAX_TRAJECTORY_CANDIDATES" in resp.json()["detail"]


def test_stored_calls_are_listed_paginated_and_read_back(
    client: TestClient, predict_headers: dict[str, str]
) -> None:
    first = post_score(client, predict_headers).json()
    second = post_score(client, predict_headers, store_series=True, objective="energy").json()
    page = client.get("/v1/trajectories?limit=1", headers=predict_headers).json()
    assert [c["id"] for c in page["items"]] == [second["id"]]
    assert page["items"][0]["objective"] == "energy" and page["items"][0]["n_candidates"] == 3
    nxt = client.get(
        f"/v1/trajectories?limit=1&cursor={page['next_cursor']}", headers=predict_headers
    ).json()
    assert [c["id"] for c in nxt["items"]] == [first["id"]]
    stored = client.get(f"/v1/trajectories/{first['id']}", headers=predict_headers).json()
    assert stored["ranking"] == first["ranking"] and not stored["has_series"]
    for a, b in zip(first["candidates"], stored["candidates"], strict=True):
        assert a == {**b, "series": None}
    with_series = client.get(f"/v1/trajectories/{second['id']}", headers=predict_headers).json()
    assert with_series["has_series"]
    assert len(with_series["candidates"][0]["series"]["hoist_force"]) == 40
    missing = client.get("/v1/trajectories/nope", headers=predict_headers)
    assert missing.status_code == 404


def test_score_needs_a_key(client: TestClient) -> None:
    assert post_score(client, {}).status_code == 401


OPTIMIZE = {
    "pile": PILE,
    "start": {"x": TOE, "y": FLOOR},
    "end": {"x_min": 11.5, "x_max": 12.5, "y_min": -7.1, "y_max": -6.0},
    "constraints": {"min_payload": 0.0, "max_duration": 14.0, "min_duration": 8.0},
    "steps": 31,
    "starts": 2,
    "iterations": 3,
    "time_budget_s": 30.0,
}


def test_optimize_returns_a_scored_candidate_and_the_trace(
    client: TestClient, predict_headers: dict[str, str]
) -> None:
    resp = client.post("/v1/trajectories:optimize", json=OPTIMIZE, headers=predict_headers)
    assert resp.status_code == 200, resp.text
    out = resp.json()
    assert out["iterations"] == len(out["trace"]) == 3
    assert set(out["trace"][0]) == {"iteration", "objective", "worst_constraint"}
    cand = out["candidate"]
    assert len(cand["series"]["tip_x"]) == 31
    assert cand["series"]["tip_x"][0] == pytest.approx(TOE, abs=1e-9)
    assert 11.5 - 1e-9 <= cand["series"]["tip_x"][-1] <= 12.5 + 1e-9
    assert out["feasible"] == cand["feasible"]
    listed = client.get("/v1/trajectories?endpoint=optimize", headers=predict_headers).json()
    assert listed["items"][0]["id"] == out["id"]
    stored = client.get(f"/v1/trajectories/{out['id']}", headers=predict_headers).json()
    assert len(stored["trace"]) == 3


def test_optimize_refuses_a_budget_above_the_setting_when_not_a_job(
    client: TestClient, predict_headers: dict[str, str], settings: Settings
) -> None:
    before = count_jobs(settings)
    body = {**OPTIMIZE, "time_budget_s": settings.trajectory_time_budget_s + 1, "run_as_job": False}
    resp = client.post("/v1/trajectories:optimize", json=body, headers=predict_headers)
    assert _field(resp) == "time_budget_s"
    assert "run_as_job" in resp.json()["errors"][0]["message"]
    far = {**OPTIMIZE, "start": {"x": 40.0, "y": 0.0}}
    resp = client.post("/v1/trajectories:optimize", json=far, headers=predict_headers)
    assert _field(resp) == "start.x"
    # queued as a job, bad input is still refused at once, naming the field, and queues nothing
    for change, field in (
        ({"start": {"x": 40.0, "y": 0.0}}, "start.x"),
        ({"end": {**OPTIMIZE["end"], "x_max": 10.0}}, "end.x_max"),
        ({"pile": {"x": [0.0, 0.0], "y": [1.0, 2.0]}}, "pile.x[1]"),
        ({"time_budget_s": 1e6}, "time_budget_s"),
    ):
        bad = {**OPTIMIZE, "run_as_job": True, **change}
        resp = client.post("/v1/trajectories:optimize", json=bad, headers=predict_headers)
        assert resp.status_code == 422, resp.text
        assert resp.json()["errors"][0]["field"].endswith(field.split(".")[-1]), resp.text
    assert count_jobs(settings) == before


# --- optimize jobs ------------------------------------------------------------------------


def count_jobs(settings: Settings) -> int:
    engine = make_engine(settings.database_url)
    try:
        with make_session_factory(engine)() as session:
            return int(session.scalar(select(func.count()).select_from(TrainingJob)) or 0)
    finally:
        engine.dispose()


def _local(make_client: MakeClient, settings: Settings) -> TestClient:
    return make_client(
        settings.model_copy(update={"job_executor": "local", "job_poll_interval_s": 0.2})
    )


def _wait(
    client: TestClient, job_id: str, headers: dict[str, str], until: Any, timeout: float = 90
) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    body: dict[str, Any] = {}
    while time.monotonic() < deadline:
        body = dict(client.get(f"/v1/jobs/{job_id}", headers=headers).json())
        if until(body):
            return body
        time.sleep(0.2)
    raise AssertionError(f"job {job_id} still {body.get('status')} after {timeout} s: {body}")


def _final(body: dict[str, Any]) -> bool:
    return body["status"] in ("succeeded", "failed", "cancelled")


def test_a_long_optimisation_is_a_job_that_succeeds_with_the_call_stored_and_listed(
    client: TestClient,
    settings: Settings,
    make_client: MakeClient,
    predict_headers: dict[str, str],
) -> None:
    runner = _local(make_client, settings)
    # a budget above HPINN_TRAJECTORY_TIME_BUDGET_S is queued as a job instead of refused
    body = {**OPTIMIZE, "time_budget_s": settings.trajectory_time_budget_s + 30.0}
    resp = runner.post("/v1/trajectories:optimize", json=body, headers=predict_headers)
    assert resp.status_code == 202, resp.text
    job = resp.json()
    assert job["kind"] == "optimize" and job["status"] in ("queued", "running")
    assert job["links"] == {
        "self": f"/v1/jobs/{job['id']}",
        "cancel": f"/v1/jobs/{job['id']}/cancel",
    }
    assert resp.headers["location"] == f"/v1/jobs/{job['id']}"
    assert job["dataset_id"] is None and job["hyperparameters"]["request"]["iterations"] == 3
    done = _wait(runner, job["id"], predict_headers, _final)
    assert done["status"] == "succeeded", done
    out = done["optimize_result"]
    # the synchronous response's schema: the scored candidate and the trace
    assert out["iterations"] == len(out["trace"]) == 3
    assert set(out["trace"][0]) == {"iteration", "objective", "worst_constraint"}
    assert len(out["candidate"]["series"]["tip_x"]) == 31
    assert out["candidate"]["series"]["tip_x"][0] == pytest.approx(TOE, abs=1e-9)
    assert done["result"]["model_version"] == out["model"]["version"]
    # progress per iteration, the history equal to the trace
    progress = done["progress"]
    assert progress["iterations"] == 3 and progress["iteration"] == 2
    assert [h["iteration"] for h in progress["history"]] == [0, 1, 2]
    assert [h["objective"] for h in progress["history"]] == [t["objective"] for t in out["trace"]]
    # the trajectory call is stored like a synchronous one
    stored = runner.get(f"/v1/trajectories/{out['id']}", headers=predict_headers).json()
    assert stored["endpoint"] == "optimize" and stored["trace"] == out["trace"]
    assert stored["candidates"][0]["energy"] == pytest.approx(out["candidate"]["energy"])
    listed = runner.get("/v1/trajectories?endpoint=optimize", headers=predict_headers).json()
    assert out["id"] in [c["id"] for c in listed["items"]]
    # listed as an optimize job, not as a training job
    jobs = runner.get("/v1/jobs", params={"kind": "optimize"}, headers=predict_headers).json()
    assert job["id"] in [j["id"] for j in jobs["items"]]
    assert all(j["kind"] == "optimize" for j in jobs["items"])
    training = runner.get("/v1/training-jobs", headers=predict_headers).json()
    assert job["id"] not in [j["id"] for j in training["items"]]


def test_cancel_a_running_optimize_job_stops_it_at_the_next_iteration(
    client: TestClient,
    settings: Settings,
    make_client: MakeClient,
    predict_headers: dict[str, str],
) -> None:
    runner = _local(make_client, settings)
    body = {**OPTIMIZE, "iterations": 2000, "time_budget_s": 600.0, "run_as_job": True}
    job = runner.post("/v1/trajectories:optimize", json=body, headers=predict_headers).json()
    running = _wait(
        runner,
        job["id"],
        predict_headers,
        lambda b: _final(b) or (b["status"] == "running" and b["progress"]),
    )
    assert running["status"] == "running", running
    assert running["progress"]["history"][0]["iteration"] == 0
    r = runner.post(job["links"]["cancel"], headers=predict_headers)
    assert r.status_code == 202 and r.json()["cancel_requested"] is True
    done = _wait(runner, job["id"], predict_headers, _final, timeout=60)
    assert done["status"] == "cancelled", done
    assert "cancelled while running" in done["error"]
    assert 1 <= len(done["progress"]["history"]) < 2000
    assert done["optimize_result"] is None


def test_a_queued_optimize_job_is_cancelled_at_once_with_a_predict_key(
    client: TestClient,
    settings: Settings,
    predict_key: str,
    predict_headers: dict[str, str],
) -> None:
    """The session's app runs no jobs (worker executor, no worker): the job stays queued."""
    body = {**OPTIMIZE, "run_as_job": True}
    resp = client.post("/v1/trajectories:optimize", json=body, headers=predict_headers)
    assert resp.status_code == 202, resp.text
    job = resp.json()
    assert job["status"] == "queued" and job["progress"] is None
    got = client.get(f"/v1/jobs/{job['id']}", headers=predict_headers).json()
    assert got["kind"] == "optimize" and got["model_kind"] == job["model_kind"]
    # the dashboard's jobs page lists it with its kind
    browser = _browser(client)
    _sign_in(browser, predict_key)
    page = browser.get("/dashboard/jobs")
    assert page.status_code == 200
    row = page.text[page.text.index(f'id="job-{job["id"]}"') :]
    assert "(optimize)" in row[: row.index("</tr>")]
    listed = browser.get("/dashboard/api/jobs").json()["items"]
    entry = next(j for j in listed if j["id"] == job["id"])
    assert entry["kind"] == "optimize" and entry["history"] == []
    r = client.post(f"/v1/jobs/{job['id']}/cancel", headers=predict_headers)
    assert r.status_code == 200 and r.json()["status"] == "cancelled"
    again = client.post(f"/v1/jobs/{job['id']}/cancel", headers=predict_headers)
    assert again.status_code == 409
    listed = client.get(
        "/v1/jobs", params={"kind": "optimize", "status": "cancelled"}, headers=predict_headers
    ).json()
    assert job["id"] in [j["id"] for j in listed["items"]]
    assert (
        client.get("/v1/jobs", params={"kind": "nope"}, headers=predict_headers).status_code == 422
    )
    assert client.get(f"/v1/jobs/{job['id']}").status_code == 401


# --- :score through the execution queue (admission control as for predictions) ------------


def test_score_goes_through_the_execution_queue_and_gets_its_deadline(
    make_client: MakeClient,
    settings: Settings,
    predict_headers: dict[str, str],
    model_cache: ModelCache,
    checkpoint: Path,
) -> None:
    client = make_client(settings.model_copy(update={"prediction_deadline_s": 0.3}))
    executor = client.app.state.hpinn.executor  # type: ignore[attr-defined]
    forwards = executor.forwards()
    assert post_score(client, predict_headers).status_code == 200
    assert executor.forwards() == forwards + 1  # one pass of the version's queue
    before = count_calls(settings)
    model = _loaded(model_cache, checkpoint)
    with _held(model):  # the model is busy: the queue cannot serve the call within 0.3 s
        resp = post_score(client, predict_headers)
    assert resp.status_code == 503, resp.text
    assert int(resp.headers["retry-after"]) >= 1
    assert "HPINN_PREDICTION_DEADLINE_S" in resp.json()["detail"]
    assert count_calls(settings) == before  # a refused call is not stored
    assert post_score(client, predict_headers).status_code == 200

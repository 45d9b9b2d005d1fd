"""POST/GET /v1/training-jobs through the HTTP API, on SQLite and PostgreSQL.

End to end with the in-process ("local") executor: a job on an uploaded dataset runs in a
spawned process, reports progress, registers a new model version and moves an alias only when
asked; a job that cannot train fails with the reason; queued and running jobs can be
cancelled; hyper-parameters mirror TrainConfig and unknown fields are rejected; scopes.
"""

from __future__ import annotations

import dataclasses
import time
import uuid
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app.core.settings import Settings
from app.jobs.schemas import SERVICE_SET_FIELDS, HyperParameters
from hpinn.data import write_dataset
from hpinn.train import TrainConfig
from tests.app.conftest import MakeClient
from tests.app.test_jobs_support import dataset_meta, dataset_table, write_test_dataset


def _upload(
    client: TestClient, headers: dict[str, str], tmp_path: Path, *, forces: bool = True
) -> str:
    seed = uuid.uuid4().int % 1_000_000
    path = tmp_path / f"{uuid.uuid4().hex}.parquet"
    if forces:
        write_test_dataset(path, n_cycles=6, seed=seed)
    else:
        table = dataset_table(n_cycles=6, seed=seed)
        del table["hoist_force"], table["crowd_force"]
        write_dataset(table, path, dataset_meta())
    r = client.post("/v1/datasets", headers=headers, files={"file": (path.name, path.read_bytes())})
    assert r.status_code == 201, r.text
    return str(r.json()["id"])


def _local(client_factory: MakeClient, settings: Settings) -> TestClient:
    return client_factory(
        settings.model_copy(update={"job_executor": "local", "job_poll_interval_s": 0.2})
    )


def _wait_final(
    client: TestClient, job_id: str, headers: dict[str, str], timeout: float = 90
) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    body: dict[str, Any] = {}
    while time.monotonic() < deadline:
        body = dict(client.get(f"/v1/training-jobs/{job_id}", headers=headers).json())
        if body["status"] in ("succeeded", "failed", "cancelled"):
            return body
        time.sleep(0.25)
    raise AssertionError(f"job {job_id} still {body.get('status')} after {timeout} s: {body}")


def test_hyperparameters_mirror_train_config() -> None:
    """Every TrainConfig field a caller may set is in HyperParameters with the same default;
    fails when hpinn.train and the API drift apart."""
    train_fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
    assert set(train_fields) >= SERVICE_SET_FIELDS
    assert set(HyperParameters.model_fields) == set(train_fields) - SERVICE_SET_FIELDS
    defaults = HyperParameters().model_dump()
    for name, value in defaults.items():
        assert value == train_fields[name].default, name


def test_hyperparameters_carry_the_selection_and_identification_settings() -> None:
    from app.core.errors import InvalidInput
    from app.jobs.schemas import build_train_config
    from hpinn.physics.identify import IdentificationConfig

    def build(**hyper: Any) -> TrainConfig:
        return build_train_config(model_kind="hpinn", hyperparameters=hyper, model_name=None,
                                  version="v", threads=None)  # fmt: skip

    cfg = build(identify=True, identification={"drive_friction": True, "sensor_lag": 0.2,
                                               "friction_speeds": [0.02, 0.05]},
                selection="sensed", selection_smoothing=2.0, min_epochs=10)  # fmt: skip
    assert cfg.identification == IdentificationConfig(drive_friction=True, sensor_lag=0.2,
                                                      friction_speeds=(0.02, 0.05))  # fmt: skip
    assert (cfg.selection, cfg.selection_smoothing, cfg.min_epochs) == ("sensed", 2.0, 10)
    for bad in ({"identify": True, "identification": {"sensor_lagg": 0.2}},
                {"identify": True, "identification": {"sensor_lag": -1.0}},
                {"identification": {"drive_friction": True}}):  # fmt: skip
        with pytest.raises(InvalidInput):
            build(**bad)


def test_a_job_trains_registers_a_version_and_promotes_nothing(
    client: TestClient,
    settings: Settings,
    make_client: MakeClient,
    admin_headers: dict[str, str],
    predict_headers: dict[str, str],
    tmp_path: Path,
) -> None:
    dataset_id = _upload(client, admin_headers, tmp_path)
    runner = _local(make_client, settings)
    production_before = runner.get("/v1/models/test-hpinn/aliases", headers=predict_headers).json()
    name = f"job-test-{uuid.uuid4().hex[:8]}"
    r = runner.post(
        "/v1/training-jobs",
        headers=admin_headers,
        json={
            "dataset_id": dataset_id,
            "model_kind": "hpinn",
            "model_name": name,
            "hyperparameters": {"epochs": 2, "batch_size": 3, "model": {"hidden": 8}},
        },
    )
    assert r.status_code == 202, r.text
    job = r.json()
    assert r.headers["location"] == f"/v1/training-jobs/{job['id']}"
    assert job["status"] in ("queued", "running") and job["result"] is None
    assert job["hyperparameters"]["epochs"] == 2
    assert job["hyperparameters"]["learning_rate"] == TrainConfig().learning_rate  # defaulted

    done = _wait_final(runner, job["id"], predict_headers)
    assert done["status"] == "succeeded", done["error"]
    assert done["error"] is None and done["attempts"] == 1
    assert done["progress"]["epoch"] == 2 and done["progress"]["epochs"] == 2
    assert done["progress"]["loss"] and done["progress"]["validation"]
    assert set(done["progress"]["metrics"]) >= {"validation"}
    history = done["progress"]["history"]  # one entry per epoch, in order
    assert [h["epoch"] for h in history] == [1, 2]
    assert history[-1]["loss"] == done["progress"]["loss"]
    assert history[-1]["validation"] == done["progress"]["validation"]
    assert all(h["loss"]["total"] is not None and h["validation"] for h in history)
    assert history[0]["loss"] != history[1]["loss"]
    result = done["result"]
    assert result["model_name"] == name and result["model_version"] == f"job-{job['id']}"

    version = runner.get(
        f"/v1/models/{name}/versions/{result['model_version']}", headers=predict_headers
    )
    assert version.status_code == 200
    assert version.json()["sha256"] == result["sha256"]
    assert version.json()["source"] == f"training-job:{job['id']}"
    assert version.json()["aliases"] == []  # registered, not promoted
    assert runner.get(f"/v1/models/{name}/aliases", headers=predict_headers).json() == []
    production_after = runner.get("/v1/models/test-hpinn/aliases", headers=predict_headers).json()
    assert production_after == production_before

    listed = runner.get(
        "/v1/training-jobs", headers=predict_headers, params={"status": "succeeded", "limit": 500}
    ).json()
    assert job["id"] in [j["id"] for j in listed["items"]]
    assert all(j["status"] == "succeeded" for j in listed["items"])
    # the supervisor counts the outcome when it reaps the child, one poll after the child wrote it
    deadline = time.monotonic() + 10
    while 'hpinn_jobs_total{status="succeeded"}' not in (metrics := runner.get("/metrics").text):
        assert time.monotonic() < deadline, metrics
        time.sleep(0.2)
    assert 'hpinn_jobs_total{status="queued"}' in metrics
    assert 'hpinn_jobs_total{status="running"}' in metrics


def test_promote_to_moves_the_alias_to_the_new_version(
    client: TestClient,
    settings: Settings,
    make_client: MakeClient,
    admin_headers: dict[str, str],
    tmp_path: Path,
) -> None:
    dataset_id = _upload(client, admin_headers, tmp_path)
    runner = _local(make_client, settings)
    name = f"promoted-{uuid.uuid4().hex[:8]}"
    job = runner.post(
        "/v1/training-jobs",
        headers=admin_headers,
        json={
            "dataset_id": dataset_id,
            "model_kind": "analytical",
            "model_name": name,
            "promote_to": "production",
        },
    ).json()
    done = _wait_final(runner, job["id"], admin_headers)
    assert done["status"] == "succeeded", done["error"]
    aliases = runner.get(f"/v1/models/{name}/aliases", headers=admin_headers).json()
    assert [(a["alias"], a["version"]) for a in aliases] == [("production", f"job-{job['id']}")]


def test_a_job_that_cannot_train_fails_with_the_reason(
    client: TestClient,
    settings: Settings,
    make_client: MakeClient,
    admin_headers: dict[str, str],
    tmp_path: Path,
) -> None:
    dataset_id = _upload(client, admin_headers, tmp_path, forces=False)
    runner = _local(make_client, settings)
    job = runner.post(
        "/v1/training-jobs",
        headers=admin_headers,
        json={"dataset_id": dataset_id, "model_kind": "analytical"},
    ).json()
    done = _wait_final(runner, job["id"], admin_headers)
    assert done["status"] == "failed"
    assert "hoist_force" in done["error"] and done["result"] is None
    assert done["finished_at"] is not None


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"hyperparameters": {"epochs": 0}}, "hyperparameters.epochs"),
        ({"hyperparameters": {"epoch": 3}}, "hyperparameters.epoch"),
        ({"hyperparameters": {"learning_rate": -1.0}}, "hyperparameters.learning_rate"),
        ({"hyperparameters": {"threads": 4}}, "hyperparameters.threads"),
        ({"hyperparameters": {"model": {"no_such_option": 1}}}, "hyperparameters.model"),
        ({"model_kind": "delan"}, "model_kind"),
        ({"promote_to": "Not An Alias"}, "promote_to"),
        ({"model_name": "../escape"}, "model_name"),
        ({"surprise": True}, "surprise"),
        ({"dataset_id": "no-such-dataset"}, "dataset_id"),
    ],
)
def test_invalid_submissions_are_422_naming_the_field(
    change: dict[str, Any],
    field: str,
    client: TestClient,
    admin_headers: dict[str, str],
    tmp_path: Path,
) -> None:
    dataset_id = _upload(client, admin_headers, tmp_path) if field != "dataset_id" else ""
    body = {"dataset_id": dataset_id, "model_kind": "hpinn"} | change
    r = client.post("/v1/training-jobs", headers=admin_headers, json=body)
    assert r.status_code == 422, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    assert field in [e["field"] for e in r.json()["errors"]], r.json()


def test_cancel_a_queued_job_at_once_and_conflict_afterwards(
    client: TestClient,
    admin_headers: dict[str, str],
    predict_headers: dict[str, str],
    tmp_path: Path,
) -> None:
    """With the worker executor and no worker running, a job stays queued until cancelled."""
    dataset_id = _upload(client, admin_headers, tmp_path)
    job = client.post(
        "/v1/training-jobs",
        headers=admin_headers,
        json={"dataset_id": dataset_id, "model_kind": "analytical"},
    ).json()
    assert job["status"] == "queued"
    assert (
        client.post(f"/v1/training-jobs/{job['id']}/cancel", headers=predict_headers).status_code
        == 403
    )
    r = client.post(f"/v1/training-jobs/{job['id']}/cancel", headers=admin_headers)
    assert r.status_code == 200
    assert r.json()["status"] == "cancelled" and r.json()["finished_at"] is not None
    again = client.post(f"/v1/training-jobs/{job['id']}/cancel", headers=admin_headers)
    assert again.status_code == 409 and "already ended" in again.json()["detail"]
    missing = client.post(f"/v1/training-jobs/{uuid.uuid4()}/cancel", headers=admin_headers)
    assert missing.status_code == 404
    cancelled = client.get(
        "/v1/training-jobs", headers=predict_headers, params={"status": "cancelled"}
    ).json()
    assert job["id"] in [j["id"] for j in cancelled["items"]]


@pytest.mark.slow
def test_cancel_a_running_job_stops_it_at_the_next_batch(
    client: TestClient,
    settings: Settings,
    make_client: MakeClient,
    admin_headers: dict[str, str],
    tmp_path: Path,
) -> None:
    dataset_id = _upload(client, admin_headers, tmp_path)
    runner = _local(make_client, settings)
    job = runner.post(
        "/v1/training-jobs",
        headers=admin_headers,
        json={
            "dataset_id": dataset_id,
            "model_kind": "hpinn",
            "hyperparameters": {"epochs": 500, "batch_size": 2, "patience": 500},
        },
    ).json()
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        now = runner.get(f"/v1/training-jobs/{job['id']}", headers=admin_headers).json()
        if now["status"] == "running" and now["progress"]:
            break
        time.sleep(0.25)
    assert now["status"] == "running", now
    r = runner.post(f"/v1/training-jobs/{job['id']}/cancel", headers=admin_headers)
    assert r.status_code == 202 and r.json()["status"] == "running"
    assert r.json()["cancel_requested"] is True
    done = _wait_final(runner, job["id"], admin_headers, timeout=60)
    assert done["status"] == "cancelled", done
    assert done["progress"]["epoch"] < 500 and done["result"] is None
    assert "cancelled while running" in done["error"]


def test_job_routes_need_the_right_scope(
    client: TestClient,
    admin_headers: dict[str, str],
    predict_headers: dict[str, str],
    tmp_path: Path,
) -> None:
    dataset_id = _upload(client, admin_headers, tmp_path)
    body = {"dataset_id": dataset_id, "model_kind": "analytical"}
    assert client.post("/v1/training-jobs", json=body).status_code == 401
    assert client.post("/v1/training-jobs", json=body, headers=predict_headers).status_code == 403
    assert client.get("/v1/training-jobs").status_code == 401
    assert client.get(f"/v1/training-jobs/{uuid.uuid4()}").status_code == 401
    assert client.get("/v1/training-jobs", headers=predict_headers).status_code == 200
    r = client.post("/v1/training-jobs", json=body, headers=admin_headers)
    assert r.status_code == 202
    got = client.get(f"/v1/training-jobs/{r.json()['id']}", headers=predict_headers)
    assert got.status_code == 200 and got.json()["id"] == r.json()["id"]
    assert got.json()["kind"] == "train"
    # /v1/jobs shows every kind; cancelling a training job there needs the admin scope too
    listed = client.get("/v1/jobs", params={"kind": "train"}, headers=predict_headers).json()
    assert r.json()["id"] in [j["id"] for j in listed["items"]]
    cancel = f"/v1/jobs/{r.json()['id']}/cancel"
    assert client.post(cancel, headers=predict_headers).status_code == 403
    # leave nothing queued for the other tests' job runtimes (the database is per session)
    client.post(f"/v1/training-jobs/{r.json()['id']}/cancel", headers=admin_headers)


def _epoch(epoch: int, total: float) -> dict[str, Any]:
    return {
        "epoch": epoch,
        "epochs": 10,
        "loss": {"total": total},
        "validation": {"score": total / 2},
        "learning_rate": 1e-3,
        "elapsed_s": float(epoch),
        "epoch_s": 1.0,
        "improved": True,
    }


def test_with_history_appends_resumes_and_caps() -> None:
    from app.jobs.fenced import HISTORY_LIMIT, with_history

    stored: dict[str, Any] | None = None
    for e in range(1, 4):
        stored = with_history(_epoch(e, 1.0 / e), stored)
    assert stored is not None
    assert [h["epoch"] for h in stored["history"]] == [1, 2, 3]
    assert stored["history"][1] == {
        "epoch": 2,
        "loss": {"total": 0.5},
        "validation": {"score": 0.25},
        "learning_rate": 1e-3,
        "elapsed_s": 2.0,
    }
    assert stored["epoch"] == 3 and stored["epoch_s"] == 1.0  # the latest record stays on top
    # a resumed attempt restarting at epoch 3 replaces the earlier attempt's epoch 3
    resumed = with_history(_epoch(3, 9.0) | {"updated_at": "x"}, stored | {"updated_at": "y"})
    assert [h["epoch"] for h in resumed["history"]] == [1, 2, 3]
    assert resumed["history"][-1]["loss"] == {"total": 9.0} and resumed["updated_at"] == "x"
    capped = stored
    for e in range(4, 9):
        capped = with_history(_epoch(e, 1.0), capped, limit=4)
    assert [h["epoch"] for h in capped["history"]] == [5, 6, 7, 8]
    assert HISTORY_LIMIT == 2000  # documented in docs/service.md and the schema

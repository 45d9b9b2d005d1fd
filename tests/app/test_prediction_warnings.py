"""The ``warnings`` list of every prediction response and its metric (hpinn.guards)."""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any, cast

import numpy as np
from fastapi.testclient import TestClient

from app.core.metrics import make_metrics, observe_warnings, render
from app.predictions import service
from app.predictions.guards import configuration_warnings
from app.predictions.schemas import ShovelDescription, WindowIn
from hpinn.inference import WindowPrediction
from hpinn.physics.config import load_material, load_shovel
from tests.app.test_predictions import window


def test_every_response_has_a_warnings_list(
    client: TestClient, predict_headers: dict[str, str]
) -> None:
    single = client.post("/v1/predictions", json=window(30), headers=predict_headers)
    assert single.status_code == 200 and single.json()["warnings"] == []
    batch = client.post(
        "/v1/predictions:batch", json={"windows": [window(30), window(20, seed=1)]},
        headers=predict_headers,
    ).json()  # fmt: skip
    assert batch["warnings"] == [] and all(w["warnings"] == [] for w in batch["windows"])


def _prepared(n: int, hoist: np.ndarray, depth: np.ndarray) -> Any:
    return service._Prepared(
        arrays={"depth": depth}, measured={"hoist_force": hoist}, dt=0.1,
        window=WindowIn(psi=[0.0] * n, r=[1.0] * n, depth=depth.tolist(), dt=0.1),
    )  # fmt: skip


def test_window_the_model_cannot_explain_is_flagged() -> None:
    n = 40
    rng = np.random.default_rng(0)
    hoist = 1e6 + 1e4 * rng.standard_normal(n)
    depth = np.where(np.arange(n) < 20, 0.0, 1.0)
    pred = WindowPrediction(hoist_force=hoist + 100.0, crowd_force=np.zeros(n))
    version = cast(Any, SimpleNamespace(
        manifest={"metrics": {"validation": {"hoist_rmse": 1e3, "crowd_rmse": 1e3}}}
    ))  # fmt: skip
    assert service._window_warnings(version, _prepared(n, hoist, depth), pred) == []
    off = WindowPrediction(hoist_force=hoist + 1e4, crowd_force=np.zeros(n))
    found = service._window_warnings(version, _prepared(n, hoist, depth), off)
    assert len(found) == 2 and found[0].startswith("hoist force: RMSE")
    assert "out of the pile" in found[1]
    # only measured channels are checked; no validation figures: nothing to compare with
    assert not any(m.startswith("crowd") for m in found)
    bare = cast(Any, SimpleNamespace(manifest={"metrics": {}}))
    assert service._window_warnings(bare, _prepared(n, hoist, depth), off) == []


def test_warnings_metric_counts_by_model_version() -> None:
    metrics = make_metrics()
    observe_warnings(metrics, "m", "1", 0)
    assert b"hpinn_prediction_warnings_total{" not in render(metrics)
    observe_warnings(metrics, "m", "1", 3)
    line = 'hpinn_prediction_warnings_total{model_name="m",model_version="1"} 3.0'
    assert line.encode() in render(metrics)


def test_a_request_shovel_that_differs_from_the_models_is_warned_and_stored(
    client: TestClient, predict_headers: dict[str, str]
) -> None:
    """The model was trained for the shipped WK-55 (tests/app/conftest.py): a request whose
    handle is 10 % heavier gets a warning naming the key and the difference, in the response
    and in the stored run; the prediction itself is the same as without the field."""
    heavier = load_shovel("wk55").handle_mass * 1.1
    plain = client.post("/v1/predictions", json=window(30), headers=predict_headers).json()
    body = window(30, shovel={"name": "ours", "handle_mass": heavier})
    got = client.post("/v1/predictions", json=body, headers=predict_headers)
    assert got.status_code == 200, got.text
    out = got.json()
    assert len(out["warnings"]) == 1
    assert "shovel 'ours'" in out["warnings"][0] and "handle_mass" in out["warnings"][0]
    assert "+10.0 %" in out["warnings"][0]
    assert out["hoist_force"] == plain["hoist_force"]  # predicted with the model's own shovel
    stored = client.get(f"/v1/predictions/{out['id']}", headers=predict_headers).json()
    assert stored["warnings"] == out["warnings"]
    assert stored["windows"][0]["warnings"] == out["warnings"]
    # the model's own shovel by name, or the same numbers: nothing to say
    same = client.post("/v1/predictions", json=window(30, shovel="wk55"), headers=predict_headers)
    assert same.status_code == 200 and same.json()["warnings"] == []
    exact = window(30, shovel={"handle_mass": load_shovel("wk55").handle_mass})
    assert (
        client.post("/v1/predictions", json=exact, headers=predict_headers).json()["warnings"] == []
    )


def test_batch_lists_the_runs_configuration_warnings_once(
    client: TestClient, predict_headers: dict[str, str]
) -> None:
    body = {
        "windows": [window(30), window(20, seed=1)],
        "shovel": "prototype",
        "material": {"cohesion": load_material("ore").cohesion * 2},
    }
    got = client.post("/v1/predictions:batch", json=body, headers=predict_headers)
    assert got.status_code == 200, got.text
    out = got.json()
    shovel_msg = [w for w in out["warnings"] if "shovel 'prototype'" in w]
    material_msg = [w for w in out["warnings"] if "material" in w and "cohesion" in w]
    assert len(shovel_msg) == 1 and len(material_msg) == 1 and len(out["warnings"]) == 2
    assert all(w["warnings"] == out["warnings"] for w in out["windows"])
    stored = client.get(f"/v1/predictions/{out['id']}", headers=predict_headers).json()
    assert stored["warnings"] == out["warnings"]
    assert [w["warnings"] for w in stored["windows"]] == [out["warnings"]] * 2


def test_unknown_shovel_names_and_keys_are_refused(
    client: TestClient, predict_headers: dict[str, str]
) -> None:
    for shovel, field in (("/etc/hpinn/shovel.toml", "shovel"), ({"boom_mass": 1.0}, "boom_mass")):
        got = client.post("/v1/predictions", json=window(30, shovel=shovel),
                          headers=predict_headers)  # fmt: skip
        assert got.status_code == 422, got.text
        assert field in got.text


def test_configuration_warnings_compare_only_the_given_numbers() -> None:
    manifest = {"shovel": load_shovel("wk55").to_dict(), "material": load_material("ore").to_dict()}
    assert configuration_warnings(manifest, None, None) == []
    assert configuration_warnings(manifest, ShovelDescription(sheave_x=0.0), None) != []
    found = configuration_warnings(
        manifest, ShovelDescription(dipper_mass=load_shovel("wk55").dipper_mass * 0.9), None
    )
    assert len(found) == 1 and "dipper_mass" in found[0] and "-10.0 %" in found[0]
    assert found[0].startswith("the request's shovel")


def test_the_believed_shovel_of_an_identified_model_is_not_a_mismatch() -> None:
    believed = load_shovel("wk55")
    identified = {**believed.to_dict(), "handle_mass": believed.handle_mass * 0.9}
    manifest = {
        "shovel": identified,
        "material": load_material("ore").to_dict(),
        "training": {"identification": {"believed_shovel": believed.to_dict()}},
    }
    assert configuration_warnings(manifest, "wk55", None) == []
    other = ShovelDescription(dipper_mass=believed.dipper_mass * 0.8)
    found = configuration_warnings(manifest, other, None)
    assert len(found) == 1 and "dipper_mass" in found[0]

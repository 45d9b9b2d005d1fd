"""The ``warnings`` list of every prediction response and its metric (hpinn.guards)."""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any, cast

import numpy as np
from fastapi.testclient import TestClient

from app.core.metrics import make_metrics, observe_warnings, render
from app.predictions import service
from app.predictions.schemas import WindowIn
from hpinn.inference import WindowPrediction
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

"""POST /v1/predictions:batch in Apache Arrow IPC form: equal to JSON on the same windows, the
same stored run, the same 422 field names, content negotiation, the media-type guard."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pyarrow as pa
import pytest
from fastapi.testclient import TestClient

from app.core.settings import Settings
from app.predictions.arrow import ARROW_MEDIA_TYPE, OUTPUT_ARRAYS
from tests.app.test_predictions import count_runs, window

ARROW = {"content-type": ARROW_MEDIA_TYPE}


def to_arrow(
    windows: list[dict[str, Any]],
    options: dict[str, Any] | None = None,
    *,
    extra: dict[str, Any] | None = None,
) -> bytes:
    """The long-form Arrow table of docs/service.md ("Arrow batches"), one row per sample."""
    arrays = ("psi", "r", "depth", "psi_dot", "r_dot", "psi_ddot", "r_ddot", "t",
              "hoist_force", "crowd_force")  # fmt: skip
    lengths = [len(w["psi"]) for w in windows]
    columns: dict[str, Any] = {"window": np.repeat(np.arange(len(windows)), lengths)}
    for name in arrays:
        if any(name in w for w in windows):
            columns[name] = pa.array(
                [v for w, n in zip(windows, lengths, strict=True) for v in w.get(name, [None] * n)],
                type=pa.float64(),
            )
    for name in ("dt", "shovel_id", "cycle_id", "start_index"):
        if any(name in w for w in windows):
            columns[name] = [
                w.get(name) for w, n in zip(windows, lengths, strict=True) for _ in range(n)
            ]
    table = pa.table({**columns, **(extra or {})})
    if options is not None:
        table = table.replace_schema_metadata({"hpinn": json.dumps(options)})
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, table.schema) as writer:
        writer.write_table(table)
    return bytes(sink.getvalue().to_pybytes())


def from_arrow(content: bytes) -> tuple[pa.Table, dict[str, Any]]:
    table = pa.ipc.open_stream(pa.BufferReader(content)).read_all()
    return table, json.loads(table.schema.metadata[b"hpinn"])


def _windows() -> list[dict[str, Any]]:
    measured = window(25, seed=4)
    measured["hoist_force"] = [1.0e6] * 25
    return [
        window(30, seed=1, cycle_id="a-1", shovel_id="s1", start_index=3),
        window(45, seed=2),
        measured,
    ]


def test_arrow_request_equals_json_and_stores_the_same_run(
    client: TestClient, predict_headers: dict[str, str], settings: Settings
) -> None:
    windows = _windows()
    expected = client.post(
        "/v1/predictions:batch", json={"windows": windows}, headers=predict_headers
    ).json()
    before = count_runs(settings)
    resp = client.post(
        "/v1/predictions:batch", content=to_arrow(windows), headers={**predict_headers, **ARROW}
    )
    assert resp.status_code == 200, resp.text
    assert resp.headers["content-type"].startswith("application/json")  # no Accept: JSON
    out = resp.json()
    assert count_runs(settings) == (before[0] + 1, before[1] + 3)
    for mine, theirs in zip(out["windows"], expected["windows"], strict=True):
        for name in (*OUTPUT_ARRAYS, "steps", "dt", "cycle_id", "shovel_id", "start_index"):
            assert mine[name] == theirs[name], name
        assert mine["residuals"] == theirs["residuals"]
        assert mine["drive_limits"] == theirs["drive_limits"]
    run = client.get(f"/v1/predictions/{out['id']}", headers=predict_headers).json()
    reference = client.get(f"/v1/predictions/{expected['id']}", headers=predict_headers).json()
    assert run["endpoint"] == "batch" and run["n_windows"] == 3
    for a, b in zip(run["windows"], reference["windows"], strict=True):
        assert a["inputs"] == b["inputs"]
        assert a["hoist_force"] == b["hoist_force"]


def test_arrow_response_on_accept_from_json_and_arrow_requests(
    client: TestClient, predict_headers: dict[str, str]
) -> None:
    windows = _windows()
    want = {**predict_headers, "accept": ARROW_MEDIA_TYPE}
    expected = client.post(
        "/v1/predictions:batch", json={"windows": windows}, headers=predict_headers
    ).json()
    for resp in (
        client.post("/v1/predictions:batch", json={"windows": windows}, headers=want),
        client.post("/v1/predictions:batch", content=to_arrow(windows), headers={**want, **ARROW}),
    ):
        assert resp.status_code == 200, resp.text
        assert resp.headers["content-type"] == ARROW_MEDIA_TYPE
        table, meta = from_arrow(resp.content)
        ids = table.column("window").to_numpy()
        assert np.bincount(ids).tolist() == [30, 45, 25]
        for name in ("hoist_force", "crowd_force", "loaded_mass"):
            column = table.column(name).to_numpy()
            for i, theirs in enumerate(expected["windows"]):
                assert column[ids == i].tolist() == theirs[name]
        assert [w["steps"] for w in meta["windows"]] == [30, 45, 25]
        assert "hoist_force" not in meta["windows"][0]
        assert meta["windows"][2]["residuals"] == expected["windows"][2]["residuals"]
        assert meta["model"] == expected["model"]


def test_arrow_options_select_model_and_material(
    client: TestClient, predict_headers: dict[str, str]
) -> None:
    windows = [window(30, seed=1)]
    options = {"model": {"name": "test-hpinn"}, "material": {"cohesion": 9000.0}}
    resp = client.post(
        "/v1/predictions:batch",
        content=to_arrow(windows, options),
        headers={**predict_headers, **ARROW},
    )
    assert resp.status_code == 200, resp.text
    expected = client.post(
        "/v1/predictions:batch", json={"windows": windows, **options}, headers=predict_headers
    ).json()
    assert (
        resp.json()["windows"][0]["tangential_resistance"]
        == (expected["windows"][0]["tangential_resistance"])
    )


def _mutated(i: int, name: str, j: int, value: float) -> list[dict[str, Any]]:
    windows = _windows()
    windows[i][name][j] = value
    return windows


@pytest.mark.parametrize(
    ("body", "field"),
    [
        (lambda: to_arrow(_mutated(1, "psi", 4, float("nan"))), "windows[1].psi[4]"),
        (lambda: to_arrow(_mutated(2, "r", 2, float("inf"))), "windows[2].r[2]"),
        (lambda: to_arrow(_mutated(0, "depth", 7, -0.5)), "windows[0].depth[7]"),
        (lambda: to_arrow(_mutated(1, "psi", 3, 45.0)), "windows[1].psi[3]"),
        (lambda: to_arrow(_mutated(1, "r", 5, None)), "windows[1].r[5]"),  # type: ignore[arg-type]
        (lambda: to_arrow([window(20, dt=-0.1)]), "windows[0].dt"),
        (lambda: to_arrow([window(20, cycle_id="")]), "windows[0].cycle_id"),
        (lambda: to_arrow([window(20, start_index=-1)]), "windows[0].start_index"),
        (lambda: to_arrow([window(20), window(3)]), "windows[1].psi"),
        (lambda: to_arrow([window(20)], {"material": {"cohesion": -5.0}}), "material.cohesion"),
        (lambda: to_arrow([window(20)], {"model": {"name": "no-such"}}), "model.name"),
        (lambda: to_arrow([window(20)], {"bogus": 1}), "bogus"),
        (lambda: to_arrow([window(20)], extra={"bogus": [1.0] * 20}), "windows.bogus"),
        (lambda: b"not an arrow stream", "body"),
    ],
)
def test_arrow_bad_input_names_the_window_field_and_stores_nothing(
    client: TestClient, predict_headers: dict[str, str], settings: Settings, body: Any, field: str
) -> None:
    before = count_runs(settings)
    resp = client.post(
        "/v1/predictions:batch", content=body(), headers={**predict_headers, **ARROW}
    )
    assert count_runs(settings) == before
    assert 400 <= resp.status_code < 500, resp.text  # 422, or 404 for an unknown model
    assert resp.headers["content-type"].startswith("application/problem+json")
    assert resp.json()["errors"][0]["field"] == field, resp.json()


def test_json_and_arrow_name_the_same_field(
    client: TestClient, predict_headers: dict[str, str]
) -> None:
    windows = _mutated(1, "psi", 4, float("nan"))
    as_json = client.post(
        "/v1/predictions:batch",
        content=json.dumps({"windows": windows}),
        headers={**predict_headers, "content-type": "application/json"},
    )
    as_arrow = client.post(
        "/v1/predictions:batch", content=to_arrow(windows), headers={**predict_headers, **ARROW}
    )
    assert as_json.status_code == as_arrow.status_code == 422
    assert as_json.json()["errors"][0]["field"] == as_arrow.json()["errors"][0]["field"]


def test_a_changing_per_window_value_and_out_of_order_windows_are_refused(
    client: TestClient, predict_headers: dict[str, str]
) -> None:
    table = pa.table(
        {
            "window": [0, 0, 0, 0, 0],
            "psi": [0.3] * 5,
            "r": [9.5] * 5,
            "depth": [0.5] * 5,
            "dt": [0.1, 0.1, 0.2, 0.1, 0.1],
        }
    )
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, table.schema) as writer:
        writer.write_table(table)
    resp = client.post(
        "/v1/predictions:batch", content=sink.getvalue().to_pybytes(),
        headers={**predict_headers, **ARROW},
    )  # fmt: skip
    assert resp.status_code == 422 and resp.json()["errors"][0]["field"] == "windows[0].dt"
    table = table.set_column(0, "window", pa.array([0, 0, 1, 0, 1]))
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, table.schema) as writer:
        writer.write_table(table)
    resp = client.post(
        "/v1/predictions:batch", content=sink.getvalue().to_pybytes(),
        headers={**predict_headers, **ARROW},
    )  # fmt: skip
    assert resp.status_code == 422 and resp.json()["errors"][0]["field"] == "windows.window"


def test_arrow_media_type_only_on_the_batch_route(
    client: TestClient, predict_headers: dict[str, str]
) -> None:
    body = to_arrow([window(20)])
    single = client.post("/v1/predictions", content=body, headers={**predict_headers, **ARROW})
    assert single.status_code == 415
    other = client.post(
        "/v1/predictions:batch",
        content=body,
        headers={**predict_headers, "content-type": "application/octet-stream"},
    )
    assert other.status_code == 415
    assert ARROW_MEDIA_TYPE in other.json()["detail"]


def test_arrow_route_needs_a_key(client: TestClient) -> None:
    resp = client.post("/v1/predictions:batch", content=to_arrow([window(20)]), headers=ARROW)
    assert resp.status_code == 401

"""POST /v1/predictions, POST /v1/predictions:batch, listings, the summary; bad input; storage."""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from app.core.db import make_engine, make_session_factory
from app.core.settings import Settings
from app.predictions.models import PredictionRun, PredictionWindow
from hpinn.physics.differentiate import differentiate

OUTPUTS = (
    "hoist_force",
    "crowd_force",
    "tangential_resistance",
    "normal_resistance",
    "kinetic_energy",
    "potential_energy",
    "loaded_mass",
)


def window(n: int = 60, *, dt: float = 0.1, seed: int = 0, **extra: Any) -> dict[str, Any]:
    """A plausible WK-55 digging window (ψ rising, r extending, teeth in the pile)."""
    rng = np.random.default_rng(seed)
    s = np.linspace(0.0, 1.0, n)
    body: dict[str, Any] = {
        "psi": (0.3 + 0.5 * s + 0.01 * rng.standard_normal(n)).tolist(),
        "r": (9.5 + 2.0 * s).tolist(),
        "depth": (np.maximum(0.0, np.sin(np.pi * s)) * 2.0).tolist(),
        "dt": dt,
    }
    body.update(extra)
    return body


def count_runs(settings: Settings) -> tuple[int, int]:
    engine = make_engine(settings.database_url)
    try:
        with make_session_factory(engine)() as session:
            runs = session.scalar(select(func.count()).select_from(PredictionRun)) or 0
            windows = session.scalar(select(func.count()).select_from(PredictionWindow)) or 0
            return int(runs), int(windows)
    finally:
        engine.dispose()


@pytest.fixture
def stored(settings: Settings) -> Iterator[Any]:
    """Asserts that a block stored nothing: ``with stored.nothing(): ...``."""

    class _Guard:
        def nothing(self) -> Any:
            import contextlib

            @contextlib.contextmanager
            def guard() -> Iterator[None]:
                before = count_runs(settings)
                yield
                assert count_runs(settings) == before

            return guard()

    yield _Guard()


def test_single_prediction_returns_every_channel_and_model(
    client: TestClient, predict_headers: dict[str, str], checkpoint: Any
) -> None:
    body = window(50, shovel_id="wk55-01", cycle_id="c-1", start_index=0)
    resp = client.post("/v1/predictions", json=body, headers=predict_headers)
    assert resp.status_code == 200, resp.text
    out = resp.json()
    for name in OUTPUTS:
        assert len(out[name]) == 50, name
        assert all(math.isfinite(v) for v in out[name])
    assert out["steps"] == 50 and out["dt"] == pytest.approx(0.1)
    assert out["model"]["name"] == "test-hpinn" and out["model"]["kind"] == "hpinn"
    manifest = json.loads((checkpoint / "manifest.json").read_text())
    assert out["model"]["sha256"] == manifest["weights_sha256"]
    assert out["residuals"] is None
    assert out["latency_ms"] >= out["model_ms"] > 0
    assert out["shovel_id"] == "wk55-01" and out["cycle_id"] == "c-1"


def test_prediction_is_stored_with_inputs_outputs_and_caller(
    client: TestClient, predict_headers: dict[str, str]
) -> None:
    body = window(40, cycle_id="stored-1")
    out = client.post("/v1/predictions", json=body, headers=predict_headers).json()
    got = client.get(f"/v1/predictions/{out['id']}", headers=predict_headers)
    assert got.status_code == 200
    run = got.json()
    assert run["endpoint"] == "single" and run["n_windows"] == 1 and run["n_steps"] == 40
    assert run["model"] == out["model"]
    assert run["api_key_id"] is not None
    stored = run["windows"][0]
    assert stored["hoist_force"] == pytest.approx(out["hoist_force"])
    assert stored["inputs"]["psi"] == pytest.approx(body["psi"])
    # derivatives absent from the request were differentiated and stored as used
    expected = differentiate(
        __import__("torch").tensor(body["r"], dtype=__import__("torch").float64), 0.1, dim=-1
    )
    assert stored["inputs"]["r_dot"] == pytest.approx(expected.tolist())


def test_given_derivatives_are_used_not_recomputed(
    client: TestClient, predict_headers: dict[str, str]
) -> None:
    base = window(30)
    n = len(base["psi"])
    zeros = [0.0] * n
    plain = client.post("/v1/predictions", json=base, headers=predict_headers).json()
    given = client.post(
        "/v1/predictions",
        json={**base, "psi_dot": zeros, "r_dot": zeros, "psi_ddot": zeros, "r_ddot": zeros},
        headers=predict_headers,
    ).json()
    assert given["kinetic_energy"] == pytest.approx([0.0] * n, abs=1e-6)
    assert max(plain["kinetic_energy"]) > 1.0


def test_window_history_starts_at_the_first_sample_of_the_window(
    client: TestClient, predict_headers: dict[str, str]
) -> None:
    """docs/service.md, "Windows that do not start at the cycle's start": the model is causal
    and its history (LSTM state, loaded mass) starts empty at the window's first sample."""
    full = window(60)
    full_dt = 0.1
    for name, source, order in (("psi_dot", "psi", 1), ("r_dot", "r", 1)):
        x = __import__("torch").tensor(full[source], dtype=__import__("torch").float64)
        full[name] = differentiate(x, full_dt, dim=-1, order=order).tolist()
    full["psi_ddot"] = [0.0] * 60
    full["r_ddot"] = [0.0] * 60

    def cut(start: int, stop: int) -> dict[str, Any]:
        return {k: (v[start:stop] if isinstance(v, list) else v) for k, v in full.items()}

    whole = client.post("/v1/predictions", json=full, headers=predict_headers).json()
    prefix = client.post("/v1/predictions", json=cut(0, 30), headers=predict_headers).json()
    middle = client.post("/v1/predictions", json=cut(30, 60), headers=predict_headers).json()
    # a window from the cycle's start is the cycle's prediction, up to the last two samples
    # (the loaded mass's time derivative is one-sided at a window's end)
    assert prefix["hoist_force"][:-2] == pytest.approx(whole["hoist_force"][:28], rel=1e-5)
    assert prefix["loaded_mass"] == pytest.approx(whole["loaded_mass"][:30], rel=1e-6)
    # a window from the middle starts with the loaded mass of a cycle's first sample ...
    assert middle["loaded_mass"][0] == pytest.approx(whole["loaded_mass"][0], rel=1e-6)
    assert middle["loaded_mass"][0] != pytest.approx(whole["loaded_mass"][30], rel=1e-3)
    # ... so its loads differ from the same samples predicted inside the whole cycle (by
    # little for this untrained test model, by the load's weight for a trained one)
    gap = np.abs(np.asarray(middle["hoist_force"]) - np.asarray(whole["hoist_force"][30:]))
    assert gap.max() > 0.0


def test_uniform_times_equal_dt(client: TestClient, predict_headers: dict[str, str]) -> None:
    base = window(30, dt=0.2)
    by_t = dict(base)
    del by_t["dt"]
    by_t["t"] = (5.0 + 0.2 * np.arange(30)).tolist()
    a = client.post("/v1/predictions", json=base, headers=predict_headers).json()
    b = client.post("/v1/predictions", json=by_t, headers=predict_headers).json()
    assert b["dt"] == pytest.approx(0.2)
    assert a["hoist_force"] == pytest.approx(b["hoist_force"], rel=1e-5)


def test_residuals_against_measured_forces(
    client: TestClient, predict_headers: dict[str, str]
) -> None:
    first = client.post("/v1/predictions", json=window(40), headers=predict_headers).json()
    hoist = np.asarray(first["hoist_force"])
    measured = (hoist + 1000.0).tolist()  # a constant 1 kN offset: RMSE = MAE = 1 kN
    out = client.post(
        "/v1/predictions",
        json=window(40, hoist_force=measured, crowd_force=first["crowd_force"]),
        headers=predict_headers,
    ).json()
    h = out["residuals"]["hoist_force"]
    assert h["rmse"] == pytest.approx(1000.0, rel=1e-4)
    assert h["mae"] == pytest.approx(1000.0, rel=1e-4)
    assert h["r2"] < 1.0
    c = out["residuals"]["crowd_force"]
    assert c["rmse"] == pytest.approx(0.0, abs=1e-3) and c["r2"] == pytest.approx(1.0)


def test_drive_limits_flag_a_plan_that_exceeds_them(
    client: TestClient, predict_headers: dict[str, str]
) -> None:
    slow = client.post("/v1/predictions", json=window(40, dt=1.0), headers=predict_headers)
    limits = slow.json()["drive_limits"]
    assert set(limits["checks"]) >= {"hoist_force", "crowd_force", "crowd_speed", "hoist_speed"}
    assert limits["checks"]["crowd_speed"]["limit"] == pytest.approx(0.76)
    assert not limits["checks"]["crowd_speed"]["exceeded"]  # 2 m over 39 s
    fast = client.post("/v1/predictions", json=window(40, dt=0.01), headers=predict_headers)
    check = fast.json()["drive_limits"]["checks"]["crowd_speed"]
    assert check["exceeded"] and check["peak"] > 0.76 and check["first_index"] == 0
    assert fast.json()["drive_limits"]["exceeded"]


def test_material_override_changes_tangential_resistance(
    client: TestClient, predict_headers: dict[str, str]
) -> None:
    base = window(40)
    plain = client.post("/v1/predictions", json=base, headers=predict_headers).json()
    dense = client.post(
        "/v1/predictions",
        json={**base, "material": {"density": 4000.0, "cohesion": 20000.0}},
        headers=predict_headers,
    ).json()
    assert max(dense["tangential_resistance"]) > max(plain["tangential_resistance"])


def test_batch_is_one_run_matching_single_predictions(
    client: TestClient, predict_headers: dict[str, str], settings: Settings
) -> None:
    windows = [window(30, seed=1, cycle_id="b-1"), window(45, seed=2), window(12, seed=3)]
    before = count_runs(settings)
    resp = client.post("/v1/predictions:batch", json={"windows": windows}, headers=predict_headers)
    assert resp.status_code == 200, resp.text
    out = resp.json()
    assert [w["steps"] for w in out["windows"]] == [30, 45, 12]
    after = count_runs(settings)
    assert after == (before[0] + 1, before[1] + 3)
    for w, result in zip(windows, out["windows"], strict=True):
        single = client.post("/v1/predictions", json=w, headers=predict_headers).json()
        assert result["hoist_force"] == pytest.approx(single["hoist_force"], rel=1e-4, abs=1.0)
    run = client.get(
        f"/v1/predictions/{out['id']}?window_offset=1&window_limit=1", headers=predict_headers
    ).json()
    assert run["endpoint"] == "batch" and run["n_windows"] == 3
    assert [w["index"] for w in run["windows"]] == [1]


def test_batch_limit(
    make_client: Any, settings: Settings, predict_headers: dict[str, str], stored: Any
) -> None:
    small = make_client(settings.model_copy(update={"max_batch_windows": 2}))
    with stored.nothing():
        resp = small.post(
            "/v1/predictions:batch", json={"windows": [window(5)] * 3}, headers=predict_headers
        )
    assert resp.status_code == 422
    assert resp.json()["errors"][0]["field"] == "windows"


def _field(resp: Any) -> str:
    assert resp.headers["content-type"].startswith("application/problem+json")
    return str(resp.json()["errors"][0]["field"])


@pytest.mark.parametrize(
    ("mutate", "field"),
    [
        (lambda w: w["psi"].__setitem__(4, float("nan")), "psi[4]"),
        (lambda w: w["r"].__setitem__(2, float("inf")), "r[2]"),
        (lambda w: w["r"].pop(), "r"),
        (lambda w: w["depth"].__setitem__(7, -0.5), "depth[7]"),
        (lambda w: w["r"].__setitem__(5, 0.0), "r[5]"),
        (lambda w: w["r"].__setitem__(6, -9.5), "r[6]"),
        (lambda w: w["psi"].__setitem__(3, 45.0), "psi[3]"),  # degrees sent by mistake
        (lambda w: w.update(hoist_force=[1.0, 2.0]), "hoist_force"),
        (lambda w: w.update(dt=None), "dt"),
        (lambda w: w.update(dt=-0.1), "dt"),
        (lambda w: w.update(t=[0.1 * i for i in range(20)]), "t"),
        (lambda w: w.update(bogus=1), "bogus"),
        (lambda w: w.update(material={"cohesion": -5.0}), "material.cohesion"),
        (lambda w: w.update(model={"name": "no-such-model"}), "model.name"),
        (lambda w: w.update(model={"name": "test-hpinn", "version": "99"}), "model.version"),
        (lambda w: w.update(model={"name": "test-hpinn", "alias": "nope"}), "model.alias"),
    ],
)
def test_bad_input_names_the_field_and_stores_nothing(
    client: TestClient, predict_headers: dict[str, str], stored: Any, mutate: Any, field: str
) -> None:
    body = window(20)
    mutate(body)
    with stored.nothing():
        resp = client.post(
            "/v1/predictions",
            content=json.dumps(body),  # json.dumps writes NaN/Infinity literals
            headers={**predict_headers, "content-type": "application/json"},
        )
    assert 400 <= resp.status_code < 500, resp.text
    assert _field(resp) == field, resp.json()


def test_inputs_far_outside_the_model_range_are_refused_not_served_as_nulls(
    client: TestClient, predict_headers: dict[str, str], stored: Any
) -> None:
    absurd = window(20)
    absurd["r"] = [1e300] * 20
    with stored.nothing():
        single = client.post("/v1/predictions", json=absurd, headers=predict_headers)
        batch = client.post(
            "/v1/predictions:batch", json={"windows": [window(20), absurd]}, headers=predict_headers
        )
    assert single.status_code == 422, single.text
    assert _field(single) == "r[0]" and "travel" in single.json()["detail"]
    assert batch.status_code == 422 and _field(batch) == "windows[1].r[0]"


def test_rope_parallel_to_the_handle_is_422_naming_psi_and_r(
    client: TestClient, predict_headers: dict[str, str], stored: Any
) -> None:
    from hpinn.physics.config import load_shovel

    shovel = load_shovel("wk55")
    # u(ψ) = (sin ψ, −cos ψ) points at the sheave S: the rope runs along the handle there
    aligned = math.atan2(shovel.sheave_x, -shovel.sheave_y)
    body = window(20)
    body["psi"][9] = aligned
    with stored.nothing():
        resp = client.post(
            "/v1/predictions:batch", json={"windows": [window(20), body]}, headers=predict_headers
        )
    assert resp.status_code == 422, resp.text
    fields = [e["field"] for e in resp.json()["errors"]]
    assert fields == ["windows[1].psi[9]", "windows[1].r[9]"]
    assert "parallel" in resp.json()["detail"]


def test_window_length_limits(
    make_client: Any, settings: Settings, predict_headers: dict[str, str], stored: Any
) -> None:
    small = make_client(settings.model_copy(update={"max_window_steps": 16}))
    with stored.nothing():
        short = small.post("/v1/predictions", json=window(2), headers=predict_headers)
        long = small.post("/v1/predictions", json=window(17), headers=predict_headers)
        batch = small.post(
            "/v1/predictions:batch",
            json={"windows": [window(10), window(17)]},
            headers=predict_headers,
        )
    assert short.status_code == 422 and _field(short) == "psi"
    assert long.status_code == 422 and _field(long) == "psi"
    assert "HPINN_MAX_WINDOW_STEPS" in long.json()["detail"]
    assert batch.status_code == 422 and _field(batch) == "windows[1].psi"
    assert small.post("/v1/predictions", json=window(16), headers=predict_headers).is_success


def test_batch_bad_window_is_named_with_its_index(
    client: TestClient, predict_headers: dict[str, str], stored: Any
) -> None:
    bad = window(10)
    bad["depth"][3] = -1.0
    with stored.nothing():
        resp = client.post(
            "/v1/predictions:batch", json={"windows": [window(10), bad]}, headers=predict_headers
        )
    assert resp.status_code == 422 and _field(resp) == "windows[1].depth[3]"


def test_oversized_body_is_413_before_parsing(
    make_client: Any, settings: Settings, predict_headers: dict[str, str], stored: Any
) -> None:
    small = make_client(settings.model_copy(update={"max_body_bytes": 2048}))
    payload = json.dumps(window(400)).encode()
    assert len(payload) > 2048
    with stored.nothing():
        declared = small.post(
            "/v1/predictions",
            content=payload,
            headers={**predict_headers, "content-type": "application/json"},
        )

        def chunks() -> Iterator[bytes]:  # no Content-Length: counted while streaming
            for i in range(0, len(payload), 512):
                yield payload[i : i + 512]

        streamed = small.post(
            "/v1/predictions",
            content=chunks(),
            headers={**predict_headers, "content-type": "application/json"},
        )
    for resp in (declared, streamed):
        assert resp.status_code == 413, resp.text
        assert resp.headers["content-type"].startswith("application/problem+json")


def test_failure_after_the_model_call_stores_nothing(
    client: TestClient,
    predict_headers: dict[str, str],
    stored: Any,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import app.predictions.router as router

    def broken(outcome: Any) -> Any:
        assert outcome.run.id  # the model ran and the run was flushed
        raise RuntimeError("response assembly failed")

    monkeypatch.setattr(router, "to_single_response", broken)
    # the app is started by `client`; this second client only relays the 500 response
    relay = TestClient(client.app, raise_server_exceptions=False)
    with stored.nothing():
        resp = relay.post("/v1/predictions", json=window(20), headers=predict_headers)
    assert resp.status_code == 500
    assert resp.json()["title"] == "Internal error"


def test_listing_filters_and_cursor_pagination(
    client: TestClient, predict_headers: dict[str, str]
) -> None:
    shovel = f"shovel-{np.random.default_rng().integers(1 << 30)}"
    ids = []
    for i in range(5):
        body = window(10, shovel_id=shovel, cycle_id=f"cyc-{i % 2}")
        ids.append(client.post("/v1/predictions", json=body, headers=predict_headers).json()["id"])
    seen: list[str] = []
    cursor = None
    while True:
        params: dict[str, Any] = {"shovel_id": shovel, "limit": 2}
        if cursor:
            params["cursor"] = cursor
        page = client.get("/v1/predictions", params=params, headers=predict_headers).json()
        seen += [item["id"] for item in page["items"]]
        cursor = page["next_cursor"]
        if cursor is None:
            break
    assert sorted(seen) == sorted(ids) and len(seen) == 5  # newest first, no duplicates
    cyc = client.get(
        "/v1/predictions",
        params={"shovel_id": shovel, "cycle_id": "cyc-1"},
        headers=predict_headers,
    ).json()
    assert sorted(item["id"] for item in cyc["items"]) == sorted([ids[1], ids[3]])
    later = client.get(
        "/v1/predictions",
        params={"shovel_id": shovel, "created_after": "2999-01-01T00:00:00Z"},
        headers=predict_headers,
    ).json()
    assert later["items"] == []
    other = client.get(
        "/v1/predictions",
        params={"shovel_id": shovel, "model_version": "nope"},
        headers=predict_headers,
    ).json()
    assert other["items"] == []
    bad = client.get("/v1/predictions", params={"cursor": "%%%"}, headers=predict_headers)
    assert bad.status_code == 422 and _field(bad) == "cursor"


def test_listing_by_time_range_and_model_version(
    client: TestClient, predict_headers: dict[str, str]
) -> None:
    shovel = f"range-{np.random.default_rng().integers(1 << 30)}"
    outs = [
        client.post(
            "/v1/predictions", json=window(10, shovel_id=shovel), headers=predict_headers
        ).json()
        for _ in range(5)
    ]
    ids = [o["id"] for o in outs]
    middle = outs[2]["created_at"]

    def listed(**params: str) -> list[str]:
        page = client.get(
            "/v1/predictions", params={"shovel_id": shovel, **params}, headers=predict_headers
        ).json()
        return [item["id"] for item in page["items"]]

    assert listed(created_after=middle) == ids[:1:-1]  # newest first, the bound included
    assert listed(created_before=middle) == ids[1::-1]  # the bound excluded
    assert listed(created_after=outs[1]["created_at"], created_before=outs[4]["created_at"]) == [
        ids[3],
        ids[2],
        ids[1],
    ]
    version = outs[0]["model"]["version"]
    assert listed(model_name="test-hpinn", model_version=version) == ids[::-1]
    summary = client.get(
        "/v1/predictions/summary",
        params={"shovel_id": shovel, "created_after": middle},
        headers=predict_headers,
    ).json()
    assert summary["runs"] == 3 and summary["by_model_version"][0]["model_version"] == version


def test_unknown_prediction_is_404(client: TestClient, predict_headers: dict[str, str]) -> None:
    resp = client.get("/v1/predictions/does-not-exist", headers=predict_headers)
    assert resp.status_code == 404
    assert resp.headers["content-type"].startswith("application/problem+json")


def test_summary_counts_latency_and_residuals_by_version(
    client: TestClient, predict_headers: dict[str, str]
) -> None:
    shovel = f"sum-{np.random.default_rng().integers(1 << 30)}"
    first = client.post("/v1/predictions", json=window(20), headers=predict_headers).json()
    measured = (np.asarray(first["hoist_force"]) + 500.0).tolist()
    for _ in range(3):
        client.post(
            "/v1/predictions",
            json=window(20, shovel_id=shovel, hoist_force=measured),
            headers=predict_headers,
        )
    client.post(
        "/v1/predictions:batch",
        json={"windows": [window(20, shovel_id=shovel)] * 2},
        headers=predict_headers,
    )
    summary = client.get(
        "/v1/predictions/summary", params={"shovel_id": shovel}, headers=predict_headers
    ).json()
    assert summary["runs"] == 4 and summary["windows"] == 5
    (version,) = summary["by_model_version"]
    assert version["model_name"] == "test-hpinn" and version["runs"] == 4
    lat = version["latency_ms"]
    assert 0 < lat["p50"] <= lat["p90"] <= lat["p99"]
    hoist = version["residuals"]["hoist_force"]
    assert hoist["windows"] == 3
    assert hoist["rmse_mean"] == pytest.approx(500.0, rel=1e-4)
    assert version["residuals"]["crowd_force"]["windows"] == 0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_stored_window_blob_is_exactly_safetensors(seed: int) -> None:
    from safetensors.numpy import save

    from app.predictions.storage import decode_arrays, encode_arrays

    rng = np.random.default_rng(seed)
    names = ["psi", "r", "depth", "out_hoist_force", "measured_crowd_force", "r_ddot"]
    arrays = {n: rng.standard_normal(int(rng.integers(3, 50))) for n in names[: 2 + seed * 2]}
    blob = encode_arrays(arrays)
    assert blob == save(arrays)
    back = decode_arrays(blob)
    assert set(back) == set(arrays)
    for name, value in arrays.items():
        assert np.array_equal(back[name], value)
    with pytest.raises(ValueError, match="1-D"):
        encode_arrays({"psi": np.zeros((2, 3))})

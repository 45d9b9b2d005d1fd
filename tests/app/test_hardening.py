"""Regressions of the hardening issue (#11): the right model for a version, upload races,
unusable checkpoints and alias moves, 4xx (never 500) for absurd inputs, nothing non-finite
stored, a 500 that keeps the connection, outages as 503, headers, contract, small ones."""

from __future__ import annotations

import json
import math
import shutil
import threading
import uuid
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from pydantic import SecretStr
from sqlalchemy import select

from app.core.db import make_engine, make_session_factory, session_scope
from app.core.errors import Conflict
from app.core.settings import Settings
from app.registry import service as registry
from app.registry.models import ModelVersion
from tests.app.test_predictions import count_runs, window


def _files(checkpoint: Path, manifest: bytes | None = None) -> dict[str, Any]:
    return {
        "manifest": ("manifest.json", manifest or (checkpoint / "manifest.json").read_bytes()),
        "weights": ("model.safetensors", (checkpoint / "model.safetensors").read_bytes()),
    }


def _unique() -> str:
    return f"h-{uuid.uuid4().hex[:10]}"


def _manifest(checkpoint: Path, **changes: Any) -> dict[str, Any]:
    data: dict[str, Any] = json.loads((checkpoint / "manifest.json").read_text())
    for key, value in changes.items():
        data[key] = {**data[key], **value} if isinstance(value, dict) else value
    return data


# --- 1. the cache serves the version's own model -------------------------------------------


def test_same_weights_other_manifest_is_served_by_its_own_model(
    client: TestClient, admin_headers: dict[str, str], checkpoint: Path
) -> None:
    name = _unique()
    first = client.post(
        "/v1/models",
        files=_files(checkpoint),
        data={"name": name, "version": "a"},
        headers=admin_headers,
    )
    assert first.status_code == 201, first.text
    other = _manifest(checkpoint, material={"cohesion": 90000.0, "density": 2500.0})
    second = client.post(
        "/v1/models",
        files=_files(checkpoint, json.dumps(other).encode()),
        data={"name": name, "version": "b"},
        headers=admin_headers,
    )
    assert second.status_code == 201, second.text
    assert first.json()["sha256"] == second.json()["sha256"]
    out = {}
    for label in ("a", "b"):
        body = {**window(30), "model": {"name": name, "version": label}}
        resp = client.post("/v1/predictions", json=body, headers=admin_headers)
        assert resp.status_code == 200, resp.text
        assert resp.json()["model"]["version"] == label
        out[label] = resp.json()["tangential_resistance"]
    assert out["a"] != out["b"]  # the material of each manifest, not one cached model


# --- 2. concurrent uploads -------------------------------------------------------------------


def test_concurrent_registrations_of_one_version_one_wins_files_intact(
    settings: Settings, client: TestClient, checkpoint: Path
) -> None:
    name = _unique()
    engine = make_engine(settings.database_url)
    factory = make_session_factory(engine)
    barrier = threading.Barrier(6)
    outcomes: list[str] = []

    def register() -> None:
        barrier.wait()
        try:
            with session_scope(factory) as session:
                registry.register_version(
                    session=session,
                    data_dir=settings.data_dir,
                    checkpoint_dir=checkpoint,
                    model_name=name,
                    version="1",
                    source="upload",
                    smoke_test=False,
                )
            outcomes.append("ok")
        except Conflict:
            outcomes.append("conflict")
        except Exception as exc:  # the regression: anything else (500s)
            outcomes.append(f"error {type(exc).__name__}: {exc}")

    threads = [threading.Thread(target=register) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    try:
        assert sorted(outcomes) == ["conflict"] * 5 + ["ok"], outcomes
        with factory() as session:
            row = session.scalars(
                select(ModelVersion).where(ModelVersion.version == "1").join(ModelVersion.model)
            ).all()
            (version,) = [r for r in row if r.model.name == name]
            stored = settings.data_dir / version.storage_path
        assert (stored / "manifest.json").is_file() and (stored / "model.safetensors").is_file()
        siblings = list(stored.parent.iterdir())
        assert siblings == [stored]  # the losers left nothing behind
    finally:
        engine.dispose()
    body = {**window(20), "model": {"name": name, "version": "1"}}
    assert client.post("/v1/predictions", json=body).status_code in (200, 401)


# --- 3. unusable checkpoints, alias moves ----------------------------------------------------


@pytest.mark.parametrize(
    "changes",
    [
        {"kind": "no-such-kind"},
        {"architecture": {"hidden": 16}},
        {"normalisation": {"force_scale": [0.0, 0.0]}},
    ],
    ids=["unknown-kind", "architecture-mismatch", "degenerate-normalisation"],
)
def test_unbuildable_checkpoint_is_refused_and_nothing_is_stored(
    client: TestClient,
    admin_headers: dict[str, str],
    checkpoint: Path,
    settings: Settings,
    changes: dict[str, Any],
) -> None:
    name = _unique()
    bad = _manifest(checkpoint, **changes)
    resp = client.post(
        "/v1/models",
        files=_files(checkpoint, json.dumps(bad).encode()),
        data={"name": name, "aliases": "production"},
        headers=admin_headers,
    )
    assert resp.status_code == 422, resp.text
    assert resp.json()["errors"][0]["field"] == "checkpoint"
    assert str(settings.data_dir) not in resp.text
    assert not (settings.data_dir / "models" / name).exists()
    assert client.get(f"/v1/models/{name}/versions", headers=admin_headers).status_code == 404


def test_alias_move_onto_an_unloadable_version_leaves_the_alias(
    client: TestClient,
    admin_headers: dict[str, str],
    checkpoint: Path,
    make_checkpoint: Any,
    settings: Settings,
    tmp_path: Path,
) -> None:
    name = _unique()
    # weights of its own: no app of the test session has this model in its cache
    fresh = make_checkpoint(tmp_path / "fresh", version="2", seed=uuid.uuid4().int % 10_000 + 7)
    for label, ckpt, aliases in (("1", checkpoint, "production"), ("2", fresh, "")):
        up = client.post(
            "/v1/models",
            files=_files(ckpt),
            data={"name": name, "version": label, "aliases": aliases},
            headers=admin_headers,
        )
        assert up.status_code == 201, up.text
    engine = make_engine(settings.database_url)
    try:
        with make_session_factory(engine)() as session:
            v2 = registry.get_version(session=session, name=name, version="2")
            (settings.data_dir / v2.storage_path / "model.safetensors").write_bytes(b"broken")
    finally:
        engine.dispose()
    moved = client.put(
        f"/v1/models/{name}/aliases/production", json={"version": "2"}, headers=admin_headers
    )
    assert moved.status_code == 409, moved.text
    assert str(settings.data_dir) not in moved.text
    aliases = client.get(f"/v1/models/{name}/aliases", headers=admin_headers).json()
    assert [(a["alias"], a["version"]) for a in aliases] == [("production", "1")]
    ok = client.post(
        "/v1/predictions", json={**window(20), "model": {"name": name}}, headers=admin_headers
    )
    assert ok.status_code == 200, ok.text


# --- 4./5. bad inputs: 4xx naming the field, nothing stored ----------------------------------


def _with(n: int = 20, **changes: Any) -> dict[str, Any]:
    body = window(n)
    for key, value in changes.items():
        if callable(value):
            value(body)
        else:
            body[key] = value
    return body


def _set(name: str, index: int, value: Any) -> Any:
    def apply(body: dict[str, Any]) -> None:
        body.setdefault(name, [0.0] * len(body["psi"]))
        body[name][index] = value

    return apply


CASES: dict[str, tuple[dict[str, Any], str]] = {
    "3 samples without derivatives": (window(3), "psi"),
    "psi_dot 1e200": (_with(psi_dot=_set("psi_dot", 4, 1e200)), "psi_dot[4]"),
    "psi_ddot 1e300": (_with(psi_ddot=_set("psi_ddot", 2, 1e300)), "psi_ddot[2]"),
    "r 1e300": (_with(r=_set("r", 5, 1e300)), "r[5]"),
    "r_dot huge": (_with(r_dot=_set("r_dot", 1, 1e6)), "r_dot[1]"),
    "depth 1e6": (_with(depth=_set("depth", 7, 1e6)), "depth[7]"),
    "psi below range": (_with(psi=_set("psi", 3, -3.0)), "psi[3]"),
    "measured force 1e308": (_with(hoist_force=[1e308] * 20), "hoist_force[0]"),
    "dt too small": (_with(dt=1e-9), "dt"),
    "dt too large": (_with(dt=1e6), "dt"),
    "string number": (_with(psi=_set("psi", 0, "0.3")), "psi[0]"),
    "boolean number": (_with(r=_set("r", 0, True)), "r[0]"),
    "string dt": (_with(dt="0.1"), "dt"),
    "start_index beyond int32": (_with(start_index=2**31), "start_index"),
    "NUL in tag": (_with(shovel_id="a\x00b"), "body"),
    "control character tag": (_with(cycle_id="a\x01b"), "cycle_id"),
    "empty tag": (_with(shovel_id=""), "shovel_id"),
}


@pytest.mark.parametrize("case", list(CASES), ids=list(CASES))
def test_absurd_input_is_422_naming_the_field_and_stores_nothing(
    client: TestClient, predict_headers: dict[str, str], settings: Settings, case: str
) -> None:
    body, field = CASES[case]
    before = count_runs(settings)
    single = client.post("/v1/predictions", json=body, headers=predict_headers)
    batch = client.post(
        "/v1/predictions:batch", json={"windows": [window(20), body]}, headers=predict_headers
    )
    assert single.status_code == 422, single.text
    assert single.headers["content-type"] == "application/problem+json"
    assert single.json()["errors"][0]["field"] == field, single.json()
    assert batch.status_code == 422, batch.text
    expected = "body" if field == "body" else f"windows[1].{field}"
    assert batch.json()["errors"][0]["field"] == expected, batch.json()
    assert count_runs(settings) == before


def test_three_samples_with_all_derivatives_are_predicted(
    client: TestClient, predict_headers: dict[str, str]
) -> None:
    body = window(3)
    for name in ("psi_dot", "r_dot", "psi_ddot", "r_ddot"):
        body[name] = [0.01, 0.02, 0.01]
    resp = client.post("/v1/predictions", json=body, headers=predict_headers)
    assert resp.status_code == 200, resp.text
    assert resp.json()["steps"] == 3


def test_a_numerical_failure_inside_the_model_is_a_422_for_its_window(
    client: TestClient, predict_headers: dict[str, str], settings: Settings, monkeypatch: Any
) -> None:
    from hpinn.inference import Predictor

    real = Predictor.predict

    def failing(self: Predictor, windows: Any, material: Any = None) -> Any:
        if any(float(w.psi[0]) == 0.123 for w in windows):
            raise RuntimeError("linalg.cholesky: The factorization could not be completed")
        return real(self, windows, material)

    monkeypatch.setattr(Predictor, "predict", failing)
    bad = window(20)
    bad["psi"][0] = 0.123
    before = count_runs(settings)
    resp = client.post(
        "/v1/predictions:batch",
        json={"windows": [window(20), window(20), bad]},
        headers=predict_headers,
    )
    assert resp.status_code == 422, resp.text
    assert resp.json()["errors"][0]["field"] == "windows[2]"
    assert count_runs(settings) == before


def test_stored_values_are_finite(client: TestClient, predict_headers: dict[str, str]) -> None:
    body = window(20, hoist_force=[1.0e6] * 20, crowd_force=[4.0e5] * 20)
    resp = client.post("/v1/predictions", json=body, headers=predict_headers)
    assert resp.status_code == 200, resp.text
    stored = client.get(f"/v1/predictions/{resp.json()['id']}", headers=predict_headers).json()
    residual = stored["windows"][0]["residuals"]["hoist_force"]
    assert all(math.isfinite(residual[k]) for k in ("rmse", "mae"))


# --- 6. a 500 keeps the connection -------------------------------------------------------------


def test_unhandled_error_is_a_problem_document_not_a_dropped_connection(
    make_client: Any, settings: Settings
) -> None:
    client = make_client(settings)

    def boom() -> None:
        raise RuntimeError("/secret/server/path exploded")

    client.app.add_api_route("/boom", boom)
    # raise_server_exceptions is on: Starlette's server-error layer would re-raise here
    resp = client.get("/boom")
    assert resp.status_code == 500
    assert resp.headers["content-type"] == "application/problem+json"
    assert "/secret" not in resp.text
    assert client.get("/healthz").status_code == 200


# --- 7. database outage -> 503 -------------------------------------------------------------------


def test_database_unreachable_is_503_with_retry_after(
    make_client: Any, settings: Settings, predict_headers: dict[str, str]
) -> None:
    from sqlalchemy.exc import OperationalError

    client = make_client(settings)
    state = client.app.state.hpinn
    real = state.session_factory

    class Down:
        def __call__(self) -> Any:
            session = real()

            def fail(*args: Any, **kwargs: Any) -> Any:
                raise OperationalError("SELECT 1", {}, Exception("connection refused"))

            session.execute = fail
            session.scalars = fail
            session.scalar = fail
            session.get = fail
            return session

    state.session_factory = Down()
    try:
        resp = client.get("/v1/models", headers=predict_headers)
        pred = client.post("/v1/predictions", json=window(20), headers=predict_headers)
    finally:
        state.session_factory = real
    for r in (resp, pred):
        assert r.status_code == 503, r.text
        assert r.headers["retry-after"].isdigit()
        assert r.headers["content-type"] == "application/problem+json"


# --- 9. leaks and headers ------------------------------------------------------------------------


def test_security_headers_and_no_store_under_v1(
    client: TestClient, admin_headers: dict[str, str]
) -> None:
    created = client.post("/v1/keys", json={"scope": "predict", "name": "h"}, headers=admin_headers)
    assert created.status_code == 201
    health = client.get("/healthz")
    for resp in (created, health):
        assert resp.headers["x-content-type-options"] == "nosniff"
        assert resp.headers["referrer-policy"] == "no-referrer"
        assert resp.headers["x-frame-options"] == "DENY"
        assert "frame-ancestors 'none'" in resp.headers["content-security-policy"]
        assert "server" not in resp.headers
    assert created.headers["cache-control"] == "no-store"
    unauthorized = client.get("/v1/models")
    assert unauthorized.headers["cache-control"] == "no-store"


def test_docs_load_without_any_external_host(client: TestClient) -> None:
    page = client.get("/docs")
    assert page.status_code == 200
    assert "http://" not in page.text and "https://" not in page.text
    for asset in ("/docs/assets/swagger-ui-bundle.js", "/docs/assets/swagger-ui.css"):
        assert asset in page.text
        assert client.get(asset).status_code == 200


def test_unloadable_default_model_does_not_leak_server_paths(
    tmp_path: Path, checkpoint: Path, make_client: Any
) -> None:
    copy = tmp_path / "ckpt"
    shutil.copytree(checkpoint, copy)
    cfg = Settings(
        data_dir=tmp_path / "data",
        default_checkpoint=copy,
        job_executor="worker",
        auth_enabled=False,
        _env_file=None,  # type: ignore[call-arg]
    )
    from app.main import create_app
    from app.registry.runtime import ModelCache

    with TestClient(create_app(cfg, model_cache=ModelCache(capacity=2))) as c:
        engine = make_engine(cfg.database_url)
        try:
            with make_session_factory(engine)() as session:
                (version,) = session.scalars(select(ModelVersion)).all()
                (cfg.data_dir / version.storage_path / "model.safetensors").write_bytes(b"x")
        finally:
            engine.dispose()
    with TestClient(create_app(cfg, model_cache=ModelCache(capacity=2))) as c:
        ready = c.get("/readyz")
        pred = c.post("/v1/predictions", json=window(20))
    assert ready.status_code == 503 and pred.status_code == 503
    for resp in (ready, pred):
        assert str(tmp_path) not in resp.text and "safetensors" not in resp.text.lower()


# --- 12. contract ------------------------------------------------------------------------------


def test_405_lists_every_method_of_the_path(client: TestClient) -> None:
    resp = client.delete("/v1/models")
    assert resp.status_code == 405
    assert set(resp.headers["allow"].replace(" ", "").split(",")) == {"GET", "POST"}
    assert resp.headers["content-type"] == "application/problem+json"


def test_non_json_body_is_415(client: TestClient, predict_headers: dict[str, str]) -> None:
    resp = client.post(
        "/v1/predictions",
        content=b"psi=1",
        headers={**predict_headers, "content-type": "application/x-www-form-urlencoded"},
    )
    assert resp.status_code == 415, resp.text
    assert resp.headers["content-type"] == "application/problem+json"


@pytest.mark.parametrize(
    "request_args",
    [
        ("get", "/v1/predictions?cursor=", None),
        ("get", "/v1/predictions?model_name=a%00b", None),
        ("get", "/v1/predictions/x?window_offset=99999999999999999999", None),
        ("get", "/v1/models/a%00b/versions", None),
        ("delete", "/v1/keys/99999999999", None),
        ("post", "/v1/predictions:batch", {"windows": []}),
    ],
    ids=["empty-cursor", "nul-query", "offset-overflow", "nul-path", "id-overflow", "empty"],
)
def test_inputs_the_service_cannot_use_are_refused_by_the_schema(
    client: TestClient, admin_headers: dict[str, str], request_args: tuple[str, str, Any]
) -> None:
    method, url, body = request_args
    resp = client.request(method, url, json=body, headers=admin_headers)
    assert resp.status_code == 422, resp.text
    assert resp.headers["content-type"] == "application/problem+json"


def test_every_route_documents_its_problem_statuses(client: TestClient) -> None:
    schema = client.get("/openapi.json").json()
    for path, item in schema["paths"].items():
        for method, op in item.items():
            codes = set(op["responses"])
            assert {"422", "503"} <= codes, (method, path, codes)
            if path.startswith("/v1"):
                assert {"401", "403"} <= codes, (method, path, codes)
            for code, response in op["responses"].items():
                if code.startswith(("4", "5")):
                    assert "application/problem+json" in response["content"], (path, code)


# --- 13. small ones ----------------------------------------------------------------------------


def test_the_last_active_admin_key_cannot_be_revoked(tmp_path: Path, make_client: Any) -> None:
    cfg = Settings(
        data_dir=tmp_path,
        default_checkpoint=None,
        job_executor="worker",
        bootstrap_admin_key=SecretStr("hpinn_0123abcd_" + "s" * 32),
        _env_file=None,  # type: ignore[call-arg]
    )
    client = make_client(cfg)
    headers = {"Authorization": "Bearer hpinn_0123abcd_" + "s" * 32}
    (key,) = client.get("/v1/keys", headers=headers).json()
    resp = client.delete(f"/v1/keys/{key['id']}", headers=headers)
    assert resp.status_code == 409, resp.text
    assert client.get("/v1/keys", headers=headers).status_code == 200
    other = client.post("/v1/keys", json={"scope": "admin"}, headers=headers).json()
    assert client.delete(f"/v1/keys/{key['id']}", headers=headers).status_code == 200
    assert (
        client.get("/v1/keys", headers={"Authorization": f"Bearer {other['key']}"}).status_code
        == 200
    )


def test_data_directory_and_sqlite_file_are_private(tmp_path: Path, make_client: Any) -> None:
    data = tmp_path / "private"
    cfg = Settings(
        data_dir=data,
        default_checkpoint=None,
        job_executor="worker",
        _env_file=None,  # type: ignore[call-arg]
    )
    make_client(cfg)
    assert data.stat().st_mode & 0o777 == 0o700
    assert (data / "hpinn.db").stat().st_mode & 0o777 == 0o600


def test_malformed_bootstrap_key_is_refused_by_the_settings() -> None:
    with pytest.raises(ValueError, match="HPINN_BOOTSTRAP_ADMIN_KEY"):
        Settings(bootstrap_admin_key=SecretStr("not-a-key"), _env_file=None)  # type: ignore[call-arg]

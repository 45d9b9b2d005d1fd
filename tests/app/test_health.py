"""/healthz, /readyz (database and warmed default model), OpenAPI at /docs."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app.core.settings import Settings
from app.main import create_app
from app.registry.runtime import ModelCache


def test_healthz(client: TestClient) -> None:
    assert client.get("/healthz").json() == {"status": "ok"}


def test_readyz_ready_with_the_default_model_warmed(client: TestClient) -> None:
    resp = client.get("/readyz")
    assert resp.status_code == 200, resp.text
    body = resp.json()
    assert body["status"] == "ready" and body["checks"]["database"] == "ok"
    assert "test-hpinn" in body["checks"]["model"] and "warmed" in body["checks"]["model"]


def test_readyz_not_ready_without_a_model(make_client: Any, tmp_path: Path) -> None:
    bare = Settings(
        data_dir=tmp_path, default_checkpoint=None, job_executor="worker", _env_file=None
    )  # type: ignore[call-arg]
    resp = make_client(bare).get("/readyz")
    assert resp.status_code == 503
    assert resp.json()["checks"]["database"] == "ok"
    assert "no default model" in resp.json()["checks"]["model"]


def test_readyz_not_ready_when_database_is_gone(make_client: Any, settings: Settings) -> None:
    c = make_client(settings)
    c.app.state.hpinn.engine.dispose()
    c.app.state.hpinn.session_factory.configure(bind=_broken_engine())
    resp = c.get("/readyz")
    assert resp.status_code == 503 and resp.json()["checks"]["database"].startswith("unreachable")


def _broken_engine() -> Any:
    from app.core.db import make_engine

    return make_engine("postgresql+psycopg://nobody@127.0.0.1:1/none?connect_timeout=1")


def test_openapi_documents_the_api(client: TestClient) -> None:
    spec = client.get("/openapi.json").json()
    for path in (
        "/v1/predictions",
        "/v1/predictions:batch",
        "/v1/predictions/summary",
        "/v1/models",
        "/v1/models/{name}/aliases/{alias}",
        "/healthz",
        "/readyz",
    ):
        assert path in spec["paths"], path
    for path, schema in (
        ("/v1/predictions", "PredictionOut"),
        ("/v1/predictions:batch", "BatchPredictionOut"),
    ):  # the routes return pre-rendered JSON; the documented schema must stay
        ok = spec["paths"][path]["post"]["responses"]["200"]["content"]["application/json"]
        assert ok["schema"] == {"$ref": f"#/components/schemas/{schema}"}
    assert client.get("/docs").status_code == 200


def test_readyz_without_the_shipped_checkpoint_says_so_and_how_to_fix_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    import app.main
    import hpinn.checkpoint

    missing = tmp_path / "no-such-checkpoint"
    monkeypatch.setattr(hpinn.checkpoint, "default_checkpoint_path", lambda: missing)
    monkeypatch.setattr(app.main, "default_checkpoint_path", lambda: missing)
    bare = Settings(data_dir=tmp_path, job_executor="worker", _env_file=None)  # type: ignore[call-arg]
    assert bare.default_checkpoint is None
    with (
        caplog.at_level("INFO", logger="hpinn.service"),
        TestClient(create_app(bare, model_cache=ModelCache(capacity=1))) as c,
    ):
        resp = c.get("/readyz")
    assert resp.status_code == 503
    (reason,) = resp.json()["checks"]["startup"]
    assert f"shipped checkpoint hpinn/checkpoints/{missing.name} is not present" in reason
    assert str(tmp_path) not in resp.text  # the path is logged, not served
    assert "HPINN_DEFAULT_CHECKPOINT" in reason and "HPINN_DEFAULT_MODEL_NAME" in reason
    assert "NOT READY" in caplog.text and str(missing) in caplog.text
    assert c.get("/healthz").status_code == 200


def test_the_shipped_checkpoint_is_the_default_once_it_exists(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, checkpoint: Path
) -> None:
    import hpinn.checkpoint

    monkeypatch.setattr(hpinn.checkpoint, "default_checkpoint_path", lambda: checkpoint)
    shipped = Settings(data_dir=tmp_path, job_executor="worker", _env_file=None)  # type: ignore[call-arg]
    assert shipped.default_checkpoint == checkpoint
    with TestClient(create_app(shipped, model_cache=ModelCache(capacity=1))) as c:
        ready = c.get("/readyz")
    assert ready.status_code == 200 and "test-hpinn:1 loaded and warmed" in ready.text


def test_readyz_follows_a_moved_alias_and_warms_its_new_target(
    tmp_path: Path, checkpoint: Path, other_checkpoint: Path
) -> None:
    from app.core.db import session_scope
    from app.registry import service as registry

    cfg = Settings(
        data_dir=tmp_path,
        default_checkpoint=checkpoint,
        job_executor="worker",
        auth_enabled=False,
        _env_file=None,  # type: ignore[call-arg]
    )
    cache = ModelCache(capacity=4)
    with TestClient(create_app(cfg, model_cache=cache)) as c:
        up = c.post(
            "/v1/models",
            files={
                "manifest": ("manifest.json", (other_checkpoint / "manifest.json").read_bytes()),
                "weights": (
                    "model.safetensors",
                    (other_checkpoint / "model.safetensors").read_bytes(),
                ),
            },
        )
        assert up.status_code == 201, up.text
        # another replica moves production: this process has not loaded version 2
        factory = c.app.state.hpinn.session_factory  # type: ignore[attr-defined]
        with session_scope(factory) as session:
            registry.move_alias(session=session, name="test-hpinn", alias="production", version="2")
        sha2 = up.json()["sha256"]
        assert cache.peek(sha256=sha2, kind="hpinn") is None
        ready = c.get("/readyz")
        assert ready.status_code == 200, ready.text
        assert ready.json()["checks"]["model"] == "test-hpinn:2 loaded and warmed"
        # moved through the API (rollback included), the target is warmed at once
        back = c.post("/v1/models/test-hpinn/aliases/production:rollback")
        assert back.status_code == 200 and back.json()["version"] == "1"
        entry = cache.peek(sha256=back.json()["sha256"], kind="hpinn")
        assert entry is not None and entry.warmed
        assert c.get("/readyz").json()["checks"]["model"] == "test-hpinn:1 loaded and warmed"

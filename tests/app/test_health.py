"""/healthz, /readyz (database and warmed default model), OpenAPI at /docs."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from fastapi.testclient import TestClient

from app.core.settings import Settings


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
    assert client.get("/docs").status_code == 200

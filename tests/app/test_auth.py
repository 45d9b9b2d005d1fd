"""API keys per scope: none -> 401, wrong scope -> 403, revoked -> 401; both headers; the
first admin key at first start; disabling auth; key management over HTTP and the CLI."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from pydantic import SecretStr
from sqlalchemy import select
from typer.testing import CliRunner

from app.core.db import make_engine, make_session_factory
from app.core.settings import Settings
from app.keys.models import ApiKey

WINDOW = {
    "psi": [0.3, 0.35, 0.4, 0.45],
    "r": [9.5, 9.6, 9.7, 9.8],
    "depth": [0, 0.1, 0.2, 0.3],
    "dt": 0.1,
}


def test_no_key_is_401_problem(client: TestClient) -> None:
    for method, path in (
        ("GET", "/v1/models"),
        ("POST", "/v1/predictions"),
        ("GET", "/v1/predictions"),
        ("GET", "/v1/keys"),
    ):
        resp = client.request(method, path, json=WINDOW if method == "POST" else None)
        assert resp.status_code == 401, path
        assert resp.headers["content-type"].startswith("application/problem+json")
        assert resp.headers["www-authenticate"] == "Bearer"


def test_unknown_and_malformed_keys_are_401(client: TestClient, predict_key: str) -> None:
    forged = predict_key[:-4] + ("AAAA" if not predict_key.endswith("AAAA") else "BBBB")
    for key in (forged, "hpinn_zzzzzzzz_" + "x" * 40, "not-a-key"):
        resp = client.get("/v1/models", headers={"Authorization": f"Bearer {key}"})
        assert resp.status_code == 401


def test_predict_scope_reads_and_predicts_but_is_403_on_admin_routes(
    client: TestClient, predict_headers: dict[str, str], checkpoint: Path
) -> None:
    assert client.get("/v1/models", headers=predict_headers).status_code == 200
    assert client.post("/v1/predictions", json=WINDOW, headers=predict_headers).status_code == 200
    for method, path, kwargs in (
        ("GET", "/v1/keys", {}),
        ("POST", "/v1/keys", {"json": {"scope": "predict"}}),
        ("PUT", "/v1/models/test-hpinn/aliases/staging", {"json": {"version": "1"}}),
        ("POST", "/v1/models", {"files": {"archive": ("a.zip", b"x")}}),
    ):
        resp = client.request(method, path, headers=predict_headers, **kwargs)
        assert resp.status_code == 403, (path, resp.text)
        assert "admin" in resp.json()["detail"]


def test_admin_implies_predict_and_x_api_key_header_works(
    client: TestClient, admin_key: str
) -> None:
    resp = client.post("/v1/predictions", json=WINDOW, headers={"X-API-Key": admin_key})
    assert resp.status_code == 200


def test_revoked_key_is_401_and_keys_are_stored_hashed(
    client: TestClient, admin_headers: dict[str, str], settings: Settings
) -> None:
    created = client.post(
        "/v1/keys", json={"scope": "predict", "name": "to revoke"}, headers=admin_headers
    )
    assert created.status_code == 201
    key = created.json()["key"]
    headers = {"Authorization": f"Bearer {key}"}
    assert client.get("/v1/models", headers=headers).status_code == 200
    engine = make_engine(settings.database_url)
    with make_session_factory(engine)() as session:
        row = session.scalars(select(ApiKey).where(ApiKey.id == created.json()["id"])).one()
        assert row.key_hash == hashlib.sha256(key.encode()).hexdigest()
        assert key not in (row.key_hash, row.prefix, row.name)
    engine.dispose()
    listed = client.get("/v1/keys", headers=admin_headers).json()
    assert all("key" not in item for item in listed)
    revoked = client.delete(f"/v1/keys/{created.json()['id']}", headers=admin_headers)
    assert revoked.status_code == 200 and revoked.json()["revoked_at"] is not None
    assert client.get("/v1/models", headers=headers).status_code == 401
    assert client.delete("/v1/keys/999999", headers=admin_headers).status_code == 404


def test_first_start_prints_one_admin_key_once(
    make_client: Any, tmp_path: Path, checkpoint: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    fresh = Settings(
        data_dir=tmp_path, default_checkpoint=checkpoint, job_executor="worker", _env_file=None
    )  # type: ignore[call-arg]
    make_client(fresh)
    printed = capsys.readouterr().out
    key = next(line.strip() for line in printed.splitlines() if line.strip().startswith("hpinn_"))
    restarted = make_client(fresh)
    assert "hpinn_" not in capsys.readouterr().out  # printed once only
    assert restarted.get("/v1/keys", headers={"Authorization": f"Bearer {key}"}).status_code == 200


def test_bootstrap_key_setting_is_used(make_client: Any, tmp_path: Path, checkpoint: Path) -> None:
    key = "hpinn_0123abcd_" + "s" * 32
    fresh = Settings(
        data_dir=tmp_path,
        default_checkpoint=checkpoint,
        job_executor="worker",
        bootstrap_admin_key=SecretStr(key),
        _env_file=None,
    )  # type: ignore[call-arg]
    c = make_client(fresh)
    assert c.get("/v1/keys", headers={"X-API-Key": key}).status_code == 200


def test_auth_disabled_is_explicit_and_logged(
    make_client: Any, settings: Settings, caplog: pytest.LogCaptureFixture
) -> None:
    open_settings = settings.model_copy(update={"auth_enabled": False})
    with caplog.at_level("WARNING", logger="hpinn.service"):
        c = make_client(open_settings)
    assert "AUTHENTICATION IS DISABLED" in caplog.text
    assert c.get("/v1/keys").status_code == 200


def test_production_refuses_disabled_auth_without_the_second_switch(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="HPINN_ALLOW_UNAUTHENTICATED_PRODUCTION"):
        Settings(
            data_dir=tmp_path,
            env="production",
            auth_enabled=False,
            default_checkpoint=None,
            _env_file=None,
        )  # type: ignore[call-arg]
    ok = Settings(
        data_dir=tmp_path,
        env="production",
        auth_enabled=False,
        default_checkpoint=None,
        allow_unauthenticated_production=True,
        _env_file=None,
    )  # type: ignore[call-arg]
    assert not ok.auth_enabled


def test_cli_keys_create_list_revoke(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from app.cli import app as cli

    monkeypatch.setenv("HPINN_DATA_DIR", str(tmp_path))
    monkeypatch.delenv("HPINN_DATABASE_URL", raising=False)
    runner = CliRunner()
    created = runner.invoke(cli, ["keys", "create", "--scope", "predict", "--name", "planner"])
    assert created.exit_code == 0, created.output
    assert "hpinn_" in created.output
    listed = runner.invoke(cli, ["keys", "list"])
    assert (
        "planner" in listed.output and created.output.split(": ")[-1].strip() not in listed.output
    )
    assert runner.invoke(cli, ["keys", "revoke", "1"]).exit_code == 0
    assert "revoked: 20" in runner.invoke(cli, ["keys", "list"]).output
    bad = runner.invoke(cli, ["keys", "create", "--scope", "root"])
    assert bad.exit_code != 0 and "scope" in bad.output
    current = runner.invoke(cli, ["db", "current"])
    assert current.exit_code == 0 and "current:" in current.output

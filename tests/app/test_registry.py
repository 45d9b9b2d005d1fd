"""Model registry: listing, uploads (files, zip, tar.gz), sha256 verification, aliases, hot
reload and rollback; the default model registered at start-up."""

from __future__ import annotations

import io
import json
import tarfile
import uuid
import zipfile
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app.core.settings import Settings

WINDOW = {
    "psi": [0.3 + 0.01 * i for i in range(20)],
    "r": [9.5 + 0.05 * i for i in range(20)],
    "depth": [0.5] * 20,
    "dt": 0.1,
}


def _files(checkpoint: Path) -> dict[str, Any]:
    return {
        "manifest": ("manifest.json", (checkpoint / "manifest.json").read_bytes()),
        "weights": ("model.safetensors", (checkpoint / "model.safetensors").read_bytes()),
    }


def _unique() -> str:
    return f"m-{uuid.uuid4().hex[:10]}"


def _upload(
    client: TestClient, headers: dict[str, str], checkpoint: Path, name: str, **data: str
) -> Any:
    return client.post(
        "/v1/models", files=_files(checkpoint), data={"name": name, **data}, headers=headers
    )


def test_default_checkpoint_is_registered_with_production_alias(
    client: TestClient, predict_headers: dict[str, str], checkpoint: Path
) -> None:
    models = client.get("/v1/models", headers=predict_headers).json()
    default = next(m for m in models if m["name"] == "test-hpinn")
    assert "production" in default["aliases"]
    versions = client.get("/v1/models/test-hpinn/versions", headers=predict_headers).json()
    manifest = json.loads((checkpoint / "manifest.json").read_text())
    (prod,) = [v for v in versions if "production" in v["aliases"]]
    assert prod["sha256"] == manifest["weights_sha256"] and prod["source"] == "default"


def test_restart_does_not_register_the_default_twice_nor_move_its_alias(
    make_client: Any, settings: Settings, client: TestClient, predict_headers: dict[str, str]
) -> None:
    before = client.get("/v1/models/test-hpinn/versions", headers=predict_headers).json()
    restarted = make_client(settings)
    after = restarted.get("/v1/models/test-hpinn/versions", headers=predict_headers).json()
    assert after == before


def test_upload_files_then_alias_move_is_hot_and_rollback_moves_back(
    client: TestClient,
    admin_headers: dict[str, str],
    checkpoint: Path,
    other_checkpoint: Path,
) -> None:
    name = _unique()
    first = _upload(client, admin_headers, checkpoint, name, version="1", aliases="production")
    assert first.status_code == 201, first.text
    assert first.json()["aliases"] == ["production"]
    second = _upload(client, admin_headers, other_checkpoint, name, version="2")
    assert second.status_code == 201 and second.json()["aliases"] == []
    body = {**WINDOW, "model": {"name": name}}

    served = client.post("/v1/predictions", json=body, headers=admin_headers).json()
    assert served["model"]["version"] == "1"

    moved = client.put(
        f"/v1/models/{name}/aliases/production", json={"version": "2"}, headers=admin_headers
    )
    assert moved.status_code == 200 and moved.json()["version"] == "2"
    hot = client.post("/v1/predictions", json=body, headers=admin_headers).json()
    assert hot["model"]["version"] == "2"
    assert hot["model"]["sha256"] == second.json()["sha256"] != first.json()["sha256"]
    assert hot["hoist_force"] != served["hoist_force"]  # other weights really served it
    stored = client.get(f"/v1/predictions/{hot['id']}", headers=admin_headers).json()
    assert stored["model"]["version"] == "2"

    back = client.post(f"/v1/models/{name}/aliases/production:rollback", headers=admin_headers)
    assert back.status_code == 200 and back.json()["version"] == "1"
    again = client.post("/v1/predictions", json=body, headers=admin_headers).json()
    assert again["model"]["version"] == "1"
    assert again["hoist_force"] == pytest.approx(served["hoist_force"])

    pinned = client.post(
        "/v1/predictions",
        json={**WINDOW, "model": {"name": name, "version": "2"}},
        headers=admin_headers,
    ).json()
    assert pinned["model"]["version"] == "2"
    aliases = client.get(f"/v1/models/{name}/aliases", headers=admin_headers).json()
    assert [(a["alias"], a["version"]) for a in aliases] == [("production", "1")]


def _archive(checkpoint: Path, kind: str) -> bytes:
    buf = io.BytesIO()
    if kind == "zip":
        with zipfile.ZipFile(buf, "w") as zf:
            for f in ("manifest.json", "model.safetensors"):
                zf.write(checkpoint / f, f"ckpt/{f}")
    else:
        with tarfile.open(fileobj=buf, mode="w:gz") as tf:
            for f in ("manifest.json", "model.safetensors"):
                tf.add(checkpoint / f, arcname=f)
    return buf.getvalue()


@pytest.mark.parametrize("kind", ["zip", "tar.gz"])
def test_upload_archive(
    client: TestClient, admin_headers: dict[str, str], checkpoint: Path, kind: str
) -> None:
    name = _unique()
    resp = client.post(
        "/v1/models",
        files={"archive": (f"ckpt.{kind}", _archive(checkpoint, kind))},
        data={"name": name, "aliases": "staging"},
        headers=admin_headers,
    )
    assert resp.status_code == 201, resp.text
    out = resp.json()
    assert out["name"] == name and out["version"] == "1" and out["aliases"] == ["staging"]


def test_sha256_mismatch_is_rejected_and_nothing_is_stored(
    client: TestClient, admin_headers: dict[str, str], checkpoint: Path, settings: Settings
) -> None:
    name = _unique()
    files = _files(checkpoint)
    weights = bytearray(files["weights"][1])
    weights[-1] ^= 0xFF
    files["weights"] = ("model.safetensors", bytes(weights))
    resp = client.post("/v1/models", files=files, data={"name": name}, headers=admin_headers)
    assert resp.status_code == 422
    problem = resp.json()
    assert problem["errors"][0]["field"] == "checkpoint"
    assert "sha256" in problem["detail"]
    # named by the uploaded files, not by the server's temporary paths
    assert problem["detail"].startswith("model.safetensors does not match manifest.json")
    assert str(settings.data_dir) not in resp.text
    assert client.get(f"/v1/models/{name}/versions", headers=admin_headers).status_code == 404
    assert not (settings.data_dir / "models" / name).exists()


def test_upload_errors(client: TestClient, admin_headers: dict[str, str], checkpoint: Path) -> None:
    name = _unique()
    missing = client.post(
        "/v1/models",
        files={"manifest": ("manifest.json", (checkpoint / "manifest.json").read_bytes())},
        headers=admin_headers,
    )
    assert missing.status_code == 422 and missing.json()["errors"][0]["field"] == "weights"
    junk = client.post(
        "/v1/models", files={"archive": ("x.zip", b"not an archive")}, headers=admin_headers
    )
    assert junk.status_code == 422 and junk.json()["errors"][0]["field"] == "archive"
    assert _upload(client, admin_headers, checkpoint, name).status_code == 201
    dup = _upload(client, admin_headers, checkpoint, name)
    assert dup.status_code == 409 and dup.json()["errors"][0]["field"] == "version"
    bad_name = _upload(client, admin_headers, checkpoint, "../escape")
    assert bad_name.status_code == 422 and bad_name.json()["errors"][0]["field"] == "name"
    bad_alias = client.put(
        f"/v1/models/{name}/aliases/Bad Alias", json={"version": "1"}, headers=admin_headers
    )
    assert bad_alias.status_code == 422 and bad_alias.json()["errors"][0]["field"] == "alias"
    unknown = client.put(
        f"/v1/models/{name}/aliases/production", json={"version": "7"}, headers=admin_headers
    )
    assert unknown.status_code == 404 and unknown.json()["errors"][0]["field"] == "model.version"
    never = client.post(f"/v1/models/{name}/aliases/nothing:rollback", headers=admin_headers)
    assert never.status_code == 404


def test_oversized_upload_is_413(
    make_client: Any, settings: Settings, admin_headers: dict[str, str], checkpoint: Path
) -> None:
    small = make_client(settings.model_copy(update={"max_upload_bytes": 4096}))
    resp = _upload(small, admin_headers, checkpoint, _unique())
    assert resp.status_code == 413


def test_a_new_default_checkpoint_takes_over_production_unless_someone_moved_it(
    make_client: Any, tmp_path: Path, checkpoint: Path, other_checkpoint: Path
) -> None:
    key = "hpinn_abcdef01_" + "k" * 32
    headers = {"Authorization": f"Bearer {key}"}
    base = Settings(
        data_dir=tmp_path,
        default_checkpoint=checkpoint,
        bootstrap_admin_key=key,
        job_executor="worker",
        _env_file=None,  # type: ignore[call-arg]
    )

    def production(client: TestClient) -> str:
        aliases = client.get("/v1/models/test-hpinn/aliases", headers=headers).json()
        return str(next(a["version"] for a in aliases if a["alias"] == "production"))

    assert production(make_client(base)) == "1"
    # an upgraded package ships new weights: production follows the new default ...
    upgraded = base.model_copy(update={"default_checkpoint": other_checkpoint})
    assert production(make_client(upgraded)) == "2"
    # ... but once an operator moved the alias, a start-up never moves it again
    c = make_client(upgraded)
    moved = c.put(
        "/v1/models/test-hpinn/aliases/production", json={"version": "1"}, headers=headers
    )
    assert moved.status_code == 200
    assert production(make_client(upgraded)) == "1"
    assert production(make_client(base)) == "1"

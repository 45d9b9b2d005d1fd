"""POST/GET /v1/datasets through the HTTP API, on SQLite and PostgreSQL.

Good Parquet and CSV uploads (sidecar as a file or as a form field) are stored with their
fingerprint; the same content again returns the stored dataset; every kind of bad file is a
4xx whose detail names the column and row; nothing is stored on failure; oversized uploads
get 413; uploads need an admin key, reads a predict key.
"""

from __future__ import annotations

import io
import json
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from app.core.db import make_engine, make_session_factory, session_scope
from app.core.settings import Settings
from app.datasets.models import Dataset
from hpinn.data import load_dataset
from tests.app.conftest import MakeClient
from tests.app.test_jobs_support import dataset_meta, dataset_table, write_test_dataset


def _seed() -> int:
    """A seed no other upload in the session uses (the database is shared per session)."""
    return uuid.uuid4().int % 1_000_000


def _csv_pair(tmp_path: Path, **table_args: Any) -> tuple[bytes, bytes]:
    path = write_test_dataset(tmp_path / f"{uuid.uuid4().hex}.csv", **table_args)
    return path.read_bytes(), path.with_name(path.name + ".meta.json").read_bytes()


def _stored_state(settings: Settings) -> tuple[set[str], set[str], list[str]]:
    """(dataset ids in the database, dataset directories on disk, staging leftovers)."""
    engine = make_engine(settings.database_url)
    try:
        with session_scope(make_session_factory(engine)) as session:
            ids = set(session.scalars(select(Dataset.id)))
    finally:
        engine.dispose()
    root = settings.data_dir / "datasets"
    dirs = {p.name for p in root.iterdir() if p.is_dir() and p.name != ".staging"}
    staging = root / ".staging"
    leftovers = [p.name for p in staging.iterdir()] if staging.exists() else []
    return ids, dirs, leftovers


def _count(settings: Settings) -> int:
    engine = make_engine(settings.database_url)
    try:
        with session_scope(make_session_factory(engine)) as session:
            return int(session.scalar(select(func.count()).select_from(Dataset)) or 0)
    finally:
        engine.dispose()


def test_parquet_upload_is_validated_stored_and_listed(
    client: TestClient,
    settings: Settings,
    admin_headers: dict[str, str],
    predict_headers: dict[str, str],
    tmp_path: Path,
) -> None:
    path = write_test_dataset(tmp_path / "good.parquet", n_cycles=4, n_samples=30, seed=_seed())
    r = client.post(
        "/v1/datasets",
        headers=admin_headers,
        files={"file": ("good.parquet", path.read_bytes())},
        data={"name": "four cycles"},
    )
    assert r.status_code == 201, r.text
    body = r.json()
    assert r.headers["location"] == f"/v1/datasets/{body['id']}"
    assert body["name"] == "four cycles" and body["format"] == "parquet"
    assert (body["n_cycles"], body["n_samples"]) == (4, 120)
    assert body["dt"] == pytest.approx(0.1)
    assert body["shovel"] == "wk55" and body["material"] == "ore"
    assert {"t", "psi", "r", "depth", "hoist_force", "crowd_force"} <= set(body["columns"])
    assert "psi_dot" not in body["columns"]  # computed by the loader, not given
    assert body["fingerprint"] == load_dataset(path).fingerprint
    stored = settings.data_dir / "datasets" / body["id"] / "data.parquet"
    assert load_dataset(stored).fingerprint == body["fingerprint"]

    got = client.get(f"/v1/datasets/{body['id']}", headers=predict_headers)
    assert got.status_code == 200 and got.json() == body
    listing = client.get("/v1/datasets", headers=predict_headers, params={"limit": 500}).json()
    assert body["id"] in [d["id"] for d in listing["items"]]
    assert listing["total"] >= 1
    missing = client.get(f"/v1/datasets/{uuid.uuid4()}", headers=predict_headers)
    assert missing.status_code == 404
    assert missing.headers["content-type"].startswith("application/problem+json")


def test_csv_upload_with_sidecar_file_or_metadata_field(
    client: TestClient, admin_headers: dict[str, str], tmp_path: Path
) -> None:
    data, meta = _csv_pair(tmp_path, seed=_seed())
    r = client.post(
        "/v1/datasets",
        headers=admin_headers,
        files={"file": ("cycles.csv", data), "meta": ("cycles.csv.meta.json", meta)},
    )
    assert r.status_code == 201, r.text
    assert r.json()["format"] == "csv" and r.json()["name"] == "cycles.csv"

    data2, meta2 = _csv_pair(tmp_path, seed=_seed())
    r2 = client.post(
        "/v1/datasets",
        headers=admin_headers,
        files={"file": ("other.csv", data2)},
        data={"metadata": meta2.decode()},
    )
    assert r2.status_code == 201, r2.text
    assert r2.json()["fingerprint"] != r.json()["fingerprint"]


def test_same_content_returns_the_stored_dataset_in_either_format(
    client: TestClient, settings: Settings, admin_headers: dict[str, str], tmp_path: Path
) -> None:
    seed = _seed()
    parquet = write_test_dataset(tmp_path / "a.parquet", seed=seed)
    first = client.post(
        "/v1/datasets", headers=admin_headers, files={"file": ("a.parquet", parquet.read_bytes())}
    )
    assert first.status_code == 201
    before = _count(settings)
    again = client.post(
        "/v1/datasets", headers=admin_headers, files={"file": ("b.parquet", parquet.read_bytes())}
    )
    assert again.status_code == 200 and again.json()["id"] == first.json()["id"]
    data, meta = _csv_pair(tmp_path, seed=seed)  # the same table as CSV
    as_csv = client.post(
        "/v1/datasets",
        headers=admin_headers,
        files={"file": ("a.csv", data), "meta": ("a.csv.meta.json", meta)},
    )
    assert as_csv.status_code == 200 and as_csv.json()["id"] == first.json()["id"]
    assert _count(settings) == before
    ids, dirs, leftovers = _stored_state(settings)
    assert ids == dirs and leftovers == []


def _bad_csv(tmp_path: Path, edit: Any) -> tuple[bytes, bytes]:
    """A good CSV whose text is changed by ``edit(lines) -> lines``."""
    data, meta = _csv_pair(tmp_path, seed=_seed(), n_cycles=3, n_samples=10)
    lines = data.decode().splitlines()
    return ("\n".join(edit(lines)) + "\n").encode(), meta


def _set_cell(lines: list[str], row: int, column: str, value: str) -> list[str]:
    header = [h.strip('"') for h in lines[0].split(",")]
    cells = lines[row + 1].split(",")
    cells[header.index(column)] = value
    return [*lines[: row + 1], ",".join(cells), *lines[row + 2 :]]


def _drop_column(lines: list[str], column: str) -> list[str]:
    header = [h.strip('"') for h in lines[0].split(",")]
    i = header.index(column)
    return [",".join(c for j, c in enumerate(line.split(",")) if j != i) for line in lines]


BAD_CSV = {
    "nan": (lambda ls: _set_cell(ls, 4, "psi", "nan"), ["'psi'", "row 4"]),
    "inf": (lambda ls: _set_cell(ls, 7, "hoist_force", "inf"), ["'hoist_force'", "row 7"]),
    "time_backwards": (lambda ls: _set_cell(ls, 5, "t", "0.05"), ["'t'", "row"]),
    "negative_depth": (lambda ls: _set_cell(ls, 2, "depth", "-0.5"), ["'depth'", "row 2"]),
    "missing_column": (lambda ls: _drop_column(ls, "depth"), ["'depth'"]),
    "not_a_number": (lambda ls: _set_cell(ls, 3, "r", "abc"), ["'r'", "row 3"]),
}


@pytest.mark.parametrize("kind", sorted(BAD_CSV))
def test_bad_csv_is_rejected_naming_column_and_row_and_nothing_is_stored(
    kind: str,
    client: TestClient,
    settings: Settings,
    admin_headers: dict[str, str],
    tmp_path: Path,
) -> None:
    edit, expected = BAD_CSV[kind]
    data, meta = _bad_csv(tmp_path, edit)
    before = _count(settings)
    r = client.post(
        "/v1/datasets",
        headers=admin_headers,
        files={"file": ("bad.csv", data), "meta": ("bad.csv.meta.json", meta)},
    )
    assert r.status_code == 422, r.text
    problem = r.json()
    assert r.headers["content-type"].startswith("application/problem+json")
    assert problem["errors"][0]["field"] == "file"
    for fragment in expected:
        assert fragment in problem["detail"], problem["detail"]
    assert "bad.csv" in problem["detail"]  # the client's name, not the server's staging path
    assert str(settings.data_dir) not in problem["detail"]
    assert _count(settings) == before
    ids, dirs, leftovers = _stored_state(settings)
    assert ids == dirs and leftovers == []


def _parquet_bytes(table: pa.Table) -> bytes:
    sink = io.BytesIO()
    pq.write_table(table, sink)
    return sink.getvalue()


def test_bad_parquet_files_are_rejected(
    client: TestClient, settings: Settings, admin_headers: dict[str, str]
) -> None:
    columns = dataset_table(n_cycles=2, n_samples=8, seed=_seed())
    plain = pa.table(columns)  # no 'hpinn' metadata
    r = client.post(
        "/v1/datasets", headers=admin_headers, files={"file": ("x.parquet", _parquet_bytes(plain))}
    )
    assert r.status_code == 422 and "'hpinn'" in r.json()["detail"]

    broken = dict(columns)
    psi = np.array(broken["psi"])
    psi[3] = np.nan
    broken["psi"] = psi
    table = pa.table(broken).replace_schema_metadata({"hpinn": dataset_meta().to_json()})
    r = client.post(
        "/v1/datasets", headers=admin_headers, files={"file": ("y.parquet", _parquet_bytes(table))}
    )
    assert r.status_code == 422 and "'psi'" in r.json()["detail"] and "row 3" in r.json()["detail"]

    r = client.post(
        "/v1/datasets", headers=admin_headers, files={"file": ("z.parquet", b"not parquet at all")}
    )
    assert r.status_code == 422 and "z.parquet" in r.json()["detail"]
    ids, dirs, leftovers = _stored_state(settings)
    assert ids == dirs and leftovers == []


def test_malformed_forms_are_rejected_naming_the_part(
    client: TestClient, admin_headers: dict[str, str], tmp_path: Path
) -> None:
    data, meta = _csv_pair(tmp_path, seed=_seed())

    def post(files: dict[str, Any], form: dict[str, str] | None = None) -> tuple[int, str]:
        r = client.post("/v1/datasets", headers=admin_headers, files=files, data=form or {})
        body = r.json()
        return r.status_code, body["errors"][0]["field"] if body.get("errors") else ""

    assert post({"file": ("x.csv", data)}) == (422, "meta")  # CSV without metadata
    assert post(
        {"file": ("x.csv", data), "meta": ("m.json", meta)}, {"metadata": meta.decode()}
    ) == (422, "metadata")
    assert post({"file": ("x.txt", data)}) == (422, "file")
    assert post({"meta": ("m.json", meta)}) == (422, "file")
    assert post({"file": ("x.csv", data), "extra": ("e", b"1")}) == (422, "extra")
    parquet = write_test_dataset(tmp_path / "p.parquet", seed=_seed()).read_bytes()
    assert post({"file": ("p.parquet", parquet), "meta": ("m.json", meta)}) == (422, "meta")
    bad_meta = json.loads(meta)
    bad_meta["noise"] = "loud"  # a known key with a wrong value (unknown keys are kept)
    status, field = post({"file": ("x.csv", data)}, {"metadata": json.dumps(bad_meta)})
    assert (status, field) == (422, "file")
    r = client.post("/v1/datasets", headers=admin_headers, content=data)
    assert r.status_code == 415


def test_oversized_uploads_get_413_and_store_nothing(
    settings: Settings,
    make_client: MakeClient,
    admin_headers: dict[str, str],
    tmp_path: Path,
) -> None:
    small = settings.model_copy(update={"max_upload_bytes": 4096})
    client = make_client(small)
    path = write_test_dataset(tmp_path / "big.parquet", n_cycles=20, n_samples=100, seed=_seed())
    assert path.stat().st_size > 4096
    before = _count(settings)
    r = client.post(
        "/v1/datasets", headers=admin_headers, files={"file": ("big.parquet", path.read_bytes())}
    )
    assert r.status_code == 413, r.text
    assert r.headers["content-type"].startswith("application/problem+json")

    def chunks() -> Any:  # no Content-Length: the limit must hold while streaming
        boundary = b"--xyz\r\n"
        yield boundary + b'Content-Disposition: form-data; name="file"; filename="big.parquet"\r\n'
        yield b"Content-Type: application/octet-stream\r\n\r\n"
        blob = path.read_bytes()
        for i in range(0, len(blob), 1024):
            yield blob[i : i + 1024]
        yield b"\r\n--xyz--\r\n"

    r = client.post(
        "/v1/datasets",
        headers=admin_headers | {"content-type": "multipart/form-data; boundary=xyz"},
        content=chunks(),
    )
    assert r.status_code == 413, r.text
    assert _count(settings) == before
    ids, dirs, leftovers = _stored_state(settings)
    assert ids == dirs and leftovers == []


def test_upload_needs_admin_and_reads_need_a_key(
    client: TestClient,
    admin_headers: dict[str, str],
    predict_headers: dict[str, str],
    tmp_path: Path,
) -> None:
    path = write_test_dataset(tmp_path / "auth.parquet", seed=_seed())
    files = {"file": ("auth.parquet", path.read_bytes())}
    assert client.post("/v1/datasets", files=files).status_code == 401
    assert client.post("/v1/datasets", files=files, headers=predict_headers).status_code == 403
    assert (
        client.post(
            "/v1/datasets", files=files, headers={"Authorization": "Bearer nope"}
        ).status_code
        == 401
    )
    assert client.get("/v1/datasets").status_code == 401
    assert client.get("/v1/datasets", headers=predict_headers).status_code == 200
    assert client.post("/v1/datasets", files=files, headers=admin_headers).status_code == 201

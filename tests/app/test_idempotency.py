"""Idempotency-Key on the prediction routes: a retried request is answered with the run its
first try stored; nothing is predicted or stored twice (app.predictions.idempotency)."""

from __future__ import annotations

import uuid
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from app.core.db import make_engine, make_session_factory
from app.core.settings import Settings
from app.predictions import idempotency
from app.predictions.models import PredictionRun
from tests.app.conftest import _key
from tests.app.test_predictions import window


def _runs_with(settings: Settings, key: str) -> int:
    engine = make_engine(settings.database_url)
    try:
        with make_session_factory(engine)() as session:
            stmt = select(func.count()).where(PredictionRun.idempotency_key.like(f"%:{key}"))
            return int(session.scalar(stmt) or 0)
    finally:
        engine.dispose()


def _post(client: TestClient, path: str, body: Any, headers: dict[str, str], key: str) -> Any:
    return client.post(path, json=body, headers={**headers, "Idempotency-Key": key})


@pytest.mark.parametrize("path", ["/v1/predictions", "/v1/predictions:batch"])
def test_a_retry_with_the_same_key_is_answered_with_the_first_run(
    client: TestClient, settings: Settings, predict_headers: dict[str, str], path: str
) -> None:
    body: Any = window(30) if path.endswith("predictions") else {"windows": [window(30)] * 2}
    key = f"retry-{uuid.uuid4()}"
    first = _post(client, path, body, predict_headers, key)
    again = _post(client, path, body, predict_headers, key)
    assert first.status_code == again.status_code == 200, again.text
    assert "idempotent-replayed" not in first.headers
    assert again.headers["idempotent-replayed"] == "true"
    a, b = first.json(), again.json()
    assert b["id"] == a["id"] and b["created_at"] == a["created_at"]
    assert b["latency_ms"] == a["latency_ms"] and b["model"] == a["model"]
    if "windows" in a:
        assert len(b["windows"]) == 2
        assert b["windows"][1]["hoist_force"] == pytest.approx(a["windows"][1]["hoist_force"])
    else:
        assert b["hoist_force"] == pytest.approx(a["hoist_force"], rel=1e-6)
    assert _runs_with(settings, key) == 1
    # without a key, the same body is a new run each time
    plain = [client.post(path, json=body, headers=predict_headers).json()["id"] for _ in range(2)]
    assert plain[0] != plain[1]


def test_a_key_reused_for_another_body_is_refused_and_stores_nothing(
    client: TestClient, settings: Settings, predict_headers: dict[str, str]
) -> None:
    key = f"reuse-{uuid.uuid4()}"
    assert _post(client, "/v1/predictions", window(30), predict_headers, key).status_code == 200
    other = _post(client, "/v1/predictions", window(31), predict_headers, key)
    assert other.status_code == 409, other.text
    assert "Idempotency-Key" in other.json()["detail"]
    assert _runs_with(settings, key) == 1


def test_keys_are_scoped_by_api_key(
    client: TestClient, settings: Settings, predict_headers: dict[str, str]
) -> None:
    key = f"shared-{uuid.uuid4()}"
    other_headers = {"Authorization": f"Bearer {_key(settings, 'predict')}"}
    a = _post(client, "/v1/predictions", window(30), predict_headers, key).json()
    b = _post(client, "/v1/predictions", window(30), other_headers, key).json()
    assert a["id"] != b["id"]
    assert _runs_with(settings, key) == 2


def test_a_bad_key_is_a_422_naming_the_header(
    client: TestClient, predict_headers: dict[str, str]
) -> None:
    got = _post(client, "/v1/predictions", window(30), predict_headers, "x" * 201)
    assert got.status_code == 422 and "idempotency-key" in got.text.lower()


def test_the_loser_of_a_race_on_one_key_answers_with_the_winners_run(
    client: TestClient,
    settings: Settings,
    predict_headers: dict[str, str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Two tries in flight at once (e.g. on two replicas): both find no run under the key, the
    second's INSERT hits the unique index, rolls back and replays the first's run."""
    key = f"race-{uuid.uuid4()}"
    first = _post(client, "/v1/predictions", window(30), predict_headers, key).json()
    looked: list[str] = []
    real = idempotency._stored

    def blind_once(session: Any, scoped: str) -> PredictionRun | None:
        looked.append(scoped)
        return None if len(looked) == 1 else real(session, scoped)

    monkeypatch.setattr(idempotency, "_stored", blind_once)
    again = _post(client, "/v1/predictions", window(30), predict_headers, key)
    assert again.status_code == 200, again.text
    assert again.json()["id"] == first["id"] and again.headers["idempotent-replayed"] == "true"
    assert len(looked) == 2  # found nothing, predicted, lost the race, found the winner
    assert _runs_with(settings, key) == 1


def test_an_arrow_batch_retried_with_its_key_is_answered_with_the_first_run(
    client: TestClient, settings: Settings, predict_headers: dict[str, str]
) -> None:
    from app.predictions.arrow import ARROW_MEDIA_TYPE
    from tests.app.test_arrow_batch import to_arrow

    body = to_arrow([window(30), window(20, seed=1)])
    key = f"arrow-{uuid.uuid4()}"
    headers = {**predict_headers, "Content-Type": ARROW_MEDIA_TYPE, "Idempotency-Key": key}
    first = client.post("/v1/predictions:batch", content=body, headers=headers)
    again = client.post("/v1/predictions:batch", content=body, headers=headers)
    assert first.status_code == again.status_code == 200, again.text
    assert again.json()["id"] == first.json()["id"]
    assert again.headers["idempotent-replayed"] == "true"
    other = to_arrow([window(30)])
    assert client.post("/v1/predictions:batch", content=other, headers=headers).status_code == 409
    assert _runs_with(settings, key) == 1

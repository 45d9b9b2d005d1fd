"""The request path of the prediction routes (issue 9, fifth round): a request whose key and
model selection are cached is served presuming them, verified by its run's group commit
(``app.core.serving``, "Verified at the commit") — revocations and alias moves still take
effect at the very next request, and each request gets its own answer and stored run."""

from __future__ import annotations

import uuid
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from app.core.db import make_engine, make_session_factory, utcnow
from app.core.serving import AliasMoved, KeyRevoked, Presumed, ServingCache
from app.core.settings import Settings
from app.predictions.models import PredictionRun
from app.predictions.writer import RunWriter
from app.registry.models import ModelVersion
from tests.app.conftest import RunStore
from tests.app.test_serving_path import WINDOW


@pytest.fixture
def checks(monkeypatch: pytest.MonkeyPatch) -> dict[str, int]:
    """Counts of the checks made before a prediction and of the verifications at commits."""
    calls = {"before": 0, "verified": 0}
    check_soon, verify = ServingCache.check_soon, ServingCache.verify

    def spy_check(self: ServingCache, key_id: int | None) -> Any:
        calls["before"] += 1
        return check_soon(self, key_id)

    def spy_verify(self: ServingCache, connection: Any, presumed: Any) -> Any:
        calls["verified"] += len(presumed)
        return verify(self, connection, presumed)

    monkeypatch.setattr(ServingCache, "check_soon", spy_check)
    monkeypatch.setattr(ServingCache, "verify", spy_verify)
    return calls


def _runs(client: TestClient, key_id: int) -> int:
    state = client.app.state.hpinn  # type: ignore[attr-defined]
    with state.session_factory() as session:
        count = session.scalar(
            select(func.count())
            .select_from(PredictionRun)
            .where(PredictionRun.api_key_id == key_id)
        )
    return int(count or 0)


def test_a_known_key_and_cached_selection_are_verified_at_the_commit_not_before(
    client: TestClient, admin_headers: dict[str, str], checks: dict[str, int]
) -> None:
    created = client.post(
        "/v1/keys", json={"scope": "predict", "name": "presumed"}, headers=admin_headers
    ).json()
    headers = {"Authorization": f"Bearer {created['key']}"}
    assert client.post("/v1/predictions", json=WINDOW, headers=headers).status_code == 200
    before = dict(checks)
    for _ in range(3):
        one = client.post("/v1/predictions", json=WINDOW, headers=headers)
        assert one.status_code == 200
        batch = client.post(
            "/v1/predictions:batch", json={"windows": [WINDOW] * 2}, headers=headers
        )
        assert batch.status_code == 200
    assert checks["before"] == before["before"]  # no check before these predictions
    assert checks["verified"] == before["verified"] + 6  # each verified at its commit
    assert _runs(client, created["id"]) == 7  # each answered request has its own stored run


def test_a_key_revoked_after_its_use_is_refused_at_the_next_request_and_stores_nothing(
    client: TestClient, admin_headers: dict[str, str], checks: dict[str, int]
) -> None:
    created = client.post(
        "/v1/keys", json={"scope": "predict", "name": "revoked soon"}, headers=admin_headers
    ).json()
    headers = {"Authorization": f"Bearer {created['key']}"}
    for _ in range(2):
        assert client.post("/v1/predictions", json=WINDOW, headers=headers).status_code == 200
    assert client.delete(f"/v1/keys/{created['id']}", headers=admin_headers).status_code == 200
    verified = checks["verified"]
    refused = client.post("/v1/predictions", json=WINDOW, headers=headers)
    assert refused.status_code == 401
    assert refused.json()["detail"] == "the API key is unknown or revoked"
    assert checks["verified"] == verified + 1  # it was served presuming the key, then refused
    assert _runs(client, created["id"]) == 2  # nothing stored for the refused request


def test_a_revoked_key_with_an_invalid_body_gets_401_first(
    client: TestClient, admin_headers: dict[str, str]
) -> None:
    created = client.post(
        "/v1/keys", json={"scope": "predict", "name": "revoked, bad body"}, headers=admin_headers
    ).json()
    headers = {"Authorization": f"Bearer {created['key']}"}
    assert client.post("/v1/predictions", json=WINDOW, headers=headers).status_code == 200
    bad = {**WINDOW, "r": [-1.0] * 20}  # valid JSON, refused by the window checks (422)
    assert client.post("/v1/predictions", json=bad, headers=headers).status_code == 422
    assert client.delete(f"/v1/keys/{created['id']}", headers=admin_headers).status_code == 200
    refused = client.post("/v1/predictions", json=bad, headers=headers)
    assert refused.status_code == 401


def _record(version_id: int, key_id: int | None) -> PredictionRun:
    return PredictionRun(
        id=str(uuid.uuid4()), endpoint="single", model_version_id=version_id, model_name="m",
        model_version="1", model_sha256="0" * 64, model_kind="hpinn", api_key_id=key_id,
        latency_ms=1.0, model_ms=0.5, n_windows=0, n_steps=0, material=None,
        limit_exceeded=None, warnings=None, idempotency_key=None, request_sha256=None,
        created_at=utcnow(),
    )  # fmt: skip


def test_the_group_commit_leaves_out_only_the_runs_whose_presumption_fails(
    client: TestClient, settings: Settings, admin_headers: dict[str, str]
) -> None:
    engine = make_engine(settings.database_url)
    factory = make_session_factory(engine)
    created = client.post(
        "/v1/keys", json={"scope": "predict", "name": "group"}, headers=admin_headers
    ).json()
    revoked = client.post(
        "/v1/keys", json={"scope": "predict", "name": "group, revoked"}, headers=admin_headers
    ).json()
    assert client.delete(f"/v1/keys/{revoked['id']}", headers=admin_headers).status_code == 200
    cache = ServingCache(engine)
    with factory() as session:
        version_id = session.scalar(select(func.min(ModelVersion.id)))
        stamp = ServingCache.check(session, None).stamp
    assert version_id is not None
    old = (stamp[0] - 1, stamp[1] - 1)  # a stamp the registry has moved past
    cases = [
        (Presumed(cache, created["id"], stamp, by_alias=True), None),
        (Presumed(cache, revoked["id"], stamp, by_alias=True), KeyRevoked),
        (Presumed(cache, created["id"], old, by_alias=True), AliasMoved),
        (Presumed(cache, created["id"], old, by_alias=False), None),  # a pinned version
        (None, None),
    ]
    writer = RunWriter(engine)
    writer.open()
    runs = [_record(version_id, created["id"]) for _ in cases]
    # queued together before the writer thread starts: one group, one verification
    with writer._cond:
        futures = [
            writer.submit(run, [], presumed=p) for run, (p, _) in zip(runs, cases, strict=True)
        ]
    for future, (_, expected) in zip(futures, cases, strict=True):
        if expected is None:
            assert future.result(timeout=30) is None
        else:
            with pytest.raises(expected):
                future.result(timeout=30)
    writer.close()
    with factory() as session:
        stored = set(
            session.scalars(
                select(PredictionRun.id).where(PredictionRun.id.in_([r.id for r in runs]))
            )
        )
    assert stored == {r.id for r, (_, e) in zip(runs, cases, strict=True) if e is None}
    engine.dispose()


def test_prepare_and_finish_without_a_session_raise_a_typed_error(client: TestClient) -> None:
    from app.predictions import service
    from app.predictions.router import service_means
    from app.predictions.schemas import WindowIn

    means = service_means(client.app.state.hpinn)  # type: ignore[attr-defined]
    call = service.PredictionCall(
        windows=[WindowIn.model_validate(WINDOW)], endpoint="single", api_key_id=None
    )
    with pytest.raises(service.MissingSession, match="needs a session"):
        service.prepare_prediction(call, means, session=None)
    assert issubclass(service.MissingSession, TypeError)
    with pytest.raises(service.MissingSession, match="stores the run in a session"):
        service.finish_prediction(_plan_stub(), [], model_ms=0.0, session=None, defer_store=False)


def _plan_stub() -> Any:
    """A prepared prediction of no windows (what finish_prediction reads of it)."""
    from app.predictions.service import PreparedPrediction

    version = type(
        "V", (), {"id": 1, "model": type("M", (), {"name": "m"})(), "version": "1",
                  "sha256": "0" * 64, "kind": "hpinn", "manifest": {}},
    )()  # fmt: skip
    return PreparedPrediction(
        t0=0.0, batch=True, endpoint="batch", version=version, mat=None, material=None,
        run_warnings=[], shovel_config=None, prepared=[], inputs=[], loaded=None,
        api_key_id=None, intervals=False, idempotency=None,
    )  # fmt: skip


def test_a_window_blob_is_what_safetensors_writes_for_its_float64_arrays() -> None:
    from safetensors.numpy import save

    from app.predictions.schemas import WindowIn
    from app.predictions.storage import encode_window
    from app.predictions.validation import PreparedWindow
    from hpinn.inference import WindowPrediction
    from hpinn.uncertainty import Interval

    rng = np.random.default_rng(5)
    n = 9
    arrays = {name: rng.normal(size=n) for name in ("psi", "r", "depth", "psi_dot")}
    arrays["r_dot"] = rng.normal(size=2 * n)[::2]  # not contiguous
    window = WindowIn.model_construct(psi=[0.0] * n, r=[1.0] * n, depth=[0.0] * n, dt=0.1)
    prepared = PreparedWindow(
        arrays=arrays, measured={"hoist_force": rng.normal(size=n)}, dt=0.1, window=window
    )
    pred = WindowPrediction(
        hoist_force=rng.normal(size=n).astype(np.float32),  # widened exactly
        crowd_force=rng.normal(size=n),
        loaded_mass=rng.normal(size=n),
        intervals={"loaded_mass": Interval(lower=rng.normal(size=n), upper=rng.normal(size=n))},
    )
    expected = {k: np.ascontiguousarray(v, dtype=np.float64) for k, v in arrays.items()}
    expected["measured_hoist_force"] = prepared.measured["hoist_force"]
    expected |= {
        "out_hoist_force": pred.hoist_force.astype(np.float64),
        "out_crowd_force": pred.crowd_force,
        "out_loaded_mass": pred.loaded_mass,
        "out_loaded_mass_lower": pred.intervals["loaded_mass"].lower,  # type: ignore[index]
        "out_loaded_mass_upper": pred.intervals["loaded_mass"].upper,  # type: ignore[index]
        "out_interval_level": np.array([0.9]),
    }
    assert encode_window(prepared, pred) == save(expected)


def test_construct_sets_the_fields_in_declaration_order_whatever_the_call_order() -> None:
    from app.predictions.render import construct
    from app.predictions.schemas import DriveLimitCheck

    values = {"peak": 2.0, "first_index": 3, "limit": 1.0, "exceeded": True}
    built = construct(DriveLimitCheck, **values)
    reference = DriveLimitCheck.model_construct(**values)
    assert built == reference and list(built.__dict__) == list(DriveLimitCheck.model_fields)
    assert built.model_fields_set == reference.model_fields_set
    assert built.model_dump_json() == reference.model_dump_json()


def test_a_lone_request_writes_its_own_run_and_concurrent_ones_are_grouped(
    client: TestClient, settings: Settings, admin_headers: dict[str, str], run_store: RunStore
) -> None:
    state = client.app.state.hpinn  # type: ignore[attr-defined]
    writer = state.run_writer
    assert client.post("/v1/predictions", json=WINDOW, headers=admin_headers).status_code == 200
    inline, commits = writer.inline_commits, writer.commits
    answer = client.post("/v1/predictions", json=WINDOW, headers=admin_headers)
    assert answer.status_code == 200
    sqlite = settings.database_url.startswith("sqlite")
    assert writer.inline_commits == inline + (1 if sqlite else 0)
    assert writer.commits == commits + 1
    with state.session_factory() as session:  # committed before it was answered
        assert session.get(PredictionRun, answer.json()["id"]) is not None

    version_id, own = run_store.version_id, run_store.writer
    with own.expecting(), own.expecting():  # another request on its way: the thread writes
        future = own.store_now(_record(version_id, None), [])
        assert future.result(timeout=30) is None
    assert own.inline_commits == 0 and own.commits == 1
    with own.expecting():
        lone = own.store_now(_record(version_id, None), [])
        assert lone.done() is sqlite  # written by this thread on SQLite
        assert lone.result(timeout=30) is None
    assert own.inline_commits == (1 if sqlite else 0) and own.commits == 2


def test_the_start_up_heap_is_frozen_once_per_process(client: TestClient) -> None:
    import gc

    from app.core.heap import settle_heap

    assert gc.get_freeze_count() > 0  # the app's start-up froze what it had allocated
    frozen = gc.get_freeze_count()
    assert settle_heap() is False  # once per process: later starts leave it
    assert gc.get_freeze_count() == frozen

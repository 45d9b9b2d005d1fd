"""The dashboard's routes through TestClient: sessions, CSRF, scopes, pages and their figures."""

from __future__ import annotations

import json
import re
import urllib.parse
import warnings
from datetime import timedelta
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sqlalchemy import insert, select

from app.core.db import make_engine, make_session_factory, session_scope, utcnow
from app.core.settings import Settings
from app.dashboard.router import PLOTLY_JS
from app.dashboard.service import HEALTH_MULTIPLE
from app.dashboard.sessions import COOKIE
from app.keys.service import create_key, revoke_key
from app.predictions import rollup
from app.predictions.models import PredictionHourly, PredictionLatencyHourly, PredictionRun
from app.predictions.queries import RunFilter, summarize
from app.registry.models import ModelVersion
from tests.app.conftest import MakeClient
from tests.app.test_predictions import window

with warnings.catch_warnings():
    from starlette.exceptions import StarletteDeprecationWarning

    warnings.simplefilter("ignore", StarletteDeprecationWarning)
    from fastapi.testclient import TestClient

_CSRF = re.compile(r'name="csrf_token" value="([0-9a-f]{64})"')


def _browser(client: TestClient) -> TestClient:
    """A fresh cookie jar on the started app (the shared client keeps no dashboard cookie)."""
    return TestClient(client.app, follow_redirects=False)


def _csrf(page: str) -> str:
    match = _CSRF.search(page)
    assert match is not None, "no CSRF token in the page"
    return match.group(1)


def _sign_in(browser: TestClient, key: str) -> None:
    token = _csrf(browser.get("/").text)
    resp = browser.post("/signin", data={"api_key": key, "csrf_token": token, "next": "/"})
    assert resp.status_code == 303, resp.text


def _json_block(page: str, block: str) -> Any:
    match = re.search(rf'<script type="application/json" id="{block}">(.*?)</script>', page, re.S)
    assert match is not None, f"no {block} in the page"
    return json.loads(match.group(1))


def test_signin_page_and_cookie_attributes(client: TestClient, admin_key: str) -> None:
    browser = _browser(client)
    page = browser.get("/")
    assert page.status_code == 200 and "Sign in" in page.text
    assert 'data-testid="total-runs"' not in page.text
    token = _csrf(page.text)
    resp = browser.post("/signin", data={"api_key": admin_key, "csrf_token": token})
    assert resp.status_code == 303 and resp.headers["location"] == "/"
    cookie = resp.headers["set-cookie"].lower()
    assert f"{COOKIE}=" in cookie
    assert "httponly" in cookie and "samesite=strict" in cookie and "max-age=28800" in cookie
    assert "secure" not in cookie  # plain http here; https requests get Secure
    assert 'data-testid="total-runs"' in browser.get("/").text


def test_wrong_key_and_missing_csrf_are_refused(client: TestClient, admin_key: str) -> None:
    browser = _browser(client)
    token = _csrf(browser.get("/").text)
    wrong = browser.post("/signin", data={"api_key": "hpinn_nothing", "csrf_token": token})
    assert wrong.status_code == 401 and "unknown or revoked" in wrong.text
    no_csrf = browser.post("/signin", data={"api_key": admin_key})
    assert no_csrf.status_code == 403
    forged = browser.post("/signin", data={"api_key": admin_key, "csrf_token": "0" * 64})
    assert forged.status_code == 403


@pytest.mark.parametrize(
    "path",
    [
        "/dashboard/runs",
        "/dashboard/models",
        "/dashboard/jobs",
        "/dashboard/health",
        "/dashboard/api/jobs",
        "/dashboard/runs/some-id/download.json",
    ],
)
def test_pages_without_a_session_redirect_to_signin(client: TestClient, path: str) -> None:
    resp = _browser(client).get(path)
    assert resp.status_code == 303
    assert resp.headers["location"].startswith("/?next=")
    assert "items" not in resp.text


def test_revoking_the_key_ends_its_sessions(client: TestClient, settings: Settings) -> None:
    engine = make_engine(settings.database_url)
    try:
        factory = make_session_factory(engine)
        with session_scope(factory) as session:
            created = create_key(session=session, scope="predict", name="to revoke")
        browser = _browser(client)
        _sign_in(browser, created.plaintext)
        assert browser.get("/dashboard/runs").status_code == 200
        with session_scope(factory) as session:
            revoke_key(session=session, key_id=created.key.id)
        assert browser.get("/dashboard/runs").status_code == 303
        assert "Sign in" in browser.get("/").text
    finally:
        engine.dispose()


def test_sign_out_ends_the_session(client: TestClient, predict_key: str) -> None:
    browser = _browser(client)
    _sign_in(browser, predict_key)
    page = browser.get("/dashboard/runs").text
    assert browser.post("/signout", data={}).status_code == 403  # CSRF needed here too
    assert browser.post("/signout", data={"csrf_token": _csrf(page)}).status_code == 303
    assert browser.get("/dashboard/runs").status_code == 303


def test_overview_numbers_equal_the_summary(
    client: TestClient, predict_key: str, predict_headers: dict[str, str]
) -> None:
    body = window(30, shovel_id="ov-1")
    first = client.post("/v1/predictions", json=body, headers=predict_headers).json()
    body["hoist_force"] = (np.asarray(first["hoist_force"]) + 1000.0).tolist()
    client.post("/v1/predictions", json=body, headers=predict_headers)
    browser = _browser(client)
    _sign_in(browser, predict_key)
    page = browser.get("/", params={"range": "all"}).text
    summary = client.get("/v1/predictions/summary", headers=predict_headers).json()
    assert re.search(rf'data-testid="total-runs">{summary["runs"]}<', page)
    assert re.search(rf'data-testid="total-windows">{summary["windows"]}<', page)
    for version in summary["by_model_version"]:
        name = f"{version['model_name']}:{version['model_version']}"
        row = re.search(rf'<tr data-model="{re.escape(name)}">(.*?)</tr>', page, re.S)
        assert row is not None
        assert f'data-col="runs">{version["runs"]}<' in row.group(1)
        assert f'data-col="p50">{version["latency_ms"]["p50"]:.4g}<' in row.group(1)
    series = _json_block(page, "overview-data")
    assert sum(p["runs"] for p in series) == summary["runs"]


def test_runs_list_filters_sorts_and_links(
    client: TestClient, predict_key: str, predict_headers: dict[str, str]
) -> None:
    tag = f"runs-{np.random.default_rng().integers(1 << 30)}"
    ids = [
        client.post(
            "/v1/predictions", json=window(20, shovel_id=tag, seed=i), headers=predict_headers
        ).json()["id"]
        for i in range(3)
    ]
    browser = _browser(client)
    _sign_in(browser, predict_key)
    page = browser.get("/dashboard/runs", params={"shovel_id": tag, "per_page": 2}).text
    assert "3 runs · page 1 of 2" in page
    assert ids[2][:8] in page and ids[1][:8] in page and ids[0][:8] not in page
    page2 = browser.get("/dashboard/runs", params={"shovel_id": tag, "per_page": 2, "page": 2})
    assert ids[0][:8] in page2.text
    ascending = browser.get(
        "/dashboard/runs", params={"shovel_id": tag, "order": "asc", "per_page": 1}
    ).text
    assert ids[0][:8] in ascending
    over = browser.get("/dashboard/runs", params={"shovel_id": tag, "over_limit": "true"}).text
    flagged = [
        i
        for i in ids
        if client.get(f"/v1/predictions/{i}", headers=predict_headers).json()["limit_exceeded"]
    ]
    assert f"{len(flagged)} runs ·" in over
    assert all(i[:8] in over for i in flagged)
    bad = browser.get("/dashboard/runs", params={"sort": "nope"})
    assert bad.status_code == 422


def test_run_page_plots_every_sample_and_the_tip_path(
    client: TestClient, predict_key: str, predict_headers: dict[str, str]
) -> None:
    n = 50
    body = window(n)
    out = client.post("/v1/predictions", json=body, headers=predict_headers).json()
    browser = _browser(client)
    _sign_in(browser, predict_key)
    page = browser.get(f"/dashboard/runs/{out['id']}").text
    data = _json_block(page, "run-data")
    assert data["steps"] == n and len(data["t"]) == n
    assert len(data["series"]["hoist_force"]) == n
    assert data["series"]["hoist_force"][5] == pytest.approx(out["hoist_force"][5], rel=1e-5)
    # tip path p = (r + L_d) u(psi), L_d from the serving model's shovel (WK-55: 3.22 m)
    psi, r = body["psi"][7], body["r"][7]
    assert data["tip"]["x"][7] == pytest.approx((r + 3.22) * np.sin(psi), rel=1e-5)
    assert data["tip"]["y"][7] == pytest.approx(-(r + 3.22) * np.cos(psi), rel=1e-5)
    inside = sum(1 for d in body["depth"] if d > 0)
    assert len(data["pile"]["x"]) == inside
    assert data["limits"]["hoist_force"] == pytest.approx(1.987e6)
    as_json = browser.get(f"/dashboard/runs/{out['id']}/download.json")
    assert as_json.json()["windows"][0]["arrays"]["out_hoist_force"][0] == pytest.approx(
        out["hoist_force"][0]
    )
    as_csv = browser.get(f"/dashboard/runs/{out['id']}/download.csv").text.splitlines()
    assert len(as_csv) == n + 1 and "out_hoist_force" in as_csv[0]
    assert browser.get("/dashboard/runs/no-such-run").status_code == 404


def test_run_page_shows_the_runs_configuration_warnings(
    client: TestClient, predict_key: str, predict_headers: dict[str, str]
) -> None:
    body = window(30, shovel={"name": "site-7", "sheave_x": 0.0})
    out = client.post("/v1/predictions", json=body, headers=predict_headers).json()
    assert len(out["warnings"]) == 1
    browser = _browser(client)
    _sign_in(browser, predict_key)
    page = browser.get(f"/dashboard/runs/{out['id']}").text
    shown = re.findall(r'data-testid="run-warning">([^<]*)<', page)
    assert len(shown) == 1 and "site-7" in shown[0] and "sheave_x" in shown[0]
    as_json = browser.get(f"/dashboard/runs/{out['id']}/download.json").json()
    assert as_json["warnings"] == out["warnings"]
    plain = client.post("/v1/predictions", json=window(30), headers=predict_headers).json()
    assert "run-warning" not in browser.get(f"/dashboard/runs/{plain['id']}").text


def test_predict_key_sees_no_enabled_admin_control_and_its_forged_post_is_refused(
    client: TestClient, predict_key: str, predict_headers: dict[str, str]
) -> None:
    browser = _browser(client)
    _sign_in(browser, predict_key)
    page = browser.get("/dashboard/models").text
    buttons = re.findall(
        r'<button type="submit" data-testid="(promote|rollback-[^"]+)"([^>]*)>', page
    )
    assert buttons and all("disabled" in attrs for _, attrs in buttons)
    token = _csrf(page)
    before = client.get("/v1/models", headers=predict_headers).json()
    forged = browser.post(
        "/dashboard/models/promote",
        data={"csrf_token": token, "name": "test-hpinn", "alias": "production", "version": "x"},
    )
    assert forged.status_code == 403
    confirm = browser.get(
        "/dashboard/models/confirm",
        params={"action": "rollback", "name": "test-hpinn", "alias": "production"},
    )
    assert confirm.status_code == 403
    assert client.get("/v1/models", headers=predict_headers).json() == before


def test_admin_promotes_and_rolls_back_with_confirmation_and_audit(
    make_client: MakeClient,
    settings: Settings,
    other_checkpoint: Any,
    tmp_path_factory: pytest.TempPathFactory,
) -> None:
    own = settings.model_copy(update={"data_dir": tmp_path_factory.mktemp("dash-models")})
    app_client = make_client(own)
    engine = make_engine(own.database_url)
    try:
        with session_scope(make_session_factory(engine)) as session:
            key = create_key(session=session, scope="admin", name="dash admin").plaintext
    finally:
        engine.dispose()
    headers = {"Authorization": f"Bearer {key}"}
    with (
        (other_checkpoint / "manifest.json").open("rb") as m,
        (other_checkpoint / "model.safetensors").open("rb") as w,
    ):
        up = app_client.post(
            "/v1/models",
            files={"manifest": m, "weights": w},
            data={"version": f"dash-{np.random.default_rng().integers(1 << 30)}"},
            headers=headers,
        )
    assert up.status_code == 201, up.text
    target = up.json()["version"]
    before = app_client.get("/v1/models", headers=headers).json()
    start = next(m for m in before if m["name"] == "test-hpinn")["aliases"]["production"]

    browser = _browser(app_client)
    _sign_in(browser, key)
    confirm = browser.get(
        "/dashboard/models/confirm",
        params={
            "action": "promote",
            "name": "test-hpinn",
            "alias": "production",
            "version": target,
        },
    )
    assert confirm.status_code == 200 and f"from version <strong>{start}</strong>" in confirm.text
    no_csrf = browser.post(
        "/dashboard/models/promote",
        data={"name": "test-hpinn", "alias": "production", "version": target},
    )
    assert no_csrf.status_code == 403
    done = browser.post(
        "/dashboard/models/promote",
        data={
            "csrf_token": _csrf(confirm.text),
            "name": "test-hpinn",
            "alias": "production",
            "version": target,
        },
    )
    assert done.status_code == 303 and "flash=" in done.headers["location"]

    def alias_now() -> str:
        models = app_client.get("/v1/models", headers=headers).json()
        return str(next(m for m in models if m["name"] == "test-hpinn")["aliases"]["production"])

    assert alias_now() == target
    page = browser.get("/dashboard/models").text
    audit = re.search(r'data-testid="audit-log">(.*?)</table>', page, re.S)
    assert audit is not None
    first_row = audit.group(1).split("<tbody>")[1].split("</tr>")[0]
    assert "dash admin" in first_row and f"<td>{start}</td><td>{target}</td>" in first_row
    back = browser.post(
        "/dashboard/models/rollback",
        data={"csrf_token": _csrf(page), "name": "test-hpinn", "alias": "production"},
    )
    assert back.status_code == 303
    assert alias_now() == start
    flash = urllib.parse.parse_qs(urllib.parse.urlsplit(back.headers["location"]).query)
    assert flash == {"flash": [f"test-hpinn:production rolled back to version {start}"]}
    page = browser.get("/dashboard/models").text
    missing = browser.post(
        "/dashboard/models/promote",
        data={
            "csrf_token": _csrf(page),
            "name": "test-hpinn",
            "alias": "production",
            "version": "no-such-version",
        },
    )
    assert missing.status_code == 303
    error = urllib.parse.parse_qs(urllib.parse.urlsplit(missing.headers["location"]).query)
    assert set(error) == {"error"} and "no-such-version" in error["error"][0]
    assert alias_now() == start


def test_summary_latency_percentiles_match_numpy(settings: Settings, client: TestClient) -> None:
    """The summary's percentiles (read from the latency histogram in SQL) lie within the
    documented relative error of numpy's linear interpolation, per version and overall; the
    mean is exact."""
    rng = np.random.default_rng(7)
    engine = make_engine(settings.database_url)
    try:
        factory = make_session_factory(engine)
        with session_scope(factory) as session:
            version = session.scalars(select(ModelVersion)).first()
            assert version is not None
            latencies = {"pct-a": rng.gamma(2.0, 10.0, 37), "pct-b": rng.gamma(3.0, 5.0, 101)}
            early = utcnow() - timedelta(days=3650)
            rows = [
                dict(
                    id=f"{label}-{i}-{rng.integers(1 << 40)}",
                    created_at=early + timedelta(seconds=i),
                    endpoint="single",
                    model_version_id=version.id,
                    model_name="pct-model",
                    model_version=label,
                    model_sha256=version.sha256,
                    model_kind=version.kind,
                    latency_ms=float(v),
                    model_ms=1.0,
                    n_windows=2,
                    n_steps=10,
                )
                for label, values in latencies.items()
                for i, v in enumerate(values)
            ]
            session.execute(insert(PredictionRun), rows)
            rollup.record(session, rows, [])  # a bulk loader adds its rows to the rollup
        with factory() as session:
            got = summarize(session=session, filters=RunFilter(model_name="pct-model"))
        with session_scope(factory) as session:
            session.query(PredictionRun).filter(PredictionRun.model_name == "pct-model").delete()
            for table in (PredictionHourly, PredictionLatencyHourly):
                session.query(table).filter(table.model_name == "pct-model").delete()
    finally:
        engine.dispose()
    assert got.runs == 138 and got.windows == 276
    everything = np.concatenate(list(latencies.values()))
    for stats, values in [
        (got.latency_ms, everything),
        *[(v.latency_ms, latencies[v.model_version]) for v in got.by_model_version],
    ]:
        expected = np.percentile(values, [50, 90, 99])
        got_p = np.array([stats.p50, stats.p90, stats.p99])
        assert np.all(np.abs(got_p - expected) <= rollup.RELATIVE_ERROR * expected)
        assert stats.mean == pytest.approx(values.mean(), rel=1e-12)


def test_health_flags_a_version_above_the_multiple(
    make_client: MakeClient, settings: Settings, tmp_path_factory: pytest.TempPathFactory
) -> None:
    client = make_client(settings)
    engine = make_engine(settings.database_url)
    try:
        with session_scope(make_session_factory(engine)) as session:
            key = create_key(session=session, scope="predict", name="health").plaintext
    finally:
        engine.dispose()
    headers = {"Authorization": f"Bearer {key}"}
    body = window(30, shovel_id="health")
    out = client.post("/v1/predictions", json=body, headers=headers).json()
    # the test checkpoint's manifest has no validation residuals: no reference, never flagged
    # an offset within the input bounds (measured forces up to 10x the drive limits)
    body["hoist_force"] = (np.asarray(out["hoist_force"]) + 5e5).tolist()
    assert client.post("/v1/predictions", json=body, headers=headers).status_code == 200
    browser = _browser(client)
    _sign_in(browser, key)
    page = browser.get("/dashboard/health").text
    data = _json_block(page, "health-data")
    assert data["multiple"] == HEALTH_MULTIPLE
    row = next(r for r in data["rows"] if r["model"].startswith("test-hpinn:"))
    # (the recent level mixes in the runs other tests stored for the same version)
    assert row["hoist_recent"] is not None and row["hoist_recent"] > 0
    assert row["hoist_reference"] is None and row["flags"] == []


def test_health_rule(settings: Settings, client: TestClient) -> None:
    from app.dashboard.service import model_health

    engine = make_engine(settings.database_url)
    try:
        factory = make_session_factory(engine)
        with factory() as session:
            rows = model_health(session=session, since=None, multiple=1e-9)
            version = session.scalars(select(ModelVersion)).first()
            assert version is not None
            # give every version a validation reference through its manifest, in memory only
            for v in session.scalars(select(ModelVersion)).all():
                v.manifest = {**v.manifest, "metrics": {"validation": {"hoist_rmse": 1.0}}}
            session.flush()
            flagged = model_health(session=session, since=None, multiple=1e-9)
            session.rollback()
    finally:
        engine.dispose()
    assert all(r.flags == [] for r in rows)
    measured = [r for r in flagged if r.hoist_recent is not None]
    assert measured and all(r.flags and "hoist residual" in r.flags[0] for r in measured)


def _raw_daily_residuals(session: Any, since: Any) -> dict[tuple[str, str], Any]:
    """The model-health figures straight from the window rows (the page's former query)."""
    from sqlalchemy import func

    from app.predictions.aggregates import parse_bucket, time_bucket
    from app.predictions.models import PredictionWindow

    day = time_bucket(PredictionRun.created_at, "day", session.get_bind().dialect.name)
    stmt = (
        select(
            PredictionRun.model_name,
            PredictionRun.model_version,
            day,
            func.avg(PredictionWindow.hoist_rmse),
            func.avg(PredictionWindow.crowd_rmse),
            func.count(PredictionWindow.hoist_rmse),
        )
        .join(PredictionWindow, PredictionWindow.run_id == PredictionRun.id)
        .where(PredictionWindow.hoist_rmse.is_not(None) | PredictionWindow.crowd_rmse.is_not(None))
        .group_by(PredictionRun.model_name, PredictionRun.model_version, day)
        .order_by(day)
    )
    if since is not None:
        stmt = stmt.where(PredictionRun.created_at >= since)
    out: dict[tuple[str, str], Any] = {}
    for name, version, d, hoist, crowd, n in session.execute(stmt).all():
        stamp = parse_bucket(d)
        assert stamp is not None
        out.setdefault((name, version), []).append((stamp.date().isoformat(), hoist, crowd, n))
    return out


def test_health_reads_the_rollup_and_agrees_with_the_window_rows(
    client: TestClient, predict_key: str, settings: Settings
) -> None:
    from app.dashboard.service import model_health

    headers = {"Authorization": f"Bearer {predict_key}"}
    body = window(30, shovel_id="health-rollup")
    out = client.post("/v1/predictions", json=body, headers=headers).json()
    body["hoist_force"] = (np.asarray(out["hoist_force"]) + 2e4).tolist()
    second = client.post("/v1/predictions", json=body, headers=headers)
    assert second.status_code == 200, second.text
    engine = make_engine(settings.database_url)
    try:
        with make_session_factory(engine)() as session:
            # since=None: every hour from the rollup; since 10 min ago: the partial hour raw
            for since in (None, utcnow() - timedelta(minutes=10)):
                rows = {r.model: r for r in model_health(session=session, since=since)}
                expected = _raw_daily_residuals(session, since)
                assert expected, "the runs above have measured forces"
                for (name, version), days in expected.items():
                    row = rows[f"{name}:{version}"]
                    hoist = [h for _, h, _, _ in days]
                    crowd = [c for _, _, c, _ in days]
                    assert row.days == [d for d, *_ in days]
                    for got, want in zip(
                        row.hoist_rmse + row.crowd_rmse, hoist + crowd, strict=True
                    ):
                        assert (got is None and want is None) or got == pytest.approx(
                            want, rel=1e-9
                        )
                    assert row.hoist_windows == [n for *_, n in days]
            # the full hours come from the rollup, not from the windows: doubling its sums in
            # this (rolled back) transaction doubles the figures read without ``since``
            before = {r.model: r.hoist_recent for r in model_health(session=session, since=None)}
            session.execute(
                PredictionHourly.__table__.update().values(
                    hoist_rmse_sum=PredictionHourly.hoist_rmse_sum * 2
                )
            )
            after = {r.model: r.hoist_recent for r in model_health(session=session, since=None)}
            session.rollback()
    finally:
        engine.dispose()
    assert after.keys() == before.keys()
    for model, value in before.items():
        assert value is not None and after[model] == pytest.approx(2 * value, rel=1e-9)


def test_jobs_page_and_progress_json(
    client: TestClient, admin_key: str, predict_key: str, tmp_path_factory: pytest.TempPathFactory
) -> None:
    from tests.app.test_jobs_support import write_test_dataset

    path = write_test_dataset(tmp_path_factory.mktemp("dash-ds") / "d.parquet", n_cycles=4)
    browser = _browser(client)
    _sign_in(browser, admin_key)
    page = browser.get("/dashboard/jobs").text
    with path.open("rb") as f:
        queued = browser.post(
            "/dashboard/jobs/new",
            data={"csrf_token": _csrf(page), "model_kind": "analytical", "epochs": "1"},
            files={"file": ("d.parquet", f, "application/octet-stream")},
        )
    assert queued.status_code == 303 and "queued+job" in queued.headers["location"]
    job_id = queued.headers["location"].split("queued+job+")[1]
    items = browser.get("/dashboard/api/jobs").json()["items"]
    job = next(j for j in items if j["id"] == job_id)
    assert job["status"] == "queued" and job["model_kind"] == "analytical"
    reader = _browser(client)
    _sign_in(reader, predict_key)
    reader_page = reader.get("/dashboard/jobs").text
    assert re.search(rf'data-testid="cancel-{job_id}" disabled', reader_page)
    refused = reader.post(
        f"/dashboard/jobs/{job_id}/cancel", data={"csrf_token": _csrf(reader_page)}
    )
    assert refused.status_code == 403
    page = browser.get("/dashboard/jobs").text
    assert browser.post(f"/dashboard/jobs/{job_id}/cancel", data={}).status_code == 403
    done = browser.post(f"/dashboard/jobs/{job_id}/cancel", data={"csrf_token": _csrf(page)})
    assert done.status_code == 303
    items = browser.get("/dashboard/api/jobs").json()["items"]
    assert next(j for j in items if j["id"] == job_id)["status"] == "cancelled"


def test_jobs_json_carries_a_running_jobs_whole_history(
    client: TestClient, settings: Settings, admin_key: str, admin_headers: dict[str, str]
) -> None:
    import os
    import socket

    from app.jobs.fenced import with_history
    from app.jobs.models import JobStatus
    from app.jobs.records import jsonable
    from tests.app.test_jobs_support import insert_dataset, insert_job

    progress: dict[str, Any] | None = None
    for epoch in range(1, 8):  # the records a job of 7 epochs so far wrote, as the runner does
        record = {
            "epoch": epoch,
            "epochs": 50,
            "loss": {"total": 10.0 / epoch, "data": 5.0 / epoch},
            "validation": {"score": 3.0 / epoch, "loss_total": 12.0 / epoch},
            "learning_rate": 1e-3,
            "elapsed_s": 0.5 * epoch,
        }
        progress = with_history(jsonable(record), progress)
    engine = make_engine(settings.database_url)
    try:
        factory = make_session_factory(engine)
        dataset_id = insert_dataset(factory)
        alive: dict[str, Any] = {"owner_host": socket.gethostname(), "owner_pid": os.getpid()}
        running = insert_job(
            factory,
            dataset_id,
            status=JobStatus.RUNNING,
            progress=progress,
            started_at=utcnow(),
            heartbeat_at=utcnow(),
            attempts=1,
            owner_token="dashboard-test",
            **alive,
        )
        finished = insert_job(factory, dataset_id, status=JobStatus.SUCCEEDED, progress=progress)
    finally:
        engine.dispose()
    try:
        browser = _browser(client)
        _sign_in(browser, admin_key)
        items = {j["id"]: j for j in browser.get("/dashboard/api/jobs").json()["items"]}
        job = items[running]
        assert [h["epoch"] for h in job["history"]] == list(range(1, 8))
        assert [h["loss"]["total"] for h in job["history"]] == [10.0 / e for e in range(1, 8)]
        assert job["history"][0]["validation"]["loss_total"] == 12.0
        assert job["epoch"] == 7 and job["loss"]["total"] == 10.0 / 7
        assert items[finished]["history"] == []  # the curve draws running jobs only
        public = client.get(f"/v1/training-jobs/{running}", headers=admin_headers).json()
        assert [h["epoch"] for h in public["progress"]["history"]] == list(range(1, 8))
        assert public["progress"]["history"][3]["learning_rate"] == 1e-3
    finally:  # the session's shared database: leave no row without its files behind
        from sqlalchemy import delete

        from app.datasets.models import Dataset
        from app.jobs.models import TrainingJob

        engine = make_engine(settings.database_url)
        try:
            with session_scope(make_session_factory(engine)) as session:
                session.execute(delete(TrainingJob).where(TrainingJob.id.in_([running, finished])))
                session.execute(delete(Dataset).where(Dataset.id == dataset_id))
        finally:
            engine.dispose()


def test_auth_disabled_is_open_with_a_banner(make_client: MakeClient, settings: Settings) -> None:
    client = make_client(settings.model_copy(update={"auth_enabled": False}))
    browser = _browser(client)
    page = browser.get("/")
    assert page.status_code == 200 and 'data-testid="auth-banner"' in page.text
    assert 'data-testid="total-runs"' in page.text
    for path in ("/dashboard/runs", "/dashboard/models", "/dashboard/jobs", "/dashboard/health"):
        resp = browser.get(path)
        assert resp.status_code == 200 and 'data-testid="auth-banner"' in resp.text


def test_assets_come_from_the_service(client: TestClient) -> None:
    browser = _browser(client)
    js = browser.get("/dashboard/static/plotly.min.js")
    assert js.status_code == 200 and js.content == PLOTLY_JS.read_bytes()
    import plotly

    assert PLOTLY_JS.is_relative_to(Path(plotly.__file__).parent)  # the wheel's own file
    assert browser.get("/dashboard/static/dashboard.css").status_code == 200
    assert browser.get("/dashboard/static/../router.py").status_code == 404
    assert browser.get("/dashboard/static/nope.js").status_code == 404
    page = browser.get("/").text
    for url in re.findall(r'(?:src|href)="([^"]+)"', page):
        assert url.startswith(("/", "data:", "#")), url

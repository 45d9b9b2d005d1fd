"""GET /metrics: requests by route template, latency histograms, predictions by version."""

from __future__ import annotations

from fastapi.testclient import TestClient

from app.core.settings import Settings

WINDOW = {
    "psi": [0.3, 0.35, 0.4, 0.45],
    "r": [9.5, 9.6, 9.7, 9.8],
    "depth": [0, 0.1, 0.2, 0.3],
    "dt": 0.1,
}


def _value(text: str, prefix: str) -> float:
    total = 0.0
    for line in text.splitlines():
        if line.startswith(prefix):
            total += float(line.rsplit(" ", 1)[1])
    return total


def test_metrics_by_route_template_and_model_version(
    client: TestClient, predict_headers: dict[str, str]
) -> None:
    before = client.get("/metrics").text
    out = client.post("/v1/predictions", json=WINDOW, headers=predict_headers).json()
    client.get(f"/v1/predictions/{out['id']}", headers=predict_headers)
    client.get("/v1/predictions/not-there", headers=predict_headers)
    client.get("/no/such/path")
    resp = client.get("/metrics")
    assert resp.status_code == 200 and resp.headers["content-type"].startswith("text/plain")
    text = resp.text
    template = 'hpinn_http_requests_total{method="GET",route="/v1/predictions/{prediction_id}"'
    assert (
        _value(text, template + ',status="200"}') - _value(before, template + ',status="200"}') == 1
    )
    assert (
        _value(text, template + ',status="404"}') - _value(before, template + ',status="404"}') == 1
    )
    assert 'route="<unmatched>"' in text
    assert "not-there" not in text  # ids never become labels
    version = out["model"]["version"]
    predictions = (
        f'hpinn_predictions_total{{endpoint="single",model_name="test-hpinn",'
        f'model_version="{version}"}}'
    )
    assert _value(text, predictions) - _value(before, predictions) == 1
    assert (
        'hpinn_http_request_duration_seconds_bucket{le="0.001",method="POST",route="/v1/predictions"}'
        in text
    )
    assert "# TYPE hpinn_jobs_total counter" in text


def test_each_app_has_its_own_registry(client: TestClient) -> None:
    from app.core.metrics import make_metrics, observe_job_status, render

    a, b = make_metrics(), make_metrics()
    observe_job_status(a, "succeeded")
    assert 'hpinn_jobs_total{status="succeeded"} 1.0' in render(a).decode()
    assert 'status="succeeded"' not in render(b).decode()


def test_training_jobs_gauge_counts_the_database_at_each_scrape(
    client: TestClient, settings: Settings
) -> None:
    from app.core.db import make_engine, make_session_factory
    from app.jobs.models import JobStatus
    from app.jobs.service import count_jobs_by_status
    from tests.app.test_jobs_support import insert_dataset, insert_job

    engine = make_engine(settings.database_url)
    try:
        factory = make_session_factory(engine)
        before = _value(client.get("/metrics").text, 'hpinn_training_jobs{status="failed"}')
        # written by "another process" (a worker): this app observed no transition
        insert_job(factory, insert_dataset(factory), status=JobStatus.FAILED, error="test")
        text = client.get("/metrics").text
        with factory() as session:
            counts = count_jobs_by_status(session=session)
    finally:
        engine.dispose()
    assert "# TYPE hpinn_training_jobs gauge" in text
    assert _value(text, 'hpinn_training_jobs{status="failed"}') == before + 1
    for status, n in counts.items():
        assert _value(text, f'hpinn_training_jobs{{status="{status}"}}') == n, status

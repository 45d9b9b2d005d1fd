"""The dashboard in a real browser (headless Chromium) against a real ``hpinn serve``.

Every test's contexts are checked for zero console errors and zero requests to any host but
the service (``open_context`` in conftest). Set ``HPINN_DASHBOARD_SCREENSHOTS=<dir>`` to write
the pages' screenshots (docs/img/dashboard-*.png were made so).
"""

from __future__ import annotations

import os
import re
import time
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.browser.conftest import CHROMIUM, NO_CHROMIUM, Server

pytestmark = [pytest.mark.slow, pytest.mark.skipif(CHROMIUM is None, reason=NO_CHROMIUM)]

SHOTS = os.environ.get("HPINN_DASHBOARD_SCREENSHOTS")
ADMIN_CONTROLS = (
    '[data-testid="promote"], [data-testid^="rollback-"], [data-testid^="cancel-"], '
    '[data-testid="queue-job"], [data-testid="confirm"]'
)


def _shot(page: Any, name: str) -> None:
    if SHOTS:
        Path(SHOTS).mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(Path(SHOTS) / f"dashboard-{name}.png"), full_page=True)


def _sign_in(page: Any, server: Server, key: str) -> None:
    page.goto(server.url + "/")
    page.fill("#api_key", key)
    page.click("form[action='/signin'] button[type=submit]")
    page.wait_for_selector('[data-testid="who"]')


def _no_horizontal_overflow(page: Any) -> None:
    width = page.evaluate("document.documentElement.scrollWidth")
    inner = page.evaluate("window.innerWidth")
    assert width <= inner + 1, f"page is {width} px wide in a {inner} px window"


def test_without_a_session_pages_redirect_to_signin(open_context: Any, server: Server) -> None:
    context, _ = open_context()
    page = context.new_page()
    for path in ("/dashboard/runs", "/dashboard/models", f"/dashboard/runs/{server.run_ids[0]}"):
        page.goto(server.url + path)
        assert urlpath(page.url) == "/"
        assert page.locator("#api_key").count() == 1
        assert page.locator("#run-data, table").count() == 0  # no data without a session
    _shot(page, "signin")


def urlpath(url: str) -> str:
    return httpx.URL(url).path


def test_overview_numbers_equal_the_summary(open_context: Any, server: Server) -> None:
    context, _ = open_context()
    page = context.new_page()
    _sign_in(page, server, server.predict_key)
    page.goto(server.url + "/?range=all")
    summary = server.api(server.predict_key).get("/v1/predictions/summary").json()
    assert page.inner_text('[data-testid="total-runs"]') == str(summary["runs"])
    assert page.inner_text('[data-testid="total-windows"]') == str(summary["windows"])
    for v in summary["by_model_version"]:
        row = page.locator(f'tr[data-model="{v["model_name"]}:{v["model_version"]}"]')
        assert row.locator('[data-col="runs"]').inner_text() == str(v["runs"])
        assert row.locator('[data-col="p50"]').inner_text() == f"{v['latency_ms']['p50']:.4g}"
        assert row.locator('[data-col="p99"]').inner_text() == f"{v['latency_ms']['p99']:.4g}"
        hoist = v["residuals"]["hoist_force"]["rmse_mean"]
        assert row.locator('[data-col="hoist_rmse"]').inner_text() == f"{hoist:.4g}"
    page.wait_for_function("document.querySelectorAll('#overview-plots .main-svg').length >= 5")
    _shot(page, "overview")


def test_run_page_draws_every_sample(open_context: Any, server: Server) -> None:
    context, _ = open_context()
    page = context.new_page()
    _sign_in(page, server, server.predict_key)
    page.goto(server.url + "/dashboard/runs")
    _shot(page, "runs")
    page.click(f'a[href="/dashboard/runs/{server.run_ids[0]}"]')
    page.wait_for_function("document.getElementById('plot-tip').data !== undefined")
    n = int(page.get_attribute("#run-plots", "data-steps") or 0)
    assert n == 240
    lengths = page.evaluate(
        "['plot-hoist','plot-crowd','plot-resistance','plot-mass','plot-energy']"
        ".map(id => document.getElementById(id).data.map(t => t.x.length))"
    )
    hoist = lengths[0]
    assert hoist[:3] == [n, n, n]  # predicted, measured, residual
    assert all(all(k == n for k in trace) for trace in lengths[2:])
    tip = page.evaluate(
        "document.getElementById('plot-tip').data.map(t => t.name + ':' + t.x.length)"
    )
    assert f"dipper tip path:{n}" in tip and any(t.startswith("pile surface") for t in tip)
    _shot(page, "run")
    page.goto(server.url + f"/dashboard/runs/{server.long_run}")
    page.wait_for_function("document.getElementById('plot-hoist').data !== undefined")
    assert page.evaluate("document.getElementById('plot-hoist').data[0].x.length") == 4096


def test_promote_and_roll_back_an_alias(open_context: Any, server: Server) -> None:
    context, _ = open_context()
    page = context.new_page()
    _sign_in(page, server, server.admin_key)
    api = server.api()

    def production() -> str:
        models = api.get("/v1/models").json()
        return str(next(m for m in models if m["name"] == server.model)["aliases"]["production"])

    start = production()
    page.goto(server.url + "/dashboard/models")
    page.select_option(f"#version-{server.model}", "candidate")
    page.click('[data-testid="promote"]')
    assert "candidate" in page.inner_text('[data-testid="confirm-text"]')
    _shot(page, "confirm")
    page.click('[data-testid="confirm"]')
    page.wait_for_selector(".flash.ok")
    assert production() == "candidate"
    audit = page.inner_text('[data-testid="audit-log"] tbody tr:first-child')
    assert "bootstrap admin" in audit and start in audit and "candidate" in audit
    _shot(page, "models")
    page.click('[data-testid="rollback-production"]')
    page.click('[data-testid="confirm"]')
    page.wait_for_selector(".flash.ok")
    assert production() == start


def test_cancel_a_running_job(open_context: Any, server: Server) -> None:
    api = server.api()
    dataset = api.get("/v1/datasets").json()["items"][0]["id"]
    job = api.post(
        "/v1/training-jobs",
        json={"dataset_id": dataset, "model_kind": "hpinn", "hyperparameters": {"epochs": 500}},
    ).json()["id"]
    deadline = time.monotonic() + 120
    while api.get(f"/v1/training-jobs/{job}").json()["status"] != "running":
        assert time.monotonic() < deadline, "the job never started"
        time.sleep(0.5)
    context, _ = open_context()
    page = context.new_page()
    _sign_in(page, server, server.admin_key)
    page.goto(server.url + "/dashboard/jobs")
    status = page.locator(f'#job-{job} [data-col="status"]')
    assert "running" in status.inner_text()
    # live progress: the epoch cell fills in without a reload once an epoch is done
    page.wait_for_function(
        f"document.querySelector('#job-{job} [data-col=\"epoch\"]').textContent.trim() !== '–'",
        timeout=120_000,
    )
    _shot(page, "jobs")
    page.click(f'[data-testid="cancel-{job}"]')
    page.wait_for_selector(".flash.ok")
    page.wait_for_function(
        f"document.querySelector('#job-{job} [data-col=\"status\"]').textContent.includes"
        "('cancelled')",
        timeout=120_000,
    )
    assert api.get(f"/v1/training-jobs/{job}").json()["status"] == "cancelled"


def test_predict_key_has_no_enabled_admin_control_and_forged_posts_fail(
    open_context: Any, server: Server
) -> None:
    context, _ = open_context()
    page = context.new_page()
    _sign_in(page, server, server.predict_key)
    for path in ("/dashboard/models", "/dashboard/jobs"):
        page.goto(server.url + path)
        controls = page.locator(ADMIN_CONTROLS)
        assert controls.count() > 0
        for i in range(controls.count()):
            assert controls.nth(i).is_disabled()
    token = page.get_attribute('input[name="csrf_token"]', "value")
    before = server.api().get("/v1/models").json()
    forged = page.request.post(
        server.url + "/dashboard/models/promote",
        form={
            "csrf_token": token or "",
            "name": server.model,
            "alias": "production",
            "version": "candidate",
        },
        max_redirects=0,
    )
    assert forged.status == 403
    assert server.api().get("/v1/models").json() == before


def test_a_post_without_the_csrf_token_is_refused(open_context: Any, server: Server) -> None:
    context, _ = open_context()
    page = context.new_page()
    _sign_in(page, server, server.admin_key)
    before = server.api().get("/v1/models").json()
    for path, form in (
        (
            "/dashboard/models/promote",
            {"name": server.model, "alias": "production", "version": "candidate"},
        ),
        ("/dashboard/models/rollback", {"name": server.model, "alias": "production"}),
        ("/signout", {}),
    ):
        resp = page.request.post(server.url + path, form=form, max_redirects=0)
        assert resp.status == 403, path
    assert server.api().get("/v1/models").json() == before


@pytest.mark.parametrize(("width", "height"), [(1280, 800), (768, 1024)])
def test_every_page_is_usable_at_both_widths(
    open_context: Any, server: Server, width: int, height: int
) -> None:
    context, _ = open_context(width, height)
    page = context.new_page()
    _sign_in(page, server, server.admin_key)
    pages = {
        "overview": "/?range=all",
        "runs": "/dashboard/runs",
        "run": f"/dashboard/runs/{server.run_ids[2]}",
        "models": "/dashboard/models",
        "jobs": "/dashboard/jobs",
        "health": "/dashboard/health",
    }
    for name, path in pages.items():
        page.goto(server.url + path)
        page.wait_for_load_state("networkidle")
        _no_horizontal_overflow(page)
        nav = page.locator("header.top nav a")
        assert nav.count() == 5 and all(nav.nth(i).is_visible() for i in range(5))
        if width == 1280 and name == "health":
            assert page.locator('[data-testid="flagged"]').count() >= 1
            _shot(page, "health")
        if width == 768:
            _shot(page, f"{name}-768")
    assert re.match(r".*/dashboard/health$", page.url)

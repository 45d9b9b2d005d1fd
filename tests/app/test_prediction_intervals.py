"""Latent intervals in prediction responses (``intervals: true``) and stored runs."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from pydantic import SecretStr

from app.core.settings import Settings
from hpinn.checkpoint import set_uncertainty
from hpinn.uncertainty import DEFAULT_PERTURBATIONS, LATENTS, Calibration
from tests.app.test_predictions import window

KEY = "hpinn_0123abcd_" + "i" * 32
HEADERS = {"X-API-Key": KEY}


@pytest.fixture
def calibrated(make_client: Any, make_checkpoint: Any, tmp_path: Path) -> TestClient:
    """A fresh service whose default model is calibrated (a hand-made calibration: q̂ = 2)."""
    ckpt = make_checkpoint(tmp_path / "ck", name="test-hpinn-cal")
    cal = Calibration(level=0.9, floors={k: 1.0 for k in LATENTS},
                      quantiles={k: {"0.9": 2.0} for k in LATENTS},
                      perturbations=DEFAULT_PERTURBATIONS)  # fmt: skip
    set_uncertainty(ckpt, cal.to_dict())
    settings = Settings(data_dir=tmp_path / "data", default_checkpoint=ckpt,
                        job_executor="worker", bootstrap_admin_key=SecretStr(KEY),
                        _env_file=None)  # type: ignore[call-arg]  # fmt: skip
    client: TestClient = make_client(settings)
    return client


def test_intervals_are_returned_when_asked_and_stored(calibrated: TestClient) -> None:
    plain = calibrated.post("/v1/predictions", json=window(40), headers=HEADERS)
    assert plain.status_code == 200, plain.text
    assert all(plain.json()[f"{k}_interval"] is None for k in LATENTS)  # default: not asked

    resp = calibrated.post("/v1/predictions", json={**window(40), "intervals": True},
                           headers=HEADERS)  # fmt: skip
    assert resp.status_code == 200, resp.text
    body = resp.json()
    for name in LATENTS:
        iv = body[f"{name}_interval"]
        lo, hi, est = np.array(iv["lower"]), np.array(iv["upper"]), np.array(body[name])
        assert iv["level"] == 0.9 and lo.shape == est.shape == (40,)
        assert np.all(lo <= est + 1e-9) and np.all(est <= hi + 1e-9) and np.any(hi > lo)
    np.testing.assert_allclose(body["loaded_mass"], plain.json()["loaded_mass"])

    stored = calibrated.get(f"/v1/predictions/{body['id']}", headers=HEADERS)
    assert stored.status_code == 200, stored.text
    again = stored.json()["windows"][0]
    for name in LATENTS:
        assert again[f"{name}_interval"] == body[f"{name}_interval"]
    assert not any(k.endswith(("_lower", "_upper")) for k in (again.get("inputs") or {}))

    batch = calibrated.post("/v1/predictions:batch", headers=HEADERS,
                            json={"windows": [window(30), window(20, seed=1)],
                                  "intervals": True})  # fmt: skip
    assert batch.status_code == 200, batch.text
    for w, n in zip(batch.json()["windows"], (30, 20), strict=True):
        assert len(w["normal_resistance_interval"]["upper"]) == n


def test_intervals_of_an_uncalibrated_model_are_a_422(
    client: TestClient, predict_headers: dict[str, str]
) -> None:
    resp = client.post("/v1/predictions", json={**window(30), "intervals": True},
                       headers=predict_headers)  # fmt: skip
    assert resp.status_code == 422, resp.text
    assert "intervals" in resp.text and "hpinn calibrate" in resp.text
    bad = client.post("/v1/predictions", json={**window(30), "intervals": "yes"},
                      headers=predict_headers)  # fmt: skip
    assert bad.status_code == 422


@pytest.fixture
def calibrated_residual(make_client: Any, make_checkpoint: Any, tmp_path: Path) -> TestClient:
    """A service whose default model's calibration has a residual term (hand-made)."""
    ckpt = make_checkpoint(tmp_path / "ck", name="test-hpinn-res")
    floors = {k: 1.0 for k in LATENTS}
    fallback = Calibration(level=0.9, floors=floors,
                           quantiles={k: {"0.9": 2.0} for k in LATENTS})  # fmt: skip
    cal = Calibration(level=0.9, floors=floors, quantiles={k: {"0.9": 2.0} for k in LATENTS},
                      perturbations=DEFAULT_PERTURBATIONS,
                      residual_weights={k: 1.0 for k in LATENTS}, unmeasured=fallback)  # fmt: skip
    set_uncertainty(ckpt, cal.to_dict())
    settings = Settings(data_dir=tmp_path / "data", default_checkpoint=ckpt,
                        job_executor="worker", bootstrap_admin_key=SecretStr(KEY),
                        _env_file=None)  # type: ignore[call-arg]  # fmt: skip
    client: TestClient = make_client(settings)
    return client


def test_measured_forces_in_the_request_widen_the_intervals(
    calibrated_residual: TestClient,
) -> None:
    """The request's measured hoist/crowd forces reach the intervals: forces the model
    explains exactly give the floor-and-σ intervals (ρ = 0), as a request without forces
    does here (same q̂), and forces 30 % off widen them."""
    plain = calibrated_residual.post("/v1/predictions", json=window(40), headers=HEADERS)
    assert plain.status_code == 200, plain.text
    hoist, crowd = np.array(plain.json()["hoist_force"]), np.array(plain.json()["crowd_force"])

    def widths(**measured: Any) -> dict[str, float]:
        body = {**window(40), "intervals": True, **measured}
        resp = calibrated_residual.post("/v1/predictions", json=body, headers=HEADERS)
        assert resp.status_code == 200, resp.text
        out = resp.json()
        return {k: float(np.sum(np.array(out[f"{k}_interval"]["upper"])
                                - np.array(out[f"{k}_interval"]["lower"])))
                for k in LATENTS}  # fmt: skip

    none = widths()
    exact = widths(hoist_force=hoist.tolist(), crowd_force=crowd.tolist())
    off = widths(hoist_force=(hoist * 1.3).tolist(), crowd_force=(crowd * 0.7).tolist())
    for k in LATENTS:
        assert exact[k] == pytest.approx(none[k], rel=1e-6), k
        assert off[k] > 1.05 * exact[k], k


def test_arrow_batches_carry_the_intervals_json_batches_carry(calibrated: TestClient) -> None:
    from app.predictions.arrow import ARROW_MEDIA_TYPE, INTERVAL_LATENTS
    from tests.app.test_arrow_batch import from_arrow, to_arrow

    assert set(INTERVAL_LATENTS) == set(LATENTS)
    windows = [window(30), window(20, seed=1)]
    arrow_headers = {**HEADERS, "content-type": ARROW_MEDIA_TYPE, "accept": ARROW_MEDIA_TYPE}
    as_json = calibrated.post(
        "/v1/predictions:batch", json={"windows": windows, "intervals": True}, headers=HEADERS
    )
    assert as_json.status_code == 200, as_json.text
    for options in ({"intervals": True}, None):
        resp = calibrated.post(
            "/v1/predictions:batch", content=to_arrow(windows, options), headers=arrow_headers
        )
        assert resp.status_code == 200, resp.text
        table, meta = from_arrow(resp.content)
        owner = np.asarray(table.column("window"))
        for i, expected in enumerate(as_json.json()["windows"]):
            rows = owner == i
            for name in LATENTS:
                interval = meta["windows"][i][f"{name}_interval"]
                if options is None:  # not asked: no columns, null in the metadata
                    assert f"{name}_lower" not in table.column_names and interval is None
                    continue
                assert interval == {"level": expected[f"{name}_interval"]["level"]}
                for side in ("lower", "upper"):
                    got = np.asarray(table.column(f"{name}_{side}"))[rows]
                    want = np.asarray(expected[f"{name}_interval"][side])
                    np.testing.assert_allclose(got, want, rtol=1e-12, atol=0.0)
                estimate = np.asarray(table.column(name))[rows]
                assert np.all(np.asarray(table.column(f"{name}_lower"))[rows] <= estimate + 1e-9)
    bad = calibrated.post(
        "/v1/predictions:batch",
        content=to_arrow(windows, {"intervals": "yes"}),
        headers=arrow_headers,
    )
    assert bad.status_code == 422 and "intervals" in bad.text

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
from tests.test_case_history import typed_calibration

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
                # the record less its bounds (in the columns): level and the case type
                want = {k: v for k, v in expected[f"{name}_interval"].items()
                        if k not in ("lower", "upper")}  # fmt: skip
                assert interval == want and set(want) == {"level", "case_type", "case_z"}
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


# --- single windows with their shovel's history (app.predictions.shovel_cases) -------------


@pytest.fixture
def calibrated_typed(
    make_client: Any, make_checkpoint: Any, tmp_path: Path
) -> tuple[TestClient, Path]:
    """A service whose default model's calibration has case types (hand-made)."""
    ckpt = make_checkpoint(tmp_path / "ck", name="test-hpinn-typed")
    set_uncertainty(ckpt, typed_calibration().to_dict())
    settings = Settings(data_dir=tmp_path / "data", default_checkpoint=ckpt,
                        job_executor="worker", bootstrap_admin_key=SecretStr(KEY),
                        _env_file=None)  # type: ignore[call-arg]  # fmt: skip
    client: TestClient = make_client(settings)
    return client, ckpt


def test_shovel_histories_type_single_windows_and_keep_shovels_apart(
    calibrated_typed: tuple[TestClient, Path],
) -> None:
    """One window per request, each with its shovel_id and measured forces: a shovel's
    first window gets the per-window interval (no case type), its second (one block of 2)
    its type's, the interval the library gives with a history of the same windows; a second
    shovel starts its own history (its first window untyped after the first shovel's
    block); a window without shovel_id, or without forces, is never typed."""
    import uuid

    from hpinn.case_history import CaseHistory
    from hpinn.inference import Predictor, WindowInput

    client, ckpt = calibrated_typed
    a, b = f"shovel-a-{uuid.uuid4().hex}", f"shovel-b-{uuid.uuid4().hex}"  # fresh histories
    bodies = [window(40, seed=i) for i in range(3)]
    plain = [client.post("/v1/predictions", json=w, headers=HEADERS).json() for w in bodies]

    def off(values: list[float], k: float) -> list[float]:  # within the service's bounds
        return np.clip(np.array(values) * k, -9e6, 9e6).tolist()  # type: ignore[no-any-return]

    forces = [{"hoist_force": off(p["hoist_force"], 1.05),
               "crowd_force": off(p["crowd_force"], 0.97)} for p in plain]  # fmt: skip

    def post(i: int, **extra: Any) -> dict[str, Any]:
        resp = client.post("/v1/predictions", headers=HEADERS,
                           json={**bodies[i], "intervals": True, **extra})  # fmt: skip
        assert resp.status_code == 200, resp.text
        out: dict[str, Any] = resp.json()
        return out

    ft = "tangential_resistance_interval"
    first_a = post(0, shovel_id=a, **forces[0])
    assert first_a[ft]["case_type"] is None and first_a[ft]["case_z"] is None
    first_b = post(0, shovel_id=b, **forces[0])  # another shovel: its own, empty history
    second_a = post(1, shovel_id=a, **forces[1])
    assert first_b[ft]["case_type"] is None
    assert second_a[ft]["case_type"] == "quiet" and np.isfinite(second_a[ft]["case_z"])
    second_b = post(1, shovel_id=b, **forces[1])
    assert second_b[ft]["case_type"] == "quiet"
    assert post(2, **forces[2])[ft]["case_type"] is None  # no shovel_id: no history
    assert post(2, shovel_id=a)[ft]["case_type"] is None  # no forces: per-window, not counted
    # the library with one history of the same two windows gives the same typed intervals
    pred = Predictor.from_checkpoint(ckpt)
    assert pred.calibration is not None
    history = CaseHistory.for_calibration(pred.calibration)
    for i, expected in ((0, first_a), (1, second_a)):
        w = WindowInput(psi=bodies[i]["psi"], r=bodies[i]["r"], depth=bodies[i]["depth"],
                        dt=bodies[i]["dt"])  # fmt: skip
        measured = (np.array(forces[i]["hoist_force"]), np.array(forces[i]["crowd_force"]))
        [got] = pred.predict([w], intervals=True, measured=[measured], histories=[history])
        assert got.intervals is not None
        for name in LATENTS:
            want = expected[f"{name}_interval"]["upper"]
            np.testing.assert_allclose(got.intervals[name].upper, want, rtol=1e-6)
    # the typed interval is the quiet type's (q̂ 0.5), narrower than the per-window one (3)
    width = np.mean(np.subtract(second_a[ft]["upper"], second_a[ft]["lower"]))
    untyped = post(1, **forces[1])
    assert width < 0.5 * np.mean(np.subtract(untyped[ft]["upper"], untyped[ft]["lower"]))


def test_shovel_histories_are_bounded_and_least_recently_used_go_first() -> None:
    """At most ``max_histories`` histories: the least recently used is dropped (and starts
    empty when its shovel comes back); a calibration without case types keeps none."""
    from app.predictions.shovel_cases import ShovelCases

    cal = typed_calibration()
    cases = ShovelCases(max_histories=2)
    h1, h2 = cases.get("v1", "s1", cal), cases.get("v1", "s2", cal)
    assert cases.get("v1", "s1", cal) is h1  # s1 used again: s2 is now the oldest
    h3 = cases.get("v2", "s1", cal)  # another version: its own history; s2 dropped
    assert len(cases) == 2 and h3 is not h1
    assert cases.get("v1", "s1", cal) is h1 and cases.get("v2", "s1", cal) is h3
    assert cases.get("v1", "s2", cal) is not h2 and len(cases) == 2  # back, empty
    untyped = Calibration(level=0.9, floors=cal.floors, quantiles=cal.quantiles)
    assert cases.histories("v1", untyped, ["s1"], [object()]) is None
    got = cases.histories("v1", cal, ["s2", None, "s2"], [object(), object(), None])
    assert got is not None and got[0] is cases.get("v1", "s2", cal) and got[1:] == [None, None]

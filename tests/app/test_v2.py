"""Open Inference Protocol v2 (``/v2``), called with tritonclient against a real ``hpinn serve``
on a free loopback port; its outputs equal ``/v1`` on the same windows."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import tritonclient.http as triton
from tritonclient.utils import InferenceServerException

from tests.app.test_predictions import window

ROOT = Path(__file__).resolve().parents[2]
KEY = "hpinn_v2testky_" + "k" * 32
OUTPUTS = (
    "hoist_force",
    "crowd_force",
    "tangential_resistance",
    "normal_resistance",
    "loaded_mass",
    "kinetic_energy",
    "potential_energy",
)


@dataclass(frozen=True)
class Server:
    base: str
    url: str  # host:port, as tritonclient wants it
    key: str

    @property
    def headers(self) -> dict[str, str]:
        """A fresh dict per call (tritonclient adds its own headers to the one it is given)."""
        return {"Authorization": f"Bearer {self.key}"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory, checkpoint: Path) -> Iterator[Server]:
    port = _free_port()
    tmp = tmp_path_factory.mktemp("v2")
    env = {k: v for k, v in os.environ.items() if not k.startswith("HPINN_")}
    env |= {
        "HPINN_PORT": str(port),
        "HPINN_DEFAULT_CHECKPOINT": str(checkpoint),
        "HPINN_BOOTSTRAP_ADMIN_KEY": KEY,
        "HPINN_JOB_EXECUTOR": "worker",
        "HPINN_LOG_LEVEL": "warning",
        "OMP_NUM_THREADS": "1",
        "PYTHONPATH": str(ROOT),
    }
    proc = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "serve"],
        cwd=tmp,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 90
        while True:
            assert proc.poll() is None, proc.communicate()[1]
            assert time.monotonic() < deadline, "the server did not start"
            try:
                if httpx.get(f"{base}/readyz", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            time.sleep(0.3)
        yield Server(base=base, url=f"127.0.0.1:{port}", key=KEY)
    finally:
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=60)


def _batch(b: int = 3, t: int = 50) -> dict[str, np.ndarray[Any, Any]]:
    ws = [window(t, seed=70 + i, dt=0.1 + 0.01 * i) for i in range(b)]
    return {
        "psi": np.array([w["psi"] for w in ws]),
        "r": np.array([w["r"] for w in ws]),
        "depth": np.array([w["depth"] for w in ws]),
        "dt": np.array([w["dt"] for w in ws]),
    }


def _inputs(
    arrays: dict[str, np.ndarray[Any, Any]], *, datatype: str = "FP64", binary: bool = False
) -> list[triton.InferInput]:
    out = []
    for name, arr in arrays.items():
        cast = arr.astype(np.float64 if datatype == "FP64" else np.float32)
        inp = triton.InferInput(name, list(cast.shape), datatype)
        inp.set_data_from_numpy(cast, binary_data=binary)
        out.append(inp)
    return out


def _v1(server: Server, arrays: dict[str, np.ndarray[Any, Any]]) -> list[dict[str, Any]]:
    windows = [
        {"psi": arrays["psi"][i].tolist(), "r": arrays["r"][i].tolist(),
         "depth": arrays["depth"][i].tolist(), "dt": float(arrays["dt"][i])}
        for i in range(len(arrays["dt"]))
    ]  # fmt: skip
    resp = httpx.post(
        f"{server.base}/v1/predictions:batch",
        json={"windows": windows},
        headers=server.headers,
        timeout=30,
    )
    assert resp.status_code == 200, resp.text
    result: list[dict[str, Any]] = resp.json()["windows"]
    return result


def test_health_server_and_model_metadata(server: Server) -> None:
    client = triton.InferenceServerClient(server.url)
    assert client.is_server_live() and client.is_server_ready()
    meta = client.get_server_metadata()
    assert meta["name"] == "hpinn"
    assert client.is_model_ready("test-hpinn", headers=server.headers)
    assert client.is_model_ready("test-hpinn", "1", headers=server.headers)
    model = client.get_model_metadata("test-hpinn", headers=server.headers)
    assert model["versions"] == ["1"]
    assert {i["name"]: i["shape"] for i in model["inputs"]} == {
        "psi": [-1, -1], "r": [-1, -1], "depth": [-1, -1], "dt": [-1]
    }  # fmt: skip
    assert [o["name"] for o in model["outputs"]] == list(OUTPUTS)
    assert client.get_model_metadata("test-hpinn", "1", headers=server.headers) == model
    with pytest.raises(InferenceServerException):  # no key: 401
        client.get_model_metadata("test-hpinn")
    missing = httpx.get(f"{server.base}/v2/models/nope", headers=server.headers)
    assert missing.status_code == 404 and set(missing.json()) == {"error"}


@pytest.mark.parametrize(("datatype", "binary"), [("FP64", False), ("FP32", True)])
def test_infer_equals_v1_and_stores_a_run(server: Server, datatype: str, binary: bool) -> None:
    client = triton.InferenceServerClient(server.url)
    arrays = _batch()
    result = client.infer(
        "test-hpinn",
        _inputs(arrays, datatype=datatype, binary=binary),
        request_id="req-7",
        headers=server.headers,
        outputs=[triton.InferRequestedOutput(n, binary_data=binary) for n in OUTPUTS],
    )
    response = result.get_response()
    assert response["id"] == "req-7" and response["model_version"] == "1"
    sent = {
        k: v.astype(np.float32 if datatype == "FP32" else np.float64) for k, v in arrays.items()
    }
    expected = _v1(server, {k: v.astype(np.float64) for k, v in sent.items()})
    for name in OUTPUTS:
        got = result.as_numpy(name)
        assert got is not None and got.shape == (3, 50)
        want = np.array([w[name] for w in expected])
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)
    run_id = response["parameters"]["prediction_id"]
    stored = httpx.get(f"{server.base}/v1/predictions/{run_id}", headers=server.headers).json()
    assert stored["n_windows"] == 3 and stored["model"]["version"] == "1"


def test_requested_outputs_only_and_version_route(server: Server) -> None:
    client = triton.InferenceServerClient(server.url)
    result = client.infer(
        "test-hpinn",
        _inputs(_batch(2, 20)),
        model_version="1",
        headers=server.headers,
        outputs=[triton.InferRequestedOutput("crowd_force", binary_data=False)],
    )
    assert [o["name"] for o in result.get_response()["outputs"]] == ["crowd_force"]


def test_errors_are_protocol_errors(server: Server) -> None:
    client = triton.InferenceServerClient(server.url)
    arrays = _batch(2, 20)
    arrays["depth"] = arrays["depth"].copy()
    arrays["depth"][1, 4] = -1.0
    with pytest.raises(InferenceServerException, match=r"windows\[1\]\.depth\[4\]|depth\[4\]"):
        client.infer("test-hpinn", _inputs(arrays), headers=server.headers)
    bad_shape = httpx.post(
        f"{server.base}/v2/models/test-hpinn/infer",
        json={"inputs": [{"name": "psi", "shape": [2], "datatype": "FP64", "data": [0.1, 0.2]}]},
        headers=server.headers,
    )
    assert bad_shape.status_code == 400
    assert set(bad_shape.json()) == {"error"} and "psi" in bad_shape.json()["error"]
    unknown = httpx.post(
        f"{server.base}/v2/models/test-hpinn/infer",
        json={"inputs": [], "outputs": [{"name": "torque"}]},
        headers=server.headers,
    )
    assert unknown.status_code == 400 and set(unknown.json()) == {"error"}

"""Latency and throughput of the prediction service beside the in-process model time.

For one 120-step window (``POST /v1/predictions``) and for batches of 256 and 1024 such windows
(``POST /v1/predictions:batch``) it prints p50/p99 wall time per request and windows per second,
next to ``hpinn.inference.Predictor.predict`` on the same inputs in this process (the model
alone: validation, derivatives, one forward pass). The ratio service / model is the service's
overhead, printed as the ratio of the medians and as the median of the ratios of alternating
service and model calls (robust to other load on a shared machine). The overhead is JSON
parsing and validation, the API-key lookup, derivatives, residuals and drive-limit flags,
storing the run (inputs and outputs) in the database, and JSON encoding. "Overhead (in
request)" is the median over requests of the request's wall time divided by the model time the
same request reports (``model_ms``, measured inside the server): the one ratio that needs no
second measurement, so it holds on a loaded machine and for both transports. Two columns come
from the responses: "model in service" (``model_ms``, the model call inside the service) and
"handler" (``latency_ms``, from the route's start to the stored run, before JSON encoding);
the rest of the service time is reading and parsing the request body and writing the response.

Transports (``--transport``), each timed by a client that adds nothing of its own to the time
(the body is read as bytes and decoded only after the request was timed):

* ``asgi``: the app in this process, each request handed to the ASGI application directly on
  the app's event loop (the loop of Starlette's TestClient, which runs the lifespan) and timed
  there, from the call to the last body message;
* ``http``: ``hpinn serve`` (uvicorn) in a child process, called over loopback HTTP on one
  keep-alive socket (:class:`RawClient`: a request built once, the response read by its
  ``Content-Length``) — what a lean client on the same host sees.

"Overhead (in request, old client)" is the same ratio for the clients of the earlier rounds,
one request after each timed one: Starlette's TestClient (asgi) and a keep-alive
``httpx.Client`` (http), whose own request building and response parsing (~0.5-3 ms a
request, more for a 12 MB body) were counted as service time.

The windows are whole simulated WK-55 dig cycles of ``--steps`` samples (psi, r, depth, dt;
no derivatives, so the service differentiates them). The checkpoint is the shipped default
when present, else an untrained HPINN of the default architecture built here (the same
arithmetic as a trained one of that architecture); the printout says which. The service runs
on a temporary SQLite database with authentication on and no job executor.

    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/bench_api.py [--transport both]

``--concurrency N`` prints instead the closed-loop load figures of docs/results.md: ``hpinn
serve`` pinned to one core (``taskset -c 0``, one torch thread), N client threads (on the other
cores) each sending single-window ``POST /v1/predictions`` back to back for ``--duration``
seconds: windows/s in all, p50/p99 latency and the mean windows per forward pass (from
``hpinn_batch_windows``), beside the raw model's throughput at batch N and its one-window
latency on the same core, and one client alone. The lone client alternates, in
``--lone-rounds`` rounds, between that server (default settings: batching on) and a second
server of the same checkout with batching off (``HPINN_BATCH_MAX_WINDOWS=1``,
``HPINN_BATCH_MAX_WAIT_MS=0``), with a block of raw one-window model calls on the server's core
in each round: the printout ends with what batching adds to a lone client's p50 (on − off) and
the request over the raw model call (on − raw), each the median of the rounds' differences,
and the same by CPU (the server's CPU per request against the raw call's thread CPU). The
clients (``--client``) are by default light: each thread sends a prebuilt raw HTTP/1.1 request
on a keep-alive socket and reads the response, so that the clients' own CPU (printed, with the
server's, as a share of one core: ``client CPU``, ``server CPU``) stays a few percent and the
server is what is measured; ``server CPU ms / window`` is the server's CPU over its throughput
(what a window costs the server, which the machine's other load moves less than windows/s; the
header gives the raw model's thread CPU per window at batch N beside it); ``--client httpx``
uses ``httpx.Client`` as before (~1 ms of client CPU a request), and ``--client-procs P``
spreads the client threads over P processes. ``--server-root DIR`` runs the server from another
checkout (e.g. the code before a change) for a before/after comparison; ``--before DIR``
runs a server from DIR beside this one in the same run (rows side by side): with
``--concurrency`` first the server from DIR and then this one; for the latency table it adds
an ``http before`` transport, both servers running at once and their requests alternating,
one to each in turn, so that both see the same load of a shared machine (the asgi rows are
this checkout's).

The batch cases also run in the Arrow IPC form (``batch 256 arrow``, ``batch 1024 arrow``:
``Content-Type`` and ``Accept: application/vnd.apache.arrow.stream``, docs/service.md); a
server that answers them 415 (from before the Arrow form) gets no row for them.

``--offsets DATASET --checkpoint DIR`` prints instead the window-offset table of
docs/service.md (what a window that starts inside a dig cycle costs a trained model).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import torch

from hpinn.checkpoint import default_checkpoint_path
from hpinn.inference import Predictor, WindowInput

ROOT = Path(__file__).resolve().parents[1]
BOOTSTRAP_KEY = "hpinn_benchkey_" + "b" * 40


@dataclass(frozen=True)
class Case:
    label: str
    path: str
    windows: int
    repeats: int
    arrow: bool = False  # request and response as Arrow IPC streams (docs/service.md)


@dataclass(frozen=True)
class Timing:
    p50_ms: float
    p99_ms: float

    @classmethod
    def of(cls, seconds: list[float]) -> Timing:
        ordered = sorted(seconds)
        p99 = ordered[min(len(ordered) - 1, round(0.99 * (len(ordered) - 1)))]
        return cls(statistics.median(ordered) * 1e3, p99 * 1e3)


def _build_checkpoint(target: Path) -> Path:
    """An untrained HPINN of the default architecture (HPINNConfig()) for the WK-55 shovel."""
    from hpinn.checkpoint import save_checkpoint
    from hpinn.models import HPINNConfig, Normalisation, build_model, model_config_dict
    from hpinn.physics.config import load_material, load_shovel

    shovel, material = load_shovel("wk55"), load_material("ore")
    norm = Normalisation(  # orders of magnitude of a WK-55 cycle; timing does not depend on them
        input_mean=(0.5, 10.0, 0.1, 0.2, 0.0, 0.0, 1.0),
        input_scale=(0.3, 1.5, 0.1, 0.2, 0.1, 0.1, 1.0),
        force_mean=(1.0e6, 4.0e5),
        force_scale=(3.0e5, 2.0e5),
        generalized_scale=(5.0e6, 3.0e5),
        power_scale=1.0e6,
        resistance_scale=2.0e5,
        mass_scale=(1.0e7, 2.0e5),
    )
    torch.manual_seed(0)
    model = build_model("hpinn", HPINNConfig().to_dict(), shovel, material, norm)
    save_checkpoint(
        model,
        target,
        kind="hpinn",
        name="bench-hpinn",
        version="untrained",
        architecture=model_config_dict(model),
        normalisation=norm.to_dict(),
        shovel=shovel,
        material=material,
        data_fingerprint="0" * 64,
        metrics={},
        training={"note": "untrained, built by benchmarks/bench_api.py"},
    )
    return target


def _checkpoint(arg: Path | None, work: Path) -> tuple[Path, str]:
    if arg is not None:
        return arg, f"{arg} (given)"
    shipped = default_checkpoint_path()
    if shipped.is_dir():
        return shipped, f"{shipped} (the shipped default)"
    built = _build_checkpoint(work / "bench-hpinn")
    return built, "untrained HPINN, default architecture, built here (no shipped checkpoint)"


def _cycles(steps: int, n: int) -> list[dict[str, Any]]:
    """``n`` window bodies: whole simulated WK-55 cycles of ``steps`` samples."""
    from hpinn.physics.config import load_material, load_shovel
    from hpinn.simulate.simulator import SimulationConfig, simulate

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        config = SimulationConfig(
            shovel=load_shovel("wk55"),
            material=load_material("ore"),
            n_cycles=32,
            seed=7,
            duration=steps * 0.1 - 0.1,
        )
        ds = simulate(config).dataset
    cycles = list(ds.cycles())
    bodies = []
    for i in range(n):
        c = cycles[i % len(cycles)]
        bodies.append(
            {
                "psi": np.asarray(c["psi"]).tolist(),
                "r": np.asarray(c["r"]).tolist(),
                "depth": np.asarray(c["depth"]).tolist(),
                "dt": float(c.dt),
                "shovel_id": "wk55-bench",
                "cycle_id": f"c{i}",
            }
        )
    assert all(len(b["psi"]) == steps for b in bodies), "simulated cycles have another length"
    return bodies


def _inputs(bodies: list[dict[str, Any]]) -> list[WindowInput]:
    return [
        WindowInput(
            psi=np.asarray(b["psi"]), r=np.asarray(b["r"]), depth=np.asarray(b["depth"]), dt=b["dt"]
        )
        for b in bodies
    ]


ARROW = "application/vnd.apache.arrow.stream"


def _arrow_payload(bodies: list[dict[str, Any]]) -> bytes:
    """The long-form Arrow table of docs/service.md ("Arrow batches")."""
    import pyarrow as pa

    lengths = [len(b["psi"]) for b in bodies]
    columns: dict[str, Any] = {"window": np.repeat(np.arange(len(bodies)), lengths)}
    for name in ("psi", "r", "depth"):
        columns[name] = np.concatenate([np.asarray(b[name], dtype=np.float64) for b in bodies])
    columns["dt"] = np.repeat([float(b["dt"]) for b in bodies], lengths)
    for name in ("shovel_id", "cycle_id"):
        columns[name] = [b[name] for b, n in zip(bodies, lengths, strict=True) for _ in range(n)]
    table = pa.table(columns)
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, table.schema) as writer:
        writer.write_table(table)
    return bytes(sink.getvalue().to_pybytes())


def _payload(case: Case, bodies: list[dict[str, Any]]) -> bytes:
    if case.path == "/v1/predictions":
        return json.dumps(bodies[0]).encode()
    if case.arrow:
        return _arrow_payload(bodies[: case.windows])
    return json.dumps({"windows": bodies[: case.windows]}).encode()


def _headers(case: Case) -> dict[str, str]:
    if case.arrow:
        return {"content-type": ARROW, "accept": ARROW}
    return {"content-type": "application/json"}


@dataclass(frozen=True)
class Reply:
    """One answered request as a client saw it: the status, the media type and the body
    (not decoded), and the request's wall time as that client measured it."""

    status_code: int
    content_type: str
    content: bytes
    seconds: float


def _reported(reply: Reply) -> dict[str, Any]:
    """The response's JSON body, or the ``hpinn`` metadata of an Arrow response (decoded
    after the request was timed)."""
    if reply.content_type.startswith(ARROW):
        import pyarrow as pa

        table = pa.ipc.open_stream(pa.BufferReader(reply.content)).read_all()
        return dict(json.loads(table.schema.metadata[b"hpinn"]))
    return dict(json.loads(reply.content))


Post = Callable[[str, bytes, dict[str, str]], Reply]


def _httpx_post(client: httpx.Client, extra_headers: dict[str, str]) -> Post:
    """The former client of the latency table (``httpx.Client`` or Starlette's TestClient):
    the time includes its request building, response parsing and reading of the body."""

    def post(path: str, payload: bytes, headers: dict[str, str]) -> Reply:
        t0 = time.perf_counter()
        resp = client.post(path, content=payload, headers={**extra_headers, **headers})
        resp.read()
        elapsed = time.perf_counter() - t0
        return Reply(resp.status_code, resp.headers.get("content-type", ""), resp.content, elapsed)

    return post


class RawClient:
    """A keep-alive HTTP/1.1 client on one socket that sends a request built once per
    (path, body, headers) and reads the response by its ``Content-Length`` into a buffer,
    without parsing more than the status line and headers: the time it measures is the
    server's (and loopback's), not a client library's."""

    def __init__(self, base: str, headers: dict[str, str]) -> None:
        host, port = base.removeprefix("http://").rsplit(":", 1)
        self.host = f"{host}:{port}"
        self._address = (host, int(port))
        self.headers = headers
        self.sock: socket.socket | None = None
        self._built: dict[tuple[str, int, tuple[tuple[str, str], ...]], bytes] = {}
        self._buffer = bytearray(1 << 16)

    def _connect(self) -> socket.socket:
        self.close()
        self.sock = socket.create_connection(self._address)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return self.sock

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None

    def _request(self, path: str, payload: bytes, headers: dict[str, str]) -> bytes:
        key = (path, id(payload), tuple(sorted(headers.items())))
        built = self._built.get(key)
        if built is None:
            lines = [f"POST {path} HTTP/1.1", f"Host: {self.host}"]
            lines += [f"{k}: {v}" for k, v in {**self.headers, **headers}.items()]
            lines.append(f"Content-Length: {len(payload)}")
            built = ("\r\n".join(lines) + "\r\n\r\n").encode("latin-1") + payload
            self._built = {key: built}  # one request kept (the payload of the case)
        return built

    def post(self, path: str, payload: bytes, headers: dict[str, str]) -> Reply:
        request = self._request(path, payload, headers)
        try:
            return self._exchange(self.sock or self._connect(), request)
        except (
            _IdleClosedError
        ):  # the server closed the idle keep-alive connection (uvicorn: after 5 s)
            return self._exchange(self._connect(), request)

    def _exchange(self, sock: socket.socket, request: bytes) -> Reply:
        buffer = self._buffer
        have = 0
        t0 = time.perf_counter()
        try:
            sock.sendall(request)
            while True:  # the head
                if have == len(buffer):
                    buffer.extend(bytes(len(buffer)))
                got = sock.recv_into(memoryview(buffer)[have:])
                if not got:
                    raise ConnectionError("the server closed the connection")
                have += got
                end = buffer.find(b"\r\n\r\n", 0, have)
                if end >= 0:
                    break
        except ConnectionError as exc:  # BrokenPipeError and ConnectionResetError too
            if have == 0:
                raise _IdleClosedError from exc
            raise
        head = bytes(buffer[:end]).decode("latin-1").split("\r\n")
        fields = {}
        for line in head[1:]:
            name, _, value = line.partition(":")
            fields[name.strip().lower()] = value.strip()
        total = end + 4 + int(fields.get("content-length", "0"))
        if total > len(buffer):
            buffer.extend(bytes(total - len(buffer)))
        view = memoryview(buffer)
        while have < total:
            got = sock.recv_into(view[have:total])
            if not got:
                raise ConnectionError("the server closed the connection")
            have += got
        elapsed = time.perf_counter() - t0
        body = bytes(view[end + 4 : total])
        view.release()
        return Reply(int(head[0].split(" ", 2)[1]), fields.get("content-type", ""), body, elapsed)


class _IdleClosedError(Exception):
    """The keep-alive connection was closed before any byte of the response came."""


def _asgi_post(app: Any, portal: Any, extra_headers: dict[str, str]) -> Post:
    """A request handed to the ASGI app directly on the app's event loop (the TestClient's
    portal thread), timed inside that loop from the call to the last body message: no HTTP
    client library and no hop between threads in the time."""

    async def call(path: str, payload: bytes, headers: dict[str, str]) -> Reply:
        import asyncio

        pairs = [(k.lower().encode("latin-1"), v.encode("latin-1")) for k, v in headers.items()]
        pairs.append((b"content-length", str(len(payload)).encode()))
        scope = {
            "type": "http",
            "asgi": {"version": "3.0"},
            "http_version": "1.1",
            "method": "POST",
            "scheme": "http",
            "path": path,
            "raw_path": path.encode(),
            "query_string": b"",
            "root_path": "",
            "headers": [(b"host", b"testserver"), *pairs],
            "client": ("127.0.0.1", 50000),
            "server": ("testserver", 80),
            "state": {},
        }
        done = asyncio.Event()
        sent = [False]

        async def receive() -> dict[str, Any]:
            if not sent[0]:
                sent[0] = True
                return {"type": "http.request", "body": payload, "more_body": False}
            await done.wait()
            return {"type": "http.disconnect"}

        status = [0]
        media = [""]
        chunks: list[bytes] = []

        async def send(message: dict[str, Any]) -> None:
            if message["type"] == "http.response.start":
                status[0] = message["status"]
                for name, value in message.get("headers", ()):
                    if name.lower() == b"content-type":
                        media[0] = value.decode("latin-1")
            elif message["type"] == "http.response.body":
                chunks.append(message.get("body", b""))
                if not message.get("more_body", False):
                    done.set()

        t0 = time.perf_counter()
        await app(scope, receive, send)
        elapsed = time.perf_counter() - t0
        done.set()
        return Reply(status[0], media[0], b"".join(chunks), elapsed)

    def post(path: str, payload: bytes, headers: dict[str, str]) -> Reply:
        reply: Reply = portal.call(call, path, payload, {**extra_headers, **headers})
        return reply

    return post


@dataclass(frozen=True)
class Row:
    case: Case
    service: Timing
    model: Timing
    server_model_ms: float
    handler_ms: float
    paired_ratio: float | None
    in_request_ratio: float
    old_client_ratio: float | None
    request_bytes: int
    response_bytes: int


def _model_seconds(case: Case, bodies: list[dict[str, Any]], predictor: Predictor) -> float:
    t0 = time.perf_counter()
    predictor.predict(_inputs(bodies[: case.windows]))
    return time.perf_counter() - t0


def _model_cpu_seconds(n: int, bodies: list[dict[str, Any]], predictor: Predictor) -> float:
    """Thread CPU seconds of one forward pass of ``n`` windows (the model's own cost, which
    the machine's other load inflates less than the wall time)."""
    inputs = _inputs(bodies[:n])
    t0 = time.thread_time()
    predictor.predict(inputs)
    return time.thread_time() - t0


@dataclass
class _Samples:
    service: list[float] = field(default_factory=list)
    server_model_ms: list[float] = field(default_factory=list)
    handler_ms: list[float] = field(default_factory=list)
    old_ratios: list[float] = field(default_factory=list)
    response_bytes: int = 0
    refused: bool = False  # 415 for an Arrow case: a server from before the Arrow form


def _measure(
    targets: list[tuple[Post, Post | None]],
    case: Case,
    bodies: list[dict[str, Any]],
    predictor: Predictor,
    model_block: list[float] | None,
) -> list[Row | None]:
    """Time ``case`` on each service of ``targets`` (two warm-up calls first), the services'
    requests alternating (before, after, before, ...: both see the same load), and the same
    windows through the in-process Predictor: alternating with the service calls when
    ``model_block`` is None (same process: both see the same load), else ``model_block``,
    timed beforehand (a server in another process: its idle OpenMP threads would slow calls
    made right after its own). Each target is (client, former client or None): the former
    client makes one call after each of the client's, for the column of its in-request
    ratio. A row per target (None: the server refused an Arrow case with 415)."""
    payload = _payload(case, bodies)
    samples = [_Samples() for _ in targets]
    model: list[float] = []
    for i in range(case.repeats + 2):
        for (post, old_post), got in zip(targets, samples, strict=True):
            if got.refused:
                continue
            resp = post(case.path, payload, _headers(case))
            if resp.status_code == 415 and case.arrow:
                got.refused = True
                continue
            if resp.status_code != 200:
                raise SystemExit(f"{case.label}: HTTP {resp.status_code}: {resp.content[:500]!r}")
            old = old_post(case.path, payload, _headers(case)) if old_post is not None else None
            if i >= 2:
                got.service.append(resp.seconds)
                out = _reported(resp)
                got.server_model_ms.append(float(out["model_ms"]))
                got.handler_ms.append(float(out["latency_ms"]))
                got.response_bytes = len(resp.content)
                if old is not None:
                    ratio = old.seconds / (float(_reported(old)["model_ms"]) / 1e3)
                    got.old_ratios.append(ratio)
        own = _model_seconds(case, bodies, predictor) if model_block is None else None
        if i >= 2 and own is not None:
            model.append(own)
    rows: list[Row | None] = []
    for got in samples:
        if got.refused:
            rows.append(None)
            continue
        paired = None
        if model_block is None:
            paired = statistics.median(a / b for a, b in zip(got.service, model, strict=True))
        rows.append(
            Row(
                case=case,
                service=Timing.of(got.service),
                model=Timing.of(model if model_block is None else model_block),
                server_model_ms=statistics.median(got.server_model_ms),
                handler_ms=statistics.median(got.handler_ms),
                paired_ratio=paired,
                in_request_ratio=statistics.median(
                    a / (m / 1e3) for a, m in zip(got.service, got.server_model_ms, strict=True)
                ),
                old_client_ratio=statistics.median(got.old_ratios) if got.old_ratios else None,
                request_bytes=len(payload),
                response_bytes=got.response_bytes,
            )
        )
    return rows


def _settings_env(data_dir: Path, checkpoint: Path) -> dict[str, str]:
    return {
        "HPINN_DATA_DIR": str(data_dir),
        "HPINN_DEFAULT_CHECKPOINT": str(checkpoint),
        "HPINN_BOOTSTRAP_ADMIN_KEY": BOOTSTRAP_KEY,
        "HPINN_JOB_EXECUTOR": "worker",  # no job thread in the API process
        "HPINN_LOG_LEVEL": "warning",
        "HPINN_MAX_BODY_BYTES": str(64 * 1024 * 1024),
    }


def _run_asgi(
    cases: list[Case], bodies: list[dict[str, Any]], env: dict[str, str], predictor: Predictor
) -> list[Row]:
    with warnings.catch_warnings():  # starlette's TestClient would prefer httpx2
        warnings.simplefilter("ignore")
        from fastapi.testclient import TestClient

    from app.core.settings import Settings
    from app.main import create_app

    fields = {k.removeprefix("HPINN_").lower(): v for k, v in env.items()}
    settings = Settings.model_validate(fields)
    auth = {"Authorization": f"Bearer {BOOTSTRAP_KEY}"}
    app = create_app(settings)
    with (
        warnings.catch_warnings(),
        TestClient(app) as client,
    ):
        warnings.simplefilter("ignore")
        post = _asgi_post(app, client.portal, auth)
        old = _httpx_post(client, auth)
        rows = [_measure([(post, old)], case, bodies, predictor, None)[0] for case in cases]
        return [r for r in rows if r is not None]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _run_http(
    cases: list[Case],
    bodies: list[dict[str, Any]],
    servers: list[tuple[dict[str, str], Path]],
    predictor: Predictor,
    pin: str | None = None,
) -> list[list[Row]]:
    """The http rows of each server (settings, checkout), all started before the first
    request and measured side by side (:func:`_measure`: their requests alternate);
    ``pin``: the CPU list every server is pinned to (``taskset -c``), None: not pinned."""
    blocks = {  # before the servers exist (see _measure)
        case.label: [_model_seconds(case, bodies, predictor) for _ in range(case.repeats + 2)][2:]
        for case in cases
    }
    started: list[subprocess.Popen[str]] = []
    clients: list[tuple[RawClient, httpx.Client]] = []
    auth = {"Authorization": f"Bearer {BOOTSTRAP_KEY}"}
    try:
        for env, root in servers:
            proc, base = _start_server(env, root, pin=pin)
            started.append(proc)
            clients.append(
                (RawClient(base, auth), httpx.Client(base_url=base, headers=auth, timeout=300))
            )
        targets: list[tuple[Post, Post | None]] = [
            (raw.post, _httpx_post(client, {})) for raw, client in clients
        ]
        measured = [
            _measure(targets, case, bodies, predictor, blocks[case.label]) for case in cases
        ]
        per_server: list[list[Row]] = [[] for _ in servers]
        for rows in measured:
            for k, row in enumerate(rows):
                if row is not None:
                    per_server[k].append(row)
        return per_server
    finally:
        for raw, client in clients:
            raw.close()
            client.close()
        for proc in started:
            proc.terminate()
            proc.wait(timeout=60)


def _start_server(
    env: dict[str, str], root: Path, *, pin: str | None
) -> tuple[subprocess.Popen[str], str]:
    port = _free_port()
    child_env = {**os.environ, **env, "HPINN_PORT": str(port), "PYTHONPATH": str(root)}
    command = [sys.executable, "-m", "app.cli", "serve"]
    if pin is not None:
        command = ["taskset", "-c", pin, *command]
    proc = subprocess.Popen(
        command,
        env=child_env,
        cwd=root,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 120
    while True:
        if proc.poll() is not None:
            raise SystemExit(f"hpinn serve exited: {proc.stderr.read() if proc.stderr else ''}")
        try:
            if httpx.get(f"{base}/readyz", timeout=2).status_code == 200:
                return proc, base
        except httpx.TransportError:
            pass
        if time.monotonic() > deadline:
            raise SystemExit("hpinn serve did not become ready in 120 s")
        time.sleep(0.3)


def _raw_request(base: str, payload: bytes) -> bytes:
    """The whole HTTP/1.1 request of a single-window prediction, built once."""
    host = base.removeprefix("http://")
    head = (
        f"POST /v1/predictions HTTP/1.1\r\nHost: {host}\r\n"
        f"Authorization: Bearer {BOOTSTRAP_KEY}\r\nContent-Type: application/json\r\n"
        f"Content-Length: {len(payload)}\r\n\r\n"
    )
    return head.encode("ascii") + payload


def _raw_post(sock: socket.socket, request: bytes, buffer: bytearray) -> int:
    """Send ``request`` on a keep-alive socket and read one response; its status code."""
    sock.sendall(request)
    while True:
        end = buffer.find(b"\r\n\r\n")
        if end >= 0:
            break
        chunk = sock.recv(65536)
        if not chunk:
            raise ConnectionError("the server closed the connection")
        buffer += chunk
    head = bytes(buffer[:end]).decode("latin-1")
    status = int(head.split(" ", 2)[1])
    length = 0
    for line in head.split("\r\n")[1:]:
        name, _, value = line.partition(":")
        if name.strip().lower() == "content-length":
            length = int(value)
    total = end + 4 + length
    while len(buffer) < total:
        chunk = sock.recv(65536)
        if not chunk:
            raise ConnectionError("the server closed the connection")
        buffer += chunk
    del buffer[:total]
    return status


def _client_loop(
    base: str, payload: bytes, clients: int, duration: float, client: str
) -> tuple[list[float], int, float]:
    """``clients`` threads posting ``payload`` back to back for ``duration`` s: (latencies,
    errors, CPU seconds this process spent meanwhile)."""
    import threading

    headers = {"Authorization": f"Bearer {BOOTSTRAP_KEY}", "content-type": "application/json"}
    latencies: list[float] = []
    errors = [0]
    lock = threading.Lock()
    start = threading.Barrier(clients + 1)
    stop_at = [0.0]
    request = _raw_request(base, payload)
    host, port = base.removeprefix("http://").rsplit(":", 1)

    def run_raw() -> None:
        with socket.create_connection((host, int(port))) as sock:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            buffer = bytearray()
            _raw_post(sock, request, buffer)  # connect, warm
            start.wait()
            mine: list[float] = []
            bad = 0
            while time.perf_counter() < stop_at[0]:
                t0 = time.perf_counter()
                if _raw_post(sock, request, buffer) == 200:
                    mine.append(time.perf_counter() - t0)
                else:
                    bad += 1
            with lock:
                latencies.extend(mine)
                errors[0] += bad

    def run_httpx() -> None:
        with httpx.Client(base_url=base, headers=headers, timeout=60) as c:
            c.post("/v1/predictions", content=payload)  # connect, warm
            start.wait()
            mine: list[float] = []
            bad = 0
            while time.perf_counter() < stop_at[0]:
                t0 = time.perf_counter()
                r = c.post("/v1/predictions", content=payload)
                if r.status_code == 200:
                    mine.append(time.perf_counter() - t0)
                else:
                    bad += 1
            with lock:
                latencies.extend(mine)
                errors[0] += bad

    target = run_raw if client == "raw" else run_httpx
    threads = [threading.Thread(target=target) for _ in range(clients)]
    for t in threads:
        t.start()
    stop_at[0] = time.perf_counter() + duration + 60  # until the barrier releases
    start.wait()
    cpu0 = time.process_time()
    stop_at[0] = time.perf_counter() + duration
    for t in threads:
        t.join()
    return latencies, errors[0], time.process_time() - cpu0


def _client_process(args: tuple[str, bytes, int, float, str]) -> tuple[list[float], int, float]:
    return _client_loop(*args)


def _process_cpu(pid: int) -> float:
    """CPU seconds (user + system) process ``pid`` has used (Linux ``/proc``)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@dataclass(frozen=True)
class LoadRow:
    clients: int
    windows_per_s: float
    timing: Timing
    errors: int
    client_cpu: float  # share of one core the client processes used
    server_cpu: float  # share of one core the server process used
    latencies: tuple[float, ...] = ()  # seconds, one per answered request
    pass_windows: float = math.nan  # mean windows per forward pass (hpinn_batch_windows)


def _closed_loop(
    base: str,
    payload: bytes,
    clients: int,
    duration: float,
    *,
    client: str = "raw",
    procs: int = 1,
    server_pid: int | None = None,
) -> LoadRow:
    """``clients`` closed-loop clients (threads, spread over ``procs`` processes) posting
    ``payload`` back to back; windows/s, latency, and the CPU the clients and the server
    used meanwhile (to tell whether the clients, not the server, are the limit)."""
    procs = max(1, min(procs, clients))
    shares = [clients // procs + (1 if i < clients % procs else 0) for i in range(procs)]
    passes0 = _passes(base)
    cpu0 = _process_cpu(server_pid) if server_pid is not None else 0.0
    t0 = time.perf_counter()
    if procs == 1:
        parts = [_client_loop(base, payload, clients, duration, client)]
    else:
        import multiprocessing

        with multiprocessing.get_context("fork").Pool(procs) as pool:
            parts = pool.map(
                _client_process, [(base, payload, k, duration, client) for k in shares]
            )
    wall = time.perf_counter() - t0
    server = (_process_cpu(server_pid) - cpu0) / wall if server_pid is not None else math.nan
    passes1 = _passes(base)
    latencies = [x for lat, _, _ in parts for x in lat]
    return LoadRow(
        clients=clients,
        windows_per_s=len(latencies) / duration,
        timing=Timing.of(latencies),
        errors=sum(e for _, e, _ in parts),
        client_cpu=sum(c for _, _, c in parts) / duration,
        server_cpu=server,
        latencies=tuple(latencies),
        pass_windows=(passes1[0] - passes0[0]) / max(passes1[1] - passes0[1], 1e-9),
    )


def _passes(base: str) -> tuple[float, float]:
    """(windows, forward passes) so far: ``hpinn_batch_windows``' sum and count in
    ``/metrics``."""
    text = httpx.get(
        f"{base}/metrics", headers={"Authorization": f"Bearer {BOOTSTRAP_KEY}"}, timeout=30
    ).text
    found = {"sum": 0.0, "count": 0.0}
    for line in text.splitlines():
        for part in found:
            if line.startswith(f"hpinn_batch_windows_{part} "):
                found[part] = float(line.split()[-1])
    return found["sum"], found["count"]


BATCHING_OFF = {"HPINN_BATCH_MAX_WINDOWS": "1", "HPINN_BATCH_MAX_WAIT_MS": "0"}
"""The settings of a server without micro-batching (README: one window per forward pass, no
wait): the lone client's reference for what the micro-batcher adds."""


@dataclass(frozen=True)
class LoneRows:
    on: LoadRow  # the server with the default (batching) settings
    off: LoadRow  # the same checkout with BATCHING_OFF
    raw: Timing  # the raw one-window model call on the server's core, in the same rounds
    raw_cpu: Timing  # its thread CPU time
    paired_ms: float  # median over rounds of (p50 on - p50 off)
    paired_raw_ms: float  # median over rounds of (p50 on - raw p50)


def _merged(rows: list[LoadRow], duration: float) -> LoadRow:
    latencies = [x for r in rows for x in r.latencies]
    passes = [r.pass_windows for r in rows if not math.isnan(r.pass_windows)]
    return LoadRow(
        clients=rows[0].clients,
        windows_per_s=len(latencies) / duration,
        timing=Timing.of(latencies),
        errors=sum(r.errors for r in rows),
        client_cpu=statistics.fmean(r.client_cpu for r in rows),
        server_cpu=statistics.fmean(r.server_cpu for r in rows),
        latencies=tuple(latencies),
        pass_windows=statistics.fmean(passes) if passes else math.nan,
    )


def _lone(
    on: tuple[subprocess.Popen[str], str],
    off: tuple[subprocess.Popen[str], str],
    payload: bytes,
    raw_call: Callable[[], float],
    args: argparse.Namespace,
    cores: tuple[set[int], set[int]],
) -> LoneRows:
    """A lone client, alternating in ``--lone-rounds`` rounds between the server with
    batching on and the same checkout with batching off, with a block of raw one-window model
    calls on the server's core in each round (``cores``: the server's, the clients')."""
    block = args.duration / args.lone_rounds
    on_rows, off_rows, raw_s, raw_cpu, diffs, diffs_raw = [], [], [], [], [], []
    for _ in range(args.lone_rounds):
        got = {}
        for name, (proc, base) in (("on", on), ("off", off)):
            got[name] = _closed_loop(
                base,
                payload,
                1,
                block,
                client=args.client,
                procs=1,
                server_pid=proc.pid,
            )
        os.sched_setaffinity(0, cores[0])
        end, calls = time.perf_counter() + block, []
        while time.perf_counter() < end:
            c0 = time.thread_time()
            calls.append(raw_call())
            raw_cpu.append(time.thread_time() - c0)
        os.sched_setaffinity(0, cores[1])
        on_rows.append(got["on"])
        off_rows.append(got["off"])
        raw_s.extend(calls)
        raw_p50 = statistics.median(calls) * 1e3
        diffs.append(got["on"].timing.p50_ms - got["off"].timing.p50_ms)
        diffs_raw.append(got["on"].timing.p50_ms - raw_p50)
    return LoneRows(
        on=_merged(on_rows, args.duration),
        off=_merged(off_rows, args.duration),
        raw=Timing.of(raw_s),
        raw_cpu=Timing.of(raw_cpu),
        paired_ms=statistics.median(diffs),
        paired_raw_ms=statistics.median(diffs_raw),
    )


def concurrency_study(args: argparse.Namespace) -> None:
    """The closed-loop load figures (module docstring, ``--concurrency``)."""
    n = args.concurrency
    root = (args.server_root or ROOT).resolve()
    roots = [args.before.resolve(), root] if args.before is not None else [root]
    cores = sorted(os.sched_getaffinity(0))
    server_core = str(cores[0])
    client_cores = set(cores[1:]) or set(cores)
    with tempfile.TemporaryDirectory(prefix="hpinn-bench-") as tmp:
        work = Path(tmp)
        checkpoint, described = _checkpoint(args.checkpoint, work)
        bodies = _cycles(args.steps, n)
        payload = json.dumps(bodies[0]).encode()
        # the raw model on the server's core, one thread, before the server exists
        os.sched_setaffinity(0, {cores[0]})
        torch.set_num_threads(1)
        predictor = Predictor.from_checkpoint(checkpoint)
        predictor.warmup(steps=args.steps)
        one_case = Case("", "", 1, 0)
        one = Timing.of([_model_seconds(one_case, bodies, predictor) for _ in range(50)])
        batch = Timing.of(
            [_model_seconds(Case("", "", n, 0), bodies, predictor) for _ in range(10)]
        )
        batch_cpu = Timing.of([_model_cpu_seconds(n, bodies, predictor) for _ in range(10)])
        os.sched_setaffinity(0, client_cores)
        env = _settings_env(work / "data", checkpoint) | {"HPINN_TORCH_THREADS": "1"}
        env |= {"OMP_NUM_THREADS": "1"}
        load_before = os.getloadavg()[0]
        rows: list[tuple[Path, str, LoadRow]] = []
        lones: list[tuple[Path, LoneRows]] = []
        for k, server_root in enumerate(roots):
            env_k = env | {"HPINN_DATA_DIR": str(work / f"data-{k}")}
            proc, base = _start_server(env_k, server_root, pin=server_core)
            off = None
            try:
                if args.lone_rounds > 0:
                    env_off = env_k | {"HPINN_DATA_DIR": str(work / f"data-{k}-off")}
                    off = _start_server(env_off | BATCHING_OFF, server_root, pin=server_core)
                    for server in ((proc, base), off):  # connect, load the model
                        _closed_loop(server[1], payload, 1, 1.0, client=args.client)
                    lone = _lone(
                        (proc, base),
                        off,
                        payload,
                        lambda: _model_seconds(one_case, bodies, predictor),
                        args,
                        ({cores[0]}, client_cores),
                    )
                    lones.append((server_root, lone))
                    rows.append((server_root, "on", lone.on))
                    rows.append((server_root, "off", lone.off))
                    off[0].terminate()
                    off[0].wait(timeout=60)
                    off = None
                clients_rows = [n] if args.lone_rounds > 0 else [1, n]
                for clients in clients_rows:
                    row = _closed_loop(
                        base,
                        payload,
                        clients,
                        args.duration,
                        client=args.client,
                        procs=args.client_procs,
                        server_pid=proc.pid,
                    )
                    rows.append((server_root, "on", row))
            finally:
                for p in (proc, off[0] if off is not None else None):
                    if p is not None:
                        p.terminate()
                        p.wait(timeout=60)
        load_after = os.getloadavg()[0]
    raw = n / batch.p50_ms * 1e3
    print(
        f"# bench_api --concurrency {n}  {datetime.now(UTC):%Y-%m-%d %H:%M} UTC  server from "
        f"{' then '.join(map(str, roots))}, pinned to core {server_core} (taskset), 1 torch "
        f"thread; clients on the other cores; {args.duration:g} s per row; checkpoint "
        f"{described} ({predictor.kind})"
    )
    print(f"# 1-min load average before {load_before:.2f}, after {load_after:.2f}")
    print(
        f"# raw model on that core: 1 window p50 {one.p50_ms:.2f} ms; batch {n} p50 "
        f"{batch.p50_ms:.1f} ms = {raw:.0f} windows/s; batch {n} thread CPU p50 "
        f"{batch_cpu.p50_ms:.1f} ms = {batch_cpu.p50_ms / n:.3f} ms CPU / window"
    )
    kind = "prebuilt raw HTTP/1.1 requests" if args.client == "raw" else "httpx.Client"
    print(
        f"# clients: {args.client} ({kind}), "
        f"threads in {args.client_procs} process(es); CPU columns: share of one core used "
        "by the client processes / the server process during the row; batching: on = the "
        "default settings, off = HPINN_BATCH_MAX_WINDOWS=1, HPINN_BATCH_MAX_WAIT_MS=0"
    )
    print(
        "| server | batching | clients | windows/s | of raw batch throughput | p50 ms | p99 ms "
        "| errors | client CPU | server CPU | server CPU ms / window | windows / pass |"
    )
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for server_root, batching, r in rows:
        t = r.timing
        print(
            f"| {server_root} | {batching} | {r.clients} | {r.windows_per_s:.0f} "
            f"| {r.windows_per_s / raw:.0%} | {t.p50_ms:.1f} | {t.p99_ms:.1f} | {r.errors} "
            f"| {r.client_cpu:.0%} | {r.server_cpu:.0%} "
            f"| {r.server_cpu / max(r.windows_per_s, 1e-9) * 1e3:.2f} | {r.pass_windows:.1f} |"
        )
    for server_root, lone in lones:
        print(
            f"# lone client, {server_root}: p50 batching on {lone.on.timing.p50_ms:.2f} ms, off "
            f"{lone.off.timing.p50_ms:.2f} ms, raw one-window model call "
            f"{lone.raw.p50_ms:.2f} ms ({args.lone_rounds} alternating rounds of "
            f"{args.duration / args.lone_rounds:g} s each); what batching adds (on - off, median "
            f"of the rounds' p50 differences) {lone.paired_ms:+.2f} ms; on - raw model "
            f"{lone.paired_raw_ms:+.2f} ms; by CPU: the server's per request on "
            f"{_per_request_ms(lone.on):.2f} ms, off {_per_request_ms(lone.off):.2f} ms, the raw "
            f"call's thread CPU p50 {lone.raw_cpu.p50_ms:.2f} ms: on - raw "
            f"{_per_request_ms(lone.on) - lone.raw_cpu.p50_ms:+.2f} ms"
        )


def _per_request_ms(row: LoadRow) -> float:
    """The server's CPU per answered request (ms)."""
    return row.server_cpu / max(row.windows_per_s, 1e-9) * 1e3


def offset_study(checkpoint: Path, dataset: Path, n_cycles: int = 100) -> None:
    """Print what a window's start offset costs (docs/service.md, "Windows that do not start
    at the cycle's start"): test cycles of ``dataset`` cut to windows from offset k to the
    cycle's end (derivatives given), predicted alone and inside the whole cycle, against the
    clean forces, and the loaded-mass estimate at each window's first sample."""
    from hpinn.data import load_dataset

    predictor = Predictor.from_checkpoint(checkpoint)
    data = load_dataset(dataset)
    ids = data.split.test if data.split is not None else tuple(c.cycle_id for c in data.cycles())
    cycles = [data.cycle(c) for c in ids[:n_cycles]]
    names = ("psi", "r", "depth", "psi_dot", "r_dot", "psi_ddot", "r_ddot")

    def windows(k: int) -> list[WindowInput]:
        return [WindowInput(dt=c.dt, **{n: np.asarray(c[n])[k:] for n in names}) for c in cycles]

    def rms_kn(parts: list[Any]) -> float:
        return float(np.sqrt(np.mean(np.concatenate(parts) ** 2))) / 1e3

    whole = predictor.predict(windows(0))
    print(f"# {checkpoint}, {len(cycles)} test cycles of {dataset}")
    print("| window starts at | hoist RMSE window kN | hoist RMSE same samples in whole cycle kN "
          "| crowd RMSE window / whole kN | loaded mass error at first sample t "
          "| true loaded mass there t |")  # fmt: skip
    print("|---:|---:|---:|---:|---:|---:|")
    dt = cycles[0].dt
    for seconds in (0, 2, 4, 6, 8):
        k = round(seconds / dt)
        part = predictor.predict(windows(k))
        err: dict[str, list[Any]] = {"hw": [], "hf": [], "cw": [], "cf": []}
        mass, true_mass = [], []
        for c, p, w in zip(cycles, part, whole, strict=True):
            hoist, crowd = (
                np.asarray(c["hoist_force_clean"])[k:],
                np.asarray(c["crowd_force_clean"])[k:],
            )
            err["hw"].append(p.hoist_force - hoist)
            err["hf"].append(w.hoist_force[k:] - hoist)
            err["cw"].append(p.crowd_force - crowd)
            err["cf"].append(w.crowd_force[k:] - crowd)
            if p.loaded_mass is not None:
                mass.append(p.loaded_mass[0] - float(np.asarray(c["loaded_mass"])[k]))
            true_mass.append(float(np.asarray(c["loaded_mass"])[k]))
        m = f"{np.mean(mass) / 1e3:+.1f}" if mass else "-"
        print(f"| {seconds} s | {rms_kn(err['hw']):.0f} | {rms_kn(err['hf']):.0f} "
              f"| {rms_kn(err['cw']):.0f} / {rms_kn(err['cf']):.0f} | {m} "
              f"| {np.mean(true_mass) / 1e3:.1f} |")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=None, help="default: shipped/built")
    parser.add_argument("--transport", choices=("asgi", "http", "both"), default="both")
    parser.add_argument("--steps", type=int, default=120, help="samples per window")
    parser.add_argument("--repeats", type=int, default=200, help="single-window requests")
    parser.add_argument("--batch-repeats", type=int, default=20, help="batch requests per size")
    parser.add_argument(
        "--offsets",
        type=Path,
        default=None,
        metavar="DATASET",
        help="instead: the window-offset study of docs/service.md on DATASET's test cycles "
        "(a simulated dataset with clean forces; needs a trained --checkpoint)",
    )
    parser.add_argument(
        "--concurrency",
        type=int,
        default=None,
        metavar="N",
        help="instead: N closed-loop single-window clients (docs/results.md)",
    )
    parser.add_argument("--duration", type=float, default=15.0, help="seconds per load row")
    parser.add_argument(
        "--lone-rounds",
        type=int,
        default=5,
        metavar="R",
        help="--concurrency: the lone client alternates in R rounds between the server with "
        "batching on (default settings) and off (HPINN_BATCH_MAX_WINDOWS=1, "
        "HPINN_BATCH_MAX_WAIT_MS=0) and the raw one-window model call (0: one lone row, "
        "batching on only)",
    )
    parser.add_argument(
        "--client",
        choices=("raw", "httpx"),
        default="raw",
        help="--concurrency clients: prebuilt raw HTTP/1.1 requests on keep-alive sockets "
        "(light: the server, not the clients, is measured) or httpx.Client (as before)",
    )
    parser.add_argument(
        "--client-procs",
        type=int,
        default=1,
        metavar="P",
        help="--concurrency: spread the client threads over P processes",
    )
    parser.add_argument(
        "--server-root",
        type=Path,
        default=None,
        help="checkout the --concurrency server runs from (default: this one)",
    )
    parser.add_argument(
        "--before",
        type=Path,
        default=None,
        metavar="DIR",
        help="also run the server from checkout DIR in the same run (before/after side by "
        "side): --concurrency runs it first; the http transport runs both servers at once, "
        "their requests alternating (asgi runs this checkout only)",
    )
    parser.add_argument(
        "--server-core",
        default=None,
        metavar="CPUS",
        help="latency table: pin the http servers (both with --before) to these CPUs "
        "(taskset -c CPUS), so that before and after share the same core's load",
    )
    args = parser.parse_args()
    if args.concurrency is not None:
        concurrency_study(args)
        return
    if args.offsets is not None:
        if args.checkpoint is None:
            raise SystemExit("--offsets needs a trained --checkpoint")
        offset_study(args.checkpoint, args.offsets)
        return

    big = max(5, args.batch_repeats // 2)
    cases = [
        Case("single window", "/v1/predictions", 1, args.repeats),
        Case("batch 256", "/v1/predictions:batch", 256, args.batch_repeats),
        Case("batch 1024", "/v1/predictions:batch", 1024, big),
        Case("batch 256 arrow", "/v1/predictions:batch", 256, args.batch_repeats, arrow=True),
        Case("batch 1024 arrow", "/v1/predictions:batch", 1024, big, arrow=True),
    ]
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="hpinn-bench-") as tmp:
        work = Path(tmp)
        checkpoint, described = _checkpoint(args.checkpoint, work)
        bodies = _cycles(args.steps, max(c.windows for c in cases))
        predictor = Predictor.from_checkpoint(checkpoint)
        predictor.warmup(steps=args.steps)
        transports = ["asgi", "http"] if args.transport == "both" else [args.transport]
        results: dict[str, list[Row]] = {}
        for transport in transports:
            if transport == "asgi":
                env = _settings_env(work / "data-asgi", checkpoint)
                results["asgi"] = _run_asgi(cases, bodies, env, predictor)
                continue
            servers = [(_settings_env(work / "data-http", checkpoint), ROOT)]
            labels = ["http"]
            if args.before is not None:
                env = _settings_env(work / "data-http-before", checkpoint)
                servers.insert(0, (env, args.before.resolve()))
                labels.insert(0, "http before")
            for label, rows in zip(
                labels, _run_http(cases, bodies, servers, predictor, args.server_core), strict=True
            ):
                results[label] = rows
        load_after = os.getloadavg()[0]

    print(
        f"# bench_api  {datetime.now(UTC):%Y-%m-%d %H:%M} UTC  {platform.machine()}, "
        f"{os.cpu_count()} CPUs, torch {torch.__version__}, {torch.get_num_threads()} threads "
        f"(OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')})"
    )
    print(f"# checkpoint: {described} ({predictor.kind})")
    print(f"# windows: simulated WK-55 cycles of {args.steps} samples, derivatives not sent")
    print(
        f"# 1-min load average before the run {load_before:.2f}, at its end {load_after:.2f} "
        "(other processes share the CPUs: figures are medians of alternating calls)"
    )
    print(
        "| transport | request | windows | service p50 ms | service p99 ms | model p50 ms "
        "| model p99 ms | overhead (p50/p50) | overhead (paired) | overhead (in request) "
        "| overhead (in request, old client) | service windows/s "
        "| model in service p50 ms | handler p50 ms | request MB | response MB |"
    )
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for transport, rows in results.items():
        for row in rows:
            sv, m = row.service, row.model
            paired = "-" if row.paired_ratio is None else f"{row.paired_ratio:.2f}"
            old = "-" if row.old_client_ratio is None else f"{row.old_client_ratio:.2f}"
            print(
                f"| {transport} | {row.case.label} | {row.case.windows} | {sv.p50_ms:.1f} "
                f"| {sv.p99_ms:.1f} | {m.p50_ms:.1f} | {m.p99_ms:.1f} "
                f"| {sv.p50_ms / m.p50_ms:.2f} | {paired} | {row.in_request_ratio:.2f} | {old} "
                f"| {row.case.windows / sv.p50_ms * 1e3:.0f} "
                f"| {row.server_model_ms:.1f} | {row.handler_ms:.1f} "
                f"| {row.request_bytes / 1e6:.2f} "
                f"| {row.response_bytes / 1e6:.2f} |"
            )


if __name__ == "__main__":
    main()

"""Open Inference Protocol v2 (KServe / Triton / Seldon REST) over the service's registry.

The tensors of a model (every registered model has the same signature):

* inputs ``psi`` (rad), ``r`` (m), ``depth`` (m), each ``[B, T]``, and ``dt`` (s) ``[B]``,
  datatype ``FP32`` or ``FP64``;
* outputs ``hoist_force``, ``crowd_force``, ``tangential_resistance``, ``normal_resistance``
  (N), ``loaded_mass`` (kg), ``kinetic_energy``, ``potential_energy`` (J), each ``[B, T]``
  ``FP64`` — the ones the model's kind estimates (an LSTM gives only the two forces).

An inference request is ONE prediction of the ``/v1`` service: the same validation (the
windows' fields are named ``windows[b].psi[t]``), the same execution queue (micro-batching,
chunks, admission control, deadline), the same stored run (endpoint ``batch``; its id is
returned as the response parameter ``prediction_id``) and metrics. Tensors come as JSON
``data`` (flat in row-major order, or nested) or, with the protocol's binary tensor extension
(``Inference-Header-Content-Length``), as raw little-endian bytes after the JSON header;
outputs requested with ``"parameters": {"binary_data": true}`` are returned the same way.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from sqlalchemy.orm import Session

import hpinn
from app.core.errors import InvalidInput
from app.core.settings import Settings
from app.predictions import service as predictions
from app.predictions.schemas import ModelSelector, WindowIn
from app.registry.models import ModelVersion
from app.registry.runtime import ModelCache
from app.registry.service import ModelSelection, resolve_version

__all__ = [
    "INPUTS",
    "OUTPUTS",
    "InferResult",
    "infer",
    "model_metadata",
    "model_ready",
    "resolve",
    "server_metadata",
]

INPUTS = {"psi": 2, "r": 2, "depth": 2, "dt": 1}
"""Input tensor names and their ranks ([B, T] and [B])."""

OUTPUTS = (
    "hoist_force",
    "crowd_force",
    "tangential_resistance",
    "normal_resistance",
    "loaded_mass",
    "kinetic_energy",
    "potential_energy",
)
_DTYPES: dict[str, np.dtype[Any]] = {"FP32": np.dtype("<f4"), "FP64": np.dtype("<f8")}
_FORCES_ONLY = {"lstm"}
"""Kinds that estimate only the two drive forces (no latent loads, no energies)."""


def server_metadata() -> dict[str, Any]:
    """``GET /v2``."""
    return {"name": "hpinn", "version": hpinn.__version__, "extensions": ["binary_tensor_data"]}


def resolve(
    *, session: Session, settings: Settings, name: str, version: str | None
) -> ModelVersion:
    """The version a v2 path names; no version: the default alias (``HPINN_DEFAULT_ALIAS``)."""
    alias = None if version is not None else settings.default_alias
    return resolve_version(
        session=session, selection=ModelSelection(name=name, version=version, alias=alias)
    )


def _outputs_of(kind: str) -> tuple[str, ...]:
    return OUTPUTS[:2] if kind in _FORCES_ONLY else OUTPUTS


def model_metadata(version: ModelVersion) -> dict[str, Any]:
    """``GET /v2/models/{name}[/versions/{version}]``."""
    inputs = [
        {"name": n, "datatype": "FP64", "shape": [-1, -1] if rank == 2 else [-1]}
        for n, rank in INPUTS.items()
    ]
    outputs = [
        {"name": n, "datatype": "FP64", "shape": [-1, -1]} for n in _outputs_of(version.kind)
    ]
    return {
        "name": version.model.name,
        "versions": [version.version],
        "platform": f"hpinn_{version.kind}",
        "inputs": inputs,
        "outputs": outputs,
    }


def model_ready(*, cache: ModelCache, settings: Settings, version: ModelVersion) -> bool:
    """Load (once) and warm the version: ready when it can serve."""
    loaded = cache.for_version(version, settings.data_dir)
    loaded.warm()
    return True


@dataclass(frozen=True)
class InferResult:
    """The response: its JSON header and, with binary outputs, the bytes that follow it."""

    header: dict[str, Any]
    binary: bytes

    def body(self) -> tuple[bytes, int | None]:
        """The body and, when binary tensors follow, the length of the JSON header."""
        head = json.dumps(self.header, separators=(",", ":")).encode()
        if not self.binary:
            return head, None
        return head + self.binary, len(head)


def _parse_body(body: bytes, header_length: str | None) -> tuple[dict[str, Any], bytes]:
    if header_length is not None:
        try:
            n = int(header_length)
        except ValueError:
            n = -1
        if not 0 <= n <= len(body):
            raise InvalidInput(
                "Inference-Header-Content-Length",
                f"Inference-Header-Content-Length {header_length!r} is not a length within the "
                f"body of {len(body)} bytes",
            )
        head, binary = body[:n], body[n:]
    else:
        head, binary = body, b""
    try:
        request = json.loads(head)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InvalidInput("body", f"the request is not JSON: {exc}") from exc
    if not isinstance(request, dict):
        raise InvalidInput("body", "the request must be a JSON object")
    return request, binary


def _tensor(spec: Any, binary: bytes, offset: int) -> tuple[str, npt.NDArray[np.float64], int]:
    """One input tensor as float64 and the offset after its binary data."""
    if not isinstance(spec, dict) or not isinstance(spec.get("name"), str):
        raise InvalidInput("inputs", "every input needs a name, shape, datatype and data")
    name = spec["name"]
    if name not in INPUTS:
        raise InvalidInput(f"inputs.{name}", f"unknown input {name!r}; inputs are {list(INPUTS)}")
    dtype = _DTYPES.get(spec.get("datatype", ""))
    if dtype is None:
        raise InvalidInput(
            f"inputs.{name}.datatype",
            f"input {name} has datatype {spec.get('datatype')!r}; send FP32 or FP64",
        )
    shape = spec.get("shape")
    if (
        not isinstance(shape, list)
        or len(shape) != INPUTS[name]
        or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape)
    ):
        rank = "[B, T]" if INPUTS[name] == 2 else "[B]"
        raise InvalidInput(f"inputs.{name}.shape", f"input {name} must have shape {rank}")
    count = int(np.prod(shape))
    params = spec.get("parameters") or {}
    size = params.get("binary_data_size") if isinstance(params, dict) else None
    if size is not None:
        if not isinstance(size, int) or size != count * dtype.itemsize:
            raise InvalidInput(
                f"inputs.{name}.parameters.binary_data_size",
                f"input {name} of shape {shape} in {spec['datatype']} needs "
                f"{count * dtype.itemsize} bytes, binary_data_size says {size!r}",
            )
        if offset + size > len(binary):
            raise InvalidInput(f"inputs.{name}", f"the binary data of input {name} is cut short")
        arr = np.frombuffer(binary, dtype=dtype, count=count, offset=offset)
        offset += size
    else:
        try:
            arr = np.asarray(spec.get("data"), dtype=dtype)
        except (TypeError, ValueError) as exc:
            raise InvalidInput(f"inputs.{name}.data", f"input {name}: {exc}") from exc
        if arr.size != count:
            raise InvalidInput(
                f"inputs.{name}.data",
                f"input {name} has {arr.size} values, its shape {shape} needs {count}",
            )
    return name, arr.astype(np.float64).reshape(shape), offset


def _windows(request: dict[str, Any], binary: bytes) -> list[WindowIn]:
    specs = request.get("inputs")
    if not isinstance(specs, list):
        raise InvalidInput("inputs", "the request needs a list of inputs")
    tensors: dict[str, npt.NDArray[np.float64]] = {}
    offset = 0
    for spec in specs:
        name, arr, offset = _tensor(spec, binary, offset)
        if name in tensors:
            raise InvalidInput(f"inputs.{name}", f"input {name} is given twice")
        tensors[name] = arr
    missing = [n for n in INPUTS if n not in tensors]
    if missing:
        raise InvalidInput(f"inputs.{missing[0]}", f"missing inputs: {', '.join(missing)}")
    b, t = tensors["psi"].shape
    for name in ("r", "depth"):
        if tensors[name].shape != (b, t):
            raise InvalidInput(
                f"inputs.{name}.shape",
                f"input {name} has shape {list(tensors[name].shape)}, psi has {[b, t]}",
            )
    if tensors["dt"].shape != (b,):
        raise InvalidInput("inputs.dt.shape", f"input dt must have shape [{b}] (one per window)")
    if b == 0:
        raise InvalidInput("inputs.psi.shape", "send at least one window (B ≥ 1)")
    psi, r, depth = (tensors[n].tolist() for n in ("psi", "r", "depth"))
    dt = tensors["dt"].tolist()
    return [WindowIn(psi=psi[i], r=r[i], depth=depth[i], dt=dt[i]) for i in range(b)]


def _requested(request: dict[str, Any], produced: Sequence[str]) -> list[tuple[str, bool]]:
    """(name, binary) of the outputs to return: the requested ones, else all produced."""
    specs = request.get("outputs")
    binary_default = False
    params = request.get("parameters")
    if isinstance(params, dict) and params.get("binary_data_output") is True:
        binary_default = True
    if specs is None:
        return [(n, binary_default) for n in produced]
    if not isinstance(specs, list):
        raise InvalidInput("outputs", "outputs must be a list of {name}")
    out: list[tuple[str, bool]] = []
    for spec in specs:
        name = spec.get("name") if isinstance(spec, dict) else None
        if name not in produced:
            raise InvalidInput(
                "outputs",
                f"output {name!r} is not produced by this model; it gives {list(produced)}",
            )
        p = spec.get("parameters") or {}
        out.append((str(name), bool(p.get("binary_data", binary_default))))
    return out


def infer(
    *,
    session: Session,
    means: predictions.ServiceMeans,
    name: str,
    version: str | None,
    body: bytes,
    header_length: str | None,
    api_key_id: int | None,
    started: float,
) -> tuple[InferResult, predictions.PredictionOutcome]:
    """``POST /v2/models/{name}[/versions/{version}]/infer``: one stored prediction.

    Raises:
        InvalidInput: a malformed request or an invalid window (the router answers 400).
        NotFound: unknown model or version.

    ``means``: the app's cache, queue and settings; with ``defer_store`` the run is left to the
    caller (``app.predictions.router.store``: the group commits of ``app.predictions.writer``),
    as on the /v1 routes; with ``serving`` the model selection goes through the app's cache
    (``app.core.serving``).
    """
    request, binary = _parse_body(body, header_length)
    windows = _windows(request, binary)
    chosen = resolve(session=session, settings=means.settings, name=name, version=version)
    requested = _requested(request, _outputs_of(chosen.kind))
    call = predictions.PredictionCall(
        windows=windows,
        endpoint="batch",
        api_key_id=api_key_id,
        selector=ModelSelector(name=name, version=chosen.version),
        started=started,
    )
    outcome = predictions.predict(call, means, session=session)
    b, t = len(windows), len(windows[0].psi)
    outputs: list[dict[str, Any]] = []
    chunks: list[bytes] = []
    for out_name, as_binary in requested:
        values = [getattr(r, out_name) for r in outcome.results]
        if any(v is None for v in values):
            raise InvalidInput("outputs", f"the model gave no {out_name}")
        arr = np.asarray(values, dtype="<f8").reshape(b, t)
        entry: dict[str, Any] = {"name": out_name, "datatype": "FP64", "shape": [b, t]}
        if as_binary:
            raw = arr.tobytes()
            entry["parameters"] = {"binary_data_size": len(raw)}
            chunks.append(raw)
        else:
            entry["data"] = arr.reshape(-1).tolist()
        outputs.append(entry)
    header: dict[str, Any] = {
        "model_name": outcome.model.name,
        "model_version": outcome.model.version,
        "parameters": {"prediction_id": outcome.run.id},
        "outputs": outputs,
    }
    if isinstance(request.get("id"), str):
        header["id"] = request["id"]
    return InferResult(header=header, binary=b"".join(chunks)), outcome

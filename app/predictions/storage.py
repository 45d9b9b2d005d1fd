"""Storage of prediction runs: the window blob encoding, the rows of a run, the write.

A window is one ``prediction_windows`` row whose ``arrays`` column holds every input, measured
and output array as one safetensors blob of float64 1-D arrays (:func:`encode_arrays`, read
back with :func:`decode_arrays`; no code can run). :func:`store_run` adds the run, its window
rows and its share of the hourly rollup (``app.predictions.rollup``) to the caller's
transaction.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime
from functools import lru_cache
from math import isfinite
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt
import orjson
from safetensors.numpy import load as st_load
from sqlalchemy import insert
from sqlalchemy.orm import Session

from app.core.json_text import StoredJSON
from app.predictions import rollup
from app.predictions.models import PredictionRun, PredictionWindow
from app.predictions.schemas import DriveLimits, ModelRef, WindowResult
from app.predictions.validation import PreparedWindow
from hpinn.inference import WindowPrediction
from hpinn.names import OUTPUT_NAMES

__all__ = [
    "RunRecord",
    "decode_arrays",
    "encode_arrays",
    "encode_window",
    "encode_windows",
    "limits_fragments",
    "limits_value",
    "model_ref",
    "store_run",
    "stored_limits",
    "window_row",
]

FloatArray = npt.NDArray[np.float64]
_MEASURED_PREFIX = "measured_"


def encode_arrays(arrays: dict[str, FloatArray]) -> bytes:
    """1-D float64 arrays as a safetensors blob, byte for byte what ``safetensors.numpy.save``
    writes for them (tensors ordered by name, header padded with spaces to 8 bytes), without
    its per-tensor dtype introspection (~0.1 ms per window, a tenth of a 1024-window batch).
    Read back with :func:`decode_arrays`."""
    chunks: list[bytes] = []
    layout: list[tuple[str, int]] = []
    for name in sorted(arrays):
        data = np.ascontiguousarray(arrays[name], dtype="<f8")
        if data.ndim != 1:
            raise ValueError(f"encode_arrays: {name} must be 1-D, got shape {data.shape}")
        chunks.append(data.tobytes())
        layout.append((name, int(data.shape[0])))
    return _header(tuple(layout)) + b"".join(chunks)


@lru_cache(maxsize=256)
def _header(layout: tuple[tuple[str, int], ...]) -> bytes:
    """The length-prefixed safetensors header of float64 arrays of these names and lengths
    (windows of a batch share it: built once, not once per window)."""
    header: dict[str, dict[str, Any]] = {}
    offset = 0
    for name, n in layout:
        header[name] = {"dtype": "F64", "shape": [n], "data_offsets": [offset, offset + 8 * n]}
        offset += 8 * n
    encoded = json.dumps(header, separators=(",", ":")).encode()
    encoded += b" " * (-len(encoded) % 8)
    return struct.pack("<Q", len(encoded)) + encoded


def decode_arrays(blob: bytes) -> dict[str, FloatArray]:
    """The arrays of a stored window (safetensors; no code can run)."""
    return dict(st_load(blob))


def encode_window(prepared: PreparedWindow, pred: WindowPrediction) -> bytes:
    """The blob of one window: its inputs, the measured forces (``measured_<name>``), the
    outputs (``out_<name>``) and, when asked, the latent intervals (``out_<name>_lower``,
    ``out_<name>_upper``, ``out_interval_level``)."""
    # encode_arrays makes each array contiguous little-endian float64 (one conversion, not two)
    tensors = _window_tensors(prepared, pred)
    for name, iv in (pred.intervals or {}).items():  # calibrated latent intervals, if asked
        tensors[f"out_{name}_lower"] = iv.lower
        tensors[f"out_{name}_upper"] = iv.upper
        tensors["out_interval_level"] = np.array([iv.level], dtype=np.float64)
    return encode_arrays(tensors)


def _window_tensors(prepared: PreparedWindow, pred: WindowPrediction) -> dict[str, Any]:
    """The arrays :func:`encode_window` stores for one window, by stored name (unconverted)."""
    tensors: dict[str, Any] = dict(prepared.arrays)
    for name, arr in prepared.measured.items():
        tensors[_MEASURED_PREFIX + name] = arr
    for name in OUTPUT_NAMES:
        value = getattr(pred, name)
        if value is not None:
            tensors["out_" + name] = value
    return tensors


def encode_windows(
    prepared: Sequence[PreparedWindow], predictions: Sequence[WindowPrediction]
) -> list[bytes | memoryview]:
    """:func:`encode_window` of every window of a pass, the same bytes. When the windows store
    the same arrays of the same length (a batch of one layout, no intervals), the blobs are
    written together: one ``(windows, blob bytes)`` buffer with the shared header in front of
    each row and one strided copy per stored array (a stacked ``(windows, samples)`` column),
    each window's blob then a ``memoryview`` of its row of the buffer (bound as a BLOB as
    bytes are; no copy: ``tobytes`` of each row, a fresh 12-16 KB allocation each, took ~25 ms
    of a 1024-window batch) — instead of a conversion, a ``tobytes`` and a join per array and
    window."""
    pairs = list(zip(prepared, predictions, strict=True))
    if len(pairs) < 2 or any(w.intervals for _, w in pairs):
        return [encode_window(p, w) for p, w in pairs]
    tensors = [_window_tensors(p, w) for p, w in pairs]
    keys = tensors[0].keys()
    if any(t.keys() != keys for t in tensors[1:]):
        return [encode_window(p, w) for p, w in pairs]  # windows store different arrays
    names = sorted(keys)
    columns: list[FloatArray] = []
    for name in names:
        arrays = [t[name] for t in tensors]
        steps = len(arrays[0])
        joined = None
        if all(len(a) == steps for a in arrays):
            try:
                joined = np.concatenate(arrays)
            except ValueError:  # arrays of other dimensions: encode_arrays refuses them
                joined = None
        if joined is None or joined.ndim != 1:  # lengths differ, or not 1-D: one by one
            return [encode_window(p, w) for p, w in pairs]
        columns.append(joined.reshape(len(arrays), steps))  # 1-D arrays of one length
    header = _header(tuple((name, int(c.shape[1])) for name, c in zip(names, columns, strict=True)))
    width = len(header) + sum(8 * int(c.shape[1]) for c in columns)
    buffer = np.empty((len(pairs), width), dtype=np.uint8)
    buffer[:, : len(header)] = np.frombuffer(header, dtype=np.uint8)
    offset = len(header)
    for column in columns:  # each array converted to little-endian float64, as encode_arrays
        size = 8 * int(column.shape[1])
        buffer[:, offset : offset + size].view("<f8")[...] = column
        offset += size
    flat = memoryview(buffer.reshape(-1).data)
    return [flat[i : i + width] for i in range(0, flat.nbytes, width)]


def window_row(
    *,
    run_id: str,
    prepared: PreparedWindow,
    pred: WindowPrediction,
    result: WindowResult,
    warnings: Sequence[str] = (),
    blob: bytes | memoryview | None = None,
) -> dict[str, Any]:
    """The ``prediction_windows`` row of one predicted window (``warnings``: the window's own
    guard messages; the run's configuration warnings are stored with the run; ``blob``: its
    :func:`encode_window`, when already written by :func:`encode_windows`)."""
    residuals = result.residuals
    hoist = residuals.hoist_force if residuals else None
    crowd = residuals.crowd_force if residuals else None
    limits = result.drive_limits
    window = prepared.window
    return {
        "run_id": run_id,
        "position": result.index,
        "shovel_id": window.shovel_id,
        "cycle_id": window.cycle_id,
        "start_index": window.start_index,
        "n_steps": result.steps,
        "dt": prepared.dt,
        "arrays": encode_window(prepared, pred) if blob is None else blob,
        "hoist_rmse": hoist.rmse if hoist else None,
        "hoist_mae": hoist.mae if hoist else None,
        "hoist_r2": hoist.r2 if hoist else None,
        "crowd_rmse": crowd.rmse if crowd else None,
        "crowd_mae": crowd.mae if crowd else None,
        "crowd_r2": crowd.r2 if crowd else None,
        "limits": stored_limits(limits) if limits else None,
        "limit_exceeded": limits.exceeded if limits else None,
        "warnings": list(warnings) or None,
    }


def limits_value(limits: DriveLimits) -> dict[str, Any]:
    """The stored ``limits`` value of a window: ``limits.model_dump()`` of the service's
    records, read from their fields (~1 µs instead of ~10 µs of the serializer per window)."""
    return {
        "exceeded": limits.exceeded,
        "checks": {
            name: {
                "limit": c.limit,
                "peak": c.peak,
                "exceeded": c.exceeded,
                "first_index": c.first_index,
            }
            for name, c in limits.checks.items()
        },
    }


def stored_limits(limits: DriveLimits) -> StoredJSON:
    """The stored ``limits`` value of a window (:func:`limits_value`) with its JSON text
    written once (:class:`~app.core.json_text.StoredJSON`): the text orjson writes for it —
    what the engine's serializer stores, and byte for byte what the response writes for the
    record (``render.dumps``, which is given it: :func:`limits_fragments`) — when every value
    is of its JSON type (booleans, finite ``float`` limits and peaks, ``int`` or None first
    indices); else None, and the serializer writes the value itself."""
    value = limits_value(limits)
    return StoredJSON(value, _limits_text(value))


def _limits_text(value: dict[str, Any]) -> str | None:
    if type(value["exceeded"]) is not bool:
        return None
    for c in value["checks"].values():
        limit, peak, first = c["limit"], c["peak"], c["first_index"]
        if (
            type(limit) is not float
            or type(peak) is not float
            or not (isfinite(limit) and isfinite(peak))
            or type(c["exceeded"]) is not bool
            or (first is not None and type(first) is not int)
        ):
            return None
    return orjson.dumps(value).decode()


def limits_fragments(
    results: Sequence[WindowResult], rows: Sequence[dict[str, Any]]
) -> dict[int, orjson.Fragment]:
    """The JSON text of the windows' drive-limit records written for their rows
    (:func:`stored_limits`), by the record's ``id``: what ``render.dumps(fragments=...)``
    writes for them instead of walking each record."""
    out: dict[int, orjson.Fragment] = {}
    for result, row in zip(results, rows, strict=False):
        stored, limits = row.get("limits"), result.drive_limits
        if limits is not None and type(stored) is StoredJSON and stored.text is not None:
            out[id(limits)] = orjson.Fragment(stored.text)
    return out


@dataclass
class RunRecord:
    """A prediction run's column values before it is stored, one attribute per column of
    :class:`PredictionRun` (``tests/app/test_serving_path.py`` checks they are the same): the
    group commits insert :meth:`columns` as they are, with no ORM object built per request;
    :meth:`orm` gives the row for a session's own insert."""

    id: str
    created_at: datetime
    endpoint: str
    model_version_id: int
    model_name: str
    model_version: str
    model_sha256: str
    model_kind: str
    api_key_id: int | None
    latency_ms: float
    model_ms: float
    n_windows: int
    n_steps: int
    material: dict[str, Any] | None
    limit_exceeded: bool | None
    warnings: list[str] | None
    idempotency_key: str | None
    request_sha256: str | None

    def columns(self) -> dict[str, Any]:
        """The values by column name (a new dict)."""
        return dict(self.__dict__)

    def orm(self) -> PredictionRun:
        """A transient :class:`PredictionRun` of these values."""
        return PredictionRun(**self.__dict__)


def store_run(
    session: Session, *, run: PredictionRun, rows: Sequence[dict[str, Any]]
) -> PredictionRun:
    """Add ``run`` (``created_at`` set), its window rows and its share of the hourly rollup
    to the session's transaction (flushed, not committed)."""
    assert isinstance(run.created_at, datetime), "store_run needs run.created_at"
    session.add(run)
    session.flush()
    # one executemany (not one ORM object and INSERT per window): a 1024-window batch stays fast
    session.execute(insert(PredictionWindow), rows)
    rollup.record(
        session,
        [
            {
                "id": run.id,
                "created_at": run.created_at,
                "model_name": run.model_name,
                "model_version": run.model_version,
                "latency_ms": run.latency_ms,
                "n_windows": run.n_windows,
            }
        ],
        rows,
    )
    return run


class _Served(Protocol):
    """A stored call with the identity of the model version that served it."""

    @property
    def model_name(self) -> str: ...

    @property
    def model_version(self) -> str: ...

    @property
    def model_sha256(self) -> str: ...

    @property
    def model_kind(self) -> str: ...


def model_ref(run: _Served) -> ModelRef:
    """The version that served ``run`` (a prediction run or a stored planner call)."""
    return ModelRef(
        name=run.model_name, version=run.model_version, sha256=run.model_sha256, kind=run.model_kind
    )

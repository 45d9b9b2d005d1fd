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
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt
from safetensors.numpy import load as st_load
from sqlalchemy import insert
from sqlalchemy.orm import Session

from app.predictions import rollup
from app.predictions.models import PredictionRun, PredictionWindow
from app.predictions.schemas import ModelRef, WindowResult
from app.predictions.validation import PreparedWindow
from hpinn.inference import WindowPrediction
from hpinn.names import OUTPUT_NAMES

__all__ = [
    "RunRecord",
    "decode_arrays",
    "encode_arrays",
    "encode_window",
    "model_ref",
    "store_run",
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
    tensors: dict[str, FloatArray] = dict(prepared.arrays)
    for name, arr in prepared.measured.items():
        tensors[_MEASURED_PREFIX + name] = arr
    for name in OUTPUT_NAMES:
        value = getattr(pred, name)
        if value is not None:
            tensors["out_" + name] = value
    for name, iv in (pred.intervals or {}).items():  # calibrated latent intervals, if asked
        tensors[f"out_{name}_lower"] = iv.lower
        tensors[f"out_{name}_upper"] = iv.upper
        tensors["out_interval_level"] = np.array([iv.level], dtype=np.float64)
    return encode_arrays(tensors)


def window_row(
    *,
    run_id: str,
    prepared: PreparedWindow,
    pred: WindowPrediction,
    result: WindowResult,
    warnings: Sequence[str] = (),
) -> dict[str, Any]:
    """The ``prediction_windows`` row of one predicted window (``warnings``: the window's own
    guard messages; the run's configuration warnings are stored with the run)."""
    hoist = result.residuals.hoist_force if result.residuals else None
    crowd = result.residuals.crowd_force if result.residuals else None
    return dict(
        run_id=run_id,
        position=result.index,
        shovel_id=prepared.window.shovel_id,
        cycle_id=prepared.window.cycle_id,
        start_index=prepared.window.start_index,
        n_steps=result.steps,
        dt=prepared.dt,
        arrays=encode_window(prepared, pred),
        hoist_rmse=hoist.rmse if hoist else None,
        hoist_mae=hoist.mae if hoist else None,
        hoist_r2=hoist.r2 if hoist else None,
        crowd_rmse=crowd.rmse if crowd else None,
        crowd_mae=crowd.mae if crowd else None,
        crowd_r2=crowd.r2 if crowd else None,
        limits=result.drive_limits.model_dump() if result.drive_limits else None,
        limit_exceeded=result.drive_limits.exceeded if result.drive_limits else None,
        warnings=list(warnings) or None,
    )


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

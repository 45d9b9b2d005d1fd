"""Data of the dashboard's run page (``/dashboard/runs/{id}``) and its downloads: one window's
plot arrays (rounded), the dipper tip path over the pile, the whole run as JSON or CSV."""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.core.errors import NotFound
from app.predictions.models import PredictionRun, PredictionWindow
from app.predictions.queries import run_windows
from app.predictions.storage import decode_arrays
from app.registry.models import ModelVersion
from hpinn.physics.kinematics import tip_position

__all__ = ["RunDetail", "run_csv", "run_detail", "run_json"]


_PLOTTED = (
    "hoist_force",
    "crowd_force",
    "tangential_resistance",
    "normal_resistance",
    "loaded_mass",
    "kinetic_energy",
    "potential_energy",
)
_LIMIT_CHANNELS = {"hoist_force": "hoist_force", "crowd_force": "crowd_force"}


def _round(values: np.ndarray[Any, Any]) -> list[float | None]:
    return [None if not math.isfinite(v) else float(f"{v:.6g}") for v in values.tolist()]


def _window_plot(row: PredictionWindow, dipper_length: float | None) -> dict[str, Any]:
    """The arrays one window's plots need (rounded to 6 significant digits)."""
    arrays = decode_arrays(row.arrays)
    n = row.n_steps
    t = np.arange(n, dtype=np.float64) * row.dt
    out: dict[str, Any] = {
        "position": row.position,
        "shovel_id": row.shovel_id,
        "cycle_id": row.cycle_id,
        "warnings": row.warnings or [],
        "steps": n,
        "dt": row.dt,
        "t": _round(t),
        "series": {},
        "measured": {},
        "residual": {},
        "limits": {},
        "exceeded": {},
        "tip": None,
        "pile": None,
        "metrics": {
            "hoist_rmse": row.hoist_rmse,
            "hoist_r2": row.hoist_r2,
            "crowd_rmse": row.crowd_rmse,
            "crowd_r2": row.crowd_r2,
        },
    }
    for name in _PLOTTED:
        value = arrays.get(f"out_{name}")
        if value is not None:
            out["series"][name] = _round(value)
    for name in ("hoist_force", "crowd_force"):
        measured = arrays.get(f"measured_{name}")
        predicted = arrays.get(f"out_{name}")
        if measured is not None and predicted is not None:
            out["measured"][name] = _round(measured)
            out["residual"][name] = _round(predicted - measured)
    checks = (row.limits or {}).get("checks", {})
    for name, channel in _LIMIT_CHANNELS.items():
        check = checks.get(name)
        predicted = arrays.get(f"out_{channel}")
        if check is None or predicted is None:
            continue
        limit = float(check["limit"])
        out["limits"][name] = limit
        out["exceeded"][name] = np.flatnonzero(np.abs(predicted) > limit).tolist()
    if dipper_length is not None and "psi" in arrays and "r" in arrays:
        tip = tip_position(
            torch.from_numpy(arrays["psi"]), torch.from_numpy(arrays["r"]), dipper_length
        ).numpy()
        out["tip"] = {"x": _round(tip[:, 0]), "y": _round(tip[:, 1])}
        depth = arrays.get("depth")
        if depth is not None:
            inside = np.flatnonzero(depth > 0)
            if inside.size:
                # depth is measured vertically below the pile surface at the tip's x
                order = inside[np.argsort(tip[inside, 0], kind="stable")]
                out["pile"] = {
                    "x": _round(tip[order, 0]),
                    "y": _round(tip[order, 1] + depth[order]),
                }
    return out


@dataclass(frozen=True)
class RunDetail:
    """A run, its serving version and a page of its windows' plot data."""

    run: PredictionRun
    version: ModelVersion | None
    windows: list[dict[str, Any]]
    window_offset: int
    window_limit: int
    drive_limits: dict[str, Any] = field(default_factory=dict)


def run_detail(
    *, session: Session, run_id: str, window_offset: int = 0, window_limit: int = 8
) -> RunDetail:
    """A run with the plot data of windows ``window_offset`` .. ``+window_limit``; the tip
    path uses the dipper length of the shovel in the serving version's manifest."""
    run, rows = run_windows(
        session=session, run_id=run_id, window_offset=window_offset, window_limit=window_limit
    )
    version = session.get(ModelVersion, run.model_version_id)
    shovel = (version.manifest.get("shovel") or {}) if version is not None else {}
    dipper = shovel.get("dipper_length")
    windows = [_window_plot(r, float(dipper) if dipper is not None else None) for r in rows]
    return RunDetail(
        run=run,
        version=version,
        windows=windows,
        window_offset=window_offset,
        window_limit=window_limit,
    )


def _all_windows(session: Session, run_id: str) -> tuple[PredictionRun, Sequence[PredictionWindow]]:
    run = session.get(PredictionRun, run_id)
    if run is None:
        raise NotFound(f"no prediction with id {run_id!r}")
    rows = session.scalars(
        select(PredictionWindow)
        .where(PredictionWindow.run_id == run_id)
        .order_by(PredictionWindow.position)
    ).all()
    return run, rows


def run_json(*, session: Session, run_id: str) -> str:
    """The whole run (every window, inputs, outputs and measurements) as JSON text."""
    run, rows = _all_windows(session, run_id)
    body = {
        "id": run.id,
        "created_at": run.created_at.isoformat(),
        "endpoint": run.endpoint,
        "model": {
            "name": run.model_name,
            "version": run.model_version,
            "sha256": run.model_sha256,
            "kind": run.model_kind,
        },
        "latency_ms": run.latency_ms,
        "n_windows": run.n_windows,
        "n_steps": run.n_steps,
        "limit_exceeded": run.limit_exceeded,
        "warnings": run.warnings or [],
        "windows": [
            {
                "index": w.position,
                "shovel_id": w.shovel_id,
                "cycle_id": w.cycle_id,
                "start_index": w.start_index,
                "dt": w.dt,
                "drive_limits": w.limits,
                "warnings": w.warnings or [],
                "arrays": {k: v.tolist() for k, v in decode_arrays(w.arrays).items()},
            }
            for w in rows
        ],
    }
    return json.dumps(body)


def run_csv(*, session: Session, run_id: str) -> str:
    """The run as CSV: one line per sample (window, step, t and every stored array)."""
    _run, rows = _all_windows(session, run_id)
    decoded = [(w, decode_arrays(w.arrays)) for w in rows]
    names = sorted({k for _, arrays in decoded for k in arrays})
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(["window", "shovel_id", "cycle_id", "step", "t", *names])
    for w, arrays in decoded:
        for i in range(w.n_steps):
            values = [repr(float(arrays[k][i])) if k in arrays else "" for k in names]
            writer.writerow([w.position, w.shovel_id or "", w.cycle_id or "", i, i * w.dt, *values])
    return buffer.getvalue()

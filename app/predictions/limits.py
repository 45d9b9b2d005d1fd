"""Drive-limit checks of predicted windows against the serving version's shovel: hoist and
crowd force, crowd speed and acceleration, and the hoist rope's pay-out speed."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
import torch

from app.core.serving import ServedVersion
from app.predictions.render import construct, record
from app.predictions.schemas import DriveLimitCheck, DriveLimits
from app.predictions.validation import PreparedWindow
from app.registry.models import ModelVersion
from hpinn.inference import WindowInput, WindowPrediction
from hpinn.physics.config import ConfigError, ShovelConfig
from hpinn.physics.power import rope_payout_speed

__all__ = [
    "drive_limits",
    "drive_limits_all",
    "hoist_speeds",
    "hoist_speeds_of_inputs",
    "serving_shovel",
]

FloatArray = npt.NDArray[np.float64]


def _check(values: FloatArray, limit: float | None) -> DriveLimitCheck | None:
    if limit is None:
        return None
    magnitude = np.abs(values)
    peak = float(magnitude.max())
    first = int(np.argmax(magnitude > limit)) if peak > limit else None
    # the values are this function's own (floats, an int or None): not validated again
    return construct(
        DriveLimitCheck,
        limit=float(limit),
        peak=peak,
        exceeded=first is not None,
        first_index=first,
    )


def hoist_speeds(prepared: Sequence[PreparedWindow], shovel: ShovelConfig) -> list[FloatArray]:
    """Rope pay-out rate d|S − P_b|/dt = −e·(ṙ u + r ψ̇ n) (m/s), P_b = r u (conventions §2), of
    every window, computed in one call on the concatenated samples."""
    return _speeds([p.arrays for p in prepared], shovel)


def hoist_speeds_of_inputs(
    windows: Sequence[WindowInput], shovel: ShovelConfig
) -> list[FloatArray]:
    """:func:`hoist_speeds` of model inputs whose derivatives are complete (the execution
    queue's ``derive``: computed in the model's worker over every window of a pass)."""
    names = ("psi", "r", "psi_dot", "r_dot")
    return _speeds(
        [{n: np.asarray(getattr(w, n), dtype=np.float64) for n in names} for w in windows], shovel
    )


def _speeds(arrays: Sequence[dict[str, FloatArray]], shovel: ShovelConfig) -> list[FloatArray]:
    def flat(name: str) -> torch.Tensor:
        return torch.from_numpy(np.concatenate([a[name] for a in arrays]))

    with torch.no_grad():  # values only (a short pass runs the NumPy twin)
        speed = rope_payout_speed(
            flat("psi"), flat("r"), flat("psi_dot"), flat("r_dot"), shovel.sheave_x, shovel.sheave_y
        ).numpy()
    bounds = np.cumsum([a["psi"].shape[0] for a in arrays])[:-1]
    return np.split(speed, bounds)


def drive_limits(
    pred: WindowPrediction,
    arrays: dict[str, FloatArray],
    shovel: ShovelConfig | None,
    hoist_speed: FloatArray | None,
) -> DriveLimits | None:
    """The drive-limit checks of one window (``None`` without a shovel or any limit)."""
    if shovel is None:
        return None
    candidates: dict[str, DriveLimitCheck | None] = {
        "hoist_force": _check(pred.hoist_force, shovel.hoist_force_max),
        "crowd_force": _check(pred.crowd_force, shovel.crowd_force_max),
        "crowd_speed": _check(arrays["r_dot"], shovel.crowd_speed_max),
        "crowd_accel": _check(arrays["r_ddot"], shovel.crowd_accel_max),
    }
    if shovel.hoist_speed_max is not None and hoist_speed is not None:
        candidates["hoist_speed"] = _check(hoist_speed, shovel.hoist_speed_max)
    checks = {k: v for k, v in candidates.items() if v is not None}
    if not checks:
        return None
    return construct(DriveLimits, exceeded=any(c.exceeded for c in checks.values()), checks=checks)


def drive_limits_all(
    predictions: Sequence[WindowPrediction],
    arrays: Sequence[dict[str, FloatArray]],
    shovel: ShovelConfig | None,
    speeds: Sequence[FloatArray | None],
) -> list[DriveLimits | None]:
    """:func:`drive_limits` of every window of a pass, each check's peaks found by one
    ``np.maximum.reduceat`` over the concatenated samples (instead of an ``abs``, a ``max``
    and a comparison per window and check); the first index past a limit is searched only
    in the windows that pass it."""
    lacking = shovel is not None and shovel.hoist_speed_max is not None
    lacking = lacking and any(s is None for s in speeds)
    if shovel is None or len(predictions) < 2 or lacking:
        return [
            drive_limits(p, a, shovel, s)
            for p, a, s in zip(predictions, arrays, speeds, strict=True)
        ]
    sources: dict[str, tuple[list[FloatArray], float | None]] = {
        "hoist_force": ([p.hoist_force for p in predictions], shovel.hoist_force_max),
        "crowd_force": ([p.crowd_force for p in predictions], shovel.crowd_force_max),
        "crowd_speed": ([a["r_dot"] for a in arrays], shovel.crowd_speed_max),
        "crowd_accel": ([a["r_ddot"] for a in arrays], shovel.crowd_accel_max),
        "hoist_speed": ([s for s in speeds if s is not None], shovel.hoist_speed_max),
    }
    sizes = [len(p.hoist_force) for p in predictions]
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    per_window: list[dict[str, DriveLimitCheck]] = [{} for _ in predictions]
    exceeded = [False] * len(predictions)
    for name, (values, limit) in sources.items():
        if limit is None:
            continue
        limit = float(limit)
        magnitude = np.abs(np.concatenate(values))
        peaks = np.maximum.reduceat(magnitude, starts).tolist()
        for i, peak in enumerate(peaks):
            first = None
            if peak > limit:
                first = int(np.argmax(magnitude[starts[i] : starts[i] + sizes[i]] > limit))
                exceeded[i] = True
            per_window[i][name] = record(  # in DriveLimitCheck's field order
                DriveLimitCheck,
                {"limit": limit, "peak": peak, "exceeded": first is not None, "first_index": first},
            )
    return [
        record(DriveLimits, {"exceeded": flag, "checks": checks}) if checks else None
        for checks, flag in zip(per_window, exceeded, strict=True)
    ]


def serving_shovel(version: ModelVersion | ServedVersion) -> ShovelConfig | None:
    """The shovel of a version's manifest, ``None`` when it has none or it is invalid."""
    try:
        return ShovelConfig.from_dict(version.manifest["shovel"], source="manifest.shovel")
    except (ConfigError, KeyError):
        return None

"""The batch request path (issue 9, seventh round): what a big batch's results, blobs and
rows are built by together gives what building them window by window gives."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from app.predictions.schemas import WindowIn
from app.predictions.storage import (
    decode_arrays,
    encode_window,
    encode_windows,
    limits_value,
)
from app.predictions.validation import PreparedWindow
from hpinn.inference import WindowPrediction
from hpinn.uncertainty import Interval


def _window(
    rng: np.random.Generator, n: int, *, measured: bool = False, extra: bool = False
) -> Any:
    arrays = {name: rng.normal(size=n) for name in ("psi", "r", "depth", "psi_dot", "r_dot")}
    arrays["psi_ddot"] = rng.normal(size=n)
    arrays["r_ddot"] = rng.normal(size=n)
    if extra:
        del arrays["psi_ddot"]
    forces = {"hoist_force": rng.normal(size=n)} if measured else {}
    window = WindowIn.model_construct(psi=arrays["psi"], r=arrays["r"], depth=arrays["depth"])
    prepared = PreparedWindow(arrays=arrays, measured=forces, dt=0.1, window=window)
    pred = WindowPrediction(
        hoist_force=rng.normal(size=n) * 1e6,
        crowd_force=rng.normal(size=n)[::-1],  # not contiguous
        loaded_mass=np.abs(rng.normal(size=n)),
        kinetic_energy=rng.integers(0, 9, size=n),  # integers: stored as float64
    )
    return prepared, pred


@pytest.mark.parametrize(
    "layout",
    ["uniform", "lengths differ", "one window measured", "arrays differ", "all measured"],
)
def test_blobs_written_together_are_the_bytes_of_each_window_alone(layout: str) -> None:
    rng = np.random.default_rng(5)
    windows = []
    for i in range(6):
        n = 120 + (i if layout == "lengths differ" else 0)
        measured = layout == "all measured" or (layout == "one window measured" and i == 3)
        extra = layout == "arrays differ" and i == 2
        windows.append(_window(rng, n, measured=measured, extra=extra))
    prepared = [p for p, _ in windows]
    predictions = [w for _, w in windows]
    together = encode_windows(prepared, predictions)
    assert together == [encode_window(p, w) for p, w in windows]
    decoded = decode_arrays(together[1])
    np.testing.assert_array_equal(decoded["out_crowd_force"], predictions[1].crowd_force)
    assert decoded["out_kinetic_energy"].dtype == np.float64


def test_blobs_with_intervals_are_written_window_by_window() -> None:
    rng = np.random.default_rng(6)
    windows = [_window(rng, 50) for _ in range(3)]
    iv = Interval(level=0.9, lower=np.zeros(50), upper=np.ones(50))
    with_interval = {**windows[1][1].__dict__, "intervals": {"loaded_mass": iv}}
    windows[1] = (windows[1][0], WindowPrediction(**with_interval))
    together = encode_windows([p for p, _ in windows], [w for _, w in windows])
    assert together == [encode_window(p, w) for p, w in windows]
    assert "out_loaded_mass_upper" in decode_arrays(together[1])


def test_stored_limits_are_the_records_model_dump() -> None:
    from app.predictions.limits import drive_limits_all
    from hpinn.physics.config import load_shovel

    shovel = load_shovel("wk55")
    rng = np.random.default_rng(2)
    preds = [
        WindowPrediction(
            hoist_force=rng.uniform(-1.5, 1.5, 40) * (shovel.hoist_force_max or 1.0),
            crowd_force=rng.uniform(-1, 1, 40),
        )
        for _ in range(4)
    ]
    arrays = [{"r_dot": rng.uniform(-1, 1, 40), "r_ddot": rng.uniform(-1, 1, 40)} for _ in range(4)]
    speeds = [rng.uniform(-1, 1, 40) for _ in range(4)]
    limits = drive_limits_all(preds, arrays, shovel, speeds)
    assert all(lim is not None for lim in limits)
    stored = [limits_value(lim) for lim in limits if lim]
    assert stored == [lim.model_dump() for lim in limits if lim]

"""hpinn.physics.bounds: numeric bounds from a shovel, the first violation of a window."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hpinn.physics.bounds import BoundFactors, check_window, window_bounds
from hpinn.physics.config import load_shovel


def _window(n: int = 20) -> dict[str, np.ndarray]:
    s = np.linspace(0.0, 1.0, n)
    return {
        "psi": 0.3 + 0.5 * s,
        "r": 9.5 + 2.0 * s,
        "depth": np.sin(np.pi * s) * 2.0,
        "r_dot": np.full(n, 0.2),
        "psi_dot": np.full(n, 0.05),
    }


def test_bounds_follow_the_shovel_and_the_factors() -> None:
    shovel = load_shovel("wk55")
    b = window_bounds(shovel, BoundFactors(r_max_factor=1.5, speed_factor=2.0))
    assert b.r_max == pytest.approx(1.5 * shovel.handle_length)
    assert b.depth_max == pytest.approx(1.5 * shovel.handle_length + shovel.dipper_length)
    assert b.r_dot_max == pytest.approx(2.0 * 0.76)
    assert b.bail_speed_max == pytest.approx(2.0 * 1.76)
    assert b.psi_max == pytest.approx(math.pi)
    # the prototype (1:7) gets its own, Froude-scaled bounds
    small = window_bounds(load_shovel("prototype"))
    assert small.r_max == pytest.approx(b.r_max / 1.5 * 1.25 / 7, rel=1e-3)


def test_a_plausible_window_passes() -> None:
    assert check_window(_window(), 0.1, window_bounds(load_shovel("wk55"))) is None


@pytest.mark.parametrize(
    ("name", "index", "value", "field"),
    [
        ("r", 3, 1e300, "r"),
        ("r", 2, -1.0, "r"),
        ("psi", 5, -2.0, "psi"),
        ("depth", 7, 1e6, "depth"),
        ("psi_dot", 4, 1e200, "psi_dot"),
        ("r_dot", 1, 100.0, "r_dot"),
        ("psi_dot", 6, math.nan, "psi_dot"),
    ],
)
def test_the_first_value_outside_is_named(name: str, index: int, value: float, field: str) -> None:
    arrays = _window()
    arrays[name][index] = value
    violation = check_window(arrays, 0.1, window_bounds(load_shovel("wk55")))
    assert violation is not None
    assert (violation.field, violation.index) == (field, index)
    assert field in violation.message


def test_dt_and_measured_forces() -> None:
    bounds = window_bounds(load_shovel("wk55"))
    bad_dt = check_window(_window(), 1e-7, bounds)
    assert bad_dt is not None and bad_dt.field == "dt" and bad_dt.index is None
    arrays = {**_window(), "hoist_force": np.full(20, 1e308)}
    force = check_window(arrays, 0.1, bounds)
    assert force is not None and (force.field, force.index) == ("hoist_force", 0)


def test_a_limit_the_shovel_does_not_state_bounds_nothing() -> None:
    from dataclasses import replace

    shovel = replace(load_shovel("wk55"), crowd_speed_max=None)
    arrays = _window()
    arrays["r_dot"][0] = 1e3
    assert check_window(arrays, 0.1, window_bounds(shovel)) is None


@pytest.mark.parametrize(
    "bad",
    [{"speed_factor": 0.0}, {"dt_min": 1.0, "dt_max": 0.5}, {"psi_min_deg": 10, "psi_max_deg": 0}],
)
def test_factors_are_checked(bad: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        BoundFactors(**bad)

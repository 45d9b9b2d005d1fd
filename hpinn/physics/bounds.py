"""Physical bounds of a window's inputs for one shovel: what the machine can possibly do.

A model extrapolates far outside the motions it was trained on; values no shovel can take
(r = 1e300 m, ψ̇ = 1e200 rad/s, a depth of 1000 km) only produce numerical garbage or
failures inside the model (a Cholesky factorisation of the motion fusion that fails, forces
of 1e22 N). :func:`window_bounds` turns a :class:`~hpinn.physics.config.ShovelConfig` and a
set of :class:`BoundFactors` into numeric limits, :func:`check_window` finds the first sample
outside them.

Bounds (symbols of conventions §1-2, SI units):

* handle extension ``0 < r ≤ f_r · L_b`` (m): r is the distance from the crowd-gear axis O to
  the bail point and the handle is L_b long; f_r (default 1.25) allows for idealised geometry;
* handle angle ``ψ_min ≤ ψ ≤ ψ_max`` (rad, from the downward vertical); the defaults
  −90° … 180° cover real machines, whose handles pass the horizontal (ψ = 90°);
* depth of the teeth below the pile surface ``0 ≤ depth ≤ f_d · (f_r · L_b + L_d)`` (m): the
  front end's reach (f_d default 1);
* speeds: ``|ṙ| ≤ k_v · v_crowd,max`` and ``|r ψ̇| ≤ k_v · max(v_hoist,max, v_crowd,max)``
  (m/s; r ψ̇ is the bail point's speed across the handle), k_v default 10;
* accelerations: ``|r̈| ≤ k_a · a_crowd,max`` and
  ``|r ψ̈| ≤ k_a · max(a_hoist,max, a_crowd,max)`` (m/s²), k_a default 100 (derivatives of
  noisy positions are large);
* measured forces: ``|F_hoist| ≤ k_F · F_hoist,max``, ``|F_crowd| ≤ k_F · F_crowd,max`` (N),
  k_F default 10;
* sampling interval ``dt_min ≤ dt ≤ dt_max`` (s), default 1e-4 … 10 s.

A limit the shovel does not state (drive limits are optional) bounds nothing; every value must
be finite in any case.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from hpinn.physics.config import ShovelConfig

__all__ = ["BoundFactors", "BoundViolation", "WindowBounds", "check_window", "window_bounds"]

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class BoundFactors:
    """Configuration of the bounds (module docstring); every field has a generous default.

    Attributes:
        r_max_factor: f_r, r_max = f_r · handle_length (> 0).
        psi_min_deg: ψ_min (degrees from the downward vertical).
        psi_max_deg: ψ_max (degrees), > ψ_min.
        depth_factor: f_d, depth_max = f_d · (r_max + dipper_length) (> 0).
        speed_factor: k_v, multiple of the speed limits (> 0).
        accel_factor: k_a, multiple of the acceleration limits (> 0).
        force_factor: k_F, multiple of the force limits for measured forces (> 0).
        dt_min: smallest sampling interval (s, > 0).
        dt_max: largest sampling interval (s, > dt_min).
    """

    r_max_factor: float = 1.25
    psi_min_deg: float = -90.0
    psi_max_deg: float = 180.0
    depth_factor: float = 1.0
    speed_factor: float = 10.0
    accel_factor: float = 100.0
    force_factor: float = 10.0
    dt_min: float = 1e-4
    dt_max: float = 10.0

    def __post_init__(self) -> None:
        for name in ("r_max_factor", "depth_factor", "speed_factor", "accel_factor"):
            _positive(name, getattr(self, name))
        _positive("force_factor", self.force_factor)
        _positive("dt_min", self.dt_min)
        if not math.isfinite(self.dt_max) or self.dt_max <= self.dt_min:
            raise ValueError(f"BoundFactors: dt_max must exceed dt_min, got {self.dt_max!r}")
        for name in ("psi_min_deg", "psi_max_deg"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"BoundFactors: {name} must be finite")
        if self.psi_max_deg <= self.psi_min_deg:
            raise ValueError("BoundFactors: psi_max_deg must exceed psi_min_deg")


def _positive(name: str, value: float) -> None:
    if isinstance(value, bool) or not math.isfinite(value) or value <= 0:
        raise ValueError(f"BoundFactors: {name} must be a finite number > 0, got {value!r}")


@dataclass(frozen=True)
class WindowBounds:
    """Numeric limits for one shovel (SI units); ``None`` bounds nothing."""

    r_max: float
    psi_min: float
    psi_max: float
    depth_max: float
    r_dot_max: float | None
    bail_speed_max: float | None
    r_ddot_max: float | None
    bail_accel_max: float | None
    hoist_force_max: float | None
    crowd_force_max: float | None
    dt_min: float
    dt_max: float


def _times(factor: float, *limits: float | None) -> float | None:
    given = [x for x in limits if x is not None]
    return factor * max(given) if given else None


def window_bounds(shovel: ShovelConfig, factors: BoundFactors | None = None) -> WindowBounds:
    """The numeric bounds of ``shovel`` under ``factors`` (module docstring)."""
    f = factors or BoundFactors()
    r_max = f.r_max_factor * shovel.handle_length
    return WindowBounds(
        r_max=r_max,
        psi_min=math.radians(f.psi_min_deg),
        psi_max=math.radians(f.psi_max_deg),
        depth_max=f.depth_factor * (r_max + shovel.dipper_length),
        r_dot_max=_times(f.speed_factor, shovel.crowd_speed_max),
        bail_speed_max=_times(f.speed_factor, shovel.hoist_speed_max, shovel.crowd_speed_max),
        r_ddot_max=_times(f.accel_factor, shovel.crowd_accel_max),
        bail_accel_max=_times(f.accel_factor, shovel.hoist_accel_max, shovel.crowd_accel_max),
        hoist_force_max=_times(f.force_factor, shovel.hoist_force_max),
        crowd_force_max=_times(f.force_factor, shovel.crowd_force_max),
        dt_min=f.dt_min,
        dt_max=f.dt_max,
    )


@dataclass(frozen=True)
class BoundViolation:
    """The first value outside the bounds: ``field`` (e.g. ``"psi_dot"``), the sample
    ``index`` (None for ``dt``), the ``value`` and a sentence saying which bound it breaks."""

    field: str
    index: int | None
    value: float
    message: str


def _first(
    name: str, values: FloatArray, low: float, high: float, what: str, unit: str
) -> BoundViolation | None:
    finite = np.isfinite(values)
    bad = np.flatnonzero(~finite | (values < low) | (values > high))
    if not bad.size:
        return None
    i = int(bad[0])
    return BoundViolation(
        field=name,
        index=i,
        value=float(values[i]),
        message=f"{name}[{i}] = {values[i]:.6g} {unit} lies outside {what} "
        f"[{low:.6g}, {high:.6g}] {unit}",
    )


def check_window(
    arrays: Mapping[str, FloatArray], dt: float, bounds: WindowBounds
) -> BoundViolation | None:
    """The first value of a window outside ``bounds``, or None when all lie inside.

    Args:
        arrays: 1-D float64 arrays by name: ``psi`` (rad), ``r`` (m), ``depth`` (m) and any of
            ``psi_dot``, ``r_dot`` (rad/s, m/s), ``psi_ddot``, ``r_ddot`` (rad/s², m/s²),
            ``hoist_force``, ``crowd_force`` (N); absent names are not checked.
        dt: sampling interval (s).
        bounds: from :func:`window_bounds`.
    """
    if not (math.isfinite(dt) and bounds.dt_min <= dt <= bounds.dt_max):
        return BoundViolation(
            field="dt",
            index=None,
            value=float(dt),
            message=f"dt = {dt:.6g} s lies outside the accepted sampling intervals "
            f"[{bounds.dt_min:.6g}, {bounds.dt_max:.6g}] s",
        )
    tiny = np.finfo(np.float64).tiny
    checks: list[tuple[str, FloatArray, float, float, str, str]] = [
        ("r", arrays["r"], tiny, bounds.r_max, "the handle's travel", "m"),
        ("psi", arrays["psi"], bounds.psi_min, bounds.psi_max, "the handle's range", "rad"),
        ("depth", arrays["depth"], 0.0, bounds.depth_max, "the front end's reach", "m"),
    ]
    for violation in (_first(*c) for c in checks):
        if violation is not None:
            return violation
    r = arrays["r"]
    inf = math.inf
    scaled: list[tuple[str, float | None, bool, str, str]] = [
        ("r_dot", bounds.r_dot_max, False, "the crowd speed bound", "m/s"),
        ("psi_dot", bounds.bail_speed_max, True, "the bail speed bound (r·ψ̇)", "m/s"),
        ("r_ddot", bounds.r_ddot_max, False, "the crowd acceleration bound", "m/s²"),
        ("psi_ddot", bounds.bail_accel_max, True, "the bail acceleration bound (r·ψ̈)", "m/s²"),
        ("hoist_force", bounds.hoist_force_max, False, "the hoist force bound", "N"),
        ("crowd_force", bounds.crowd_force_max, False, "the crowd force bound", "N"),
    ]
    for name, limit, times_r, what, unit in scaled:
        values = arrays.get(name)
        if values is None:
            continue
        with np.errstate(over="ignore", invalid="ignore"):
            physical = values * r if times_r else values
        high = inf if limit is None else limit
        violation = _first(name, physical, -high, high, what, unit)
        if violation is not None:
            i = violation.index
            assert i is not None
            message = violation.message
            if times_r:
                message = (
                    f"{name}[{i}] = {values[i]:.6g} gives r·{name} = {physical[i]:.6g} {unit}, "
                    f"outside {what} [{-high:.6g}, {high:.6g}] {unit}"
                )
            return BoundViolation(field=name, index=i, value=float(values[i]), message=message)
    return None

"""Validation of prediction windows: the one place a window is checked before a model runs.

:func:`prepare_window` checks one window and returns its float64 arrays (a 422 naming the
field and sample index otherwise):

* lengths: at least 3 samples (all four derivatives given) or as many as the library's
  central-difference stencil needs for the derivatives it must compute; at most
  ``HPINN_MAX_WINDOW_STEPS``; every array as long as ``psi``;
* sampling: ``dt`` or uniform ``t``;
* physical bounds of the serving model's shovel (:mod:`hpinn.physics.bounds`): r within the
  handle's travel, ψ within its range of motion, depth within the reach, speeds,
  accelerations and measured forces within documented multiples of the drive limits, dt
  within ``HPINN_BOUNDS_DT_MIN_S`` … ``HPINN_BOUNDS_DT_MAX_S``. The factors are settings
  (``HPINN_BOUNDS_*``, docs/service.md "Input bounds").

Given derivatives are checked against the bounds; derivatives the service computes from ψ and
r are not (they are bounded by the positions and dt).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import numpy.typing as npt

from app.core.errors import InvalidInput
from app.core.settings import Settings
from app.predictions.schemas import WindowIn
from hpinn.physics.bounds import BoundFactors, WindowBounds, check_window, window_bounds
from hpinn.physics.config import ShovelConfig
from hpinn.physics.differentiate import stencil_table

__all__ = [
    "MIN_STEPS_WITH_DERIVATIVES",
    "PreparedWindow",
    "bound_factors",
    "bounds_for",
    "min_steps",
    "prepare_window",
    "prepare_windows",
]

FloatArray = npt.NDArray[np.float64]
ARRAY_FIELDS = ("psi", "r", "depth", "psi_dot", "r_dot", "psi_ddot", "r_ddot")
_FIRST = ("psi_dot", "r_dot")
_SECOND = ("psi_ddot", "r_ddot")
_UNIFORM_RTOL = 1e-3
MIN_STEPS_WITH_DERIVATIVES = 3
"""Fewest samples of a window that carries all four derivatives."""


@dataclass(frozen=True)
class PreparedWindow:
    """A checked window: ``arrays`` holds psi, r, depth and the given derivatives (the
    missing ones are filled in later), ``measured`` the measured forces."""

    arrays: dict[str, FloatArray]
    measured: dict[str, FloatArray]
    dt: float
    window: WindowIn


def bound_factors(settings: Settings) -> BoundFactors:
    """The bound factors configured by the ``HPINN_BOUNDS_*`` settings."""
    return BoundFactors(
        r_max_factor=settings.bounds_r_max_factor,
        psi_min_deg=settings.bounds_psi_min_deg,
        psi_max_deg=settings.bounds_psi_max_deg,
        depth_factor=settings.bounds_depth_factor,
        speed_factor=settings.bounds_speed_factor,
        accel_factor=settings.bounds_accel_factor,
        force_factor=settings.bounds_force_factor,
        dt_min=settings.bounds_dt_min_s,
        dt_max=settings.bounds_dt_max_s,
    )


def bounds_for(shovel: ShovelConfig, settings: Settings) -> WindowBounds:
    """The numeric bounds for windows served by a model of ``shovel``."""
    return window_bounds(shovel, bound_factors(settings))


@lru_cache(maxsize=4)
def _stencil_width(order: int) -> int:
    """Samples of the widest stencil of derivative ``order`` (a constant: computed once)."""
    return int(stencil_table(order).shape[1])


def min_steps(window: WindowIn) -> int:
    """Fewest samples ``window`` may have: 3 when it carries every derivative, else the width
    of the widest central-difference stencil it needs (:func:`stencil_table`)."""
    need = MIN_STEPS_WITH_DERIVATIVES
    if any(getattr(window, name) is None for name in _FIRST):
        need = max(need, _stencil_width(1))
    if any(getattr(window, name) is None for name in _SECOND):
        need = max(need, _stencil_width(2))
    return need


def _sampling_interval(window: WindowIn, *, prefix: str) -> float:
    if window.dt is not None and window.t is not None:
        raise InvalidInput(f"{prefix}t", "give dt or t, not both")
    if window.dt is not None:
        return float(window.dt)
    if window.t is None:
        raise InvalidInput(f"{prefix}dt", "give the sampling interval dt (s) or times t")
    t = np.asarray(window.t, dtype=np.float64)
    with np.errstate(over="ignore", invalid="ignore"):
        steps = np.diff(t)
    if not np.all(np.isfinite(steps)):
        i = int(np.flatnonzero(~np.isfinite(steps))[0]) + 1
        raise InvalidInput(f"{prefix}t[{i}]", "t must be finite sample times (s)")
    if np.any(steps <= 0):
        i = int(np.flatnonzero(steps <= 0)[0]) + 1
        raise InvalidInput(f"{prefix}t[{i}]", "t must increase strictly")
    dt = float(steps.mean())
    worst = int(np.argmax(np.abs(steps - dt)))
    if abs(steps[worst] - dt) > _UNIFORM_RTOL * dt:
        raise InvalidInput(
            f"{prefix}t[{worst + 1}]",
            f"t must be uniformly sampled (within {_UNIFORM_RTOL:.0e} relative); step "
            f"{worst + 1} is {steps[worst]:.6g} s against a mean of {dt:.6g} s",
        )
    return dt


def prepare_window(
    window: WindowIn, *, prefix: str, settings: Settings, bounds: WindowBounds | None
) -> PreparedWindow:
    """Check one window (module docstring) and return its arrays.

    Args:
        window: the request's window.
        prefix: field prefix of the window in the request (``""`` or ``"windows[3]."``).
        settings: the service settings (window length limit).
        bounds: the serving model's bounds, or None when its manifest carries no usable shovel
            (then only finiteness, r > 0, |ψ| ≤ π and depth ≥ 0 are checked).

    Raises:
        InvalidInput: naming the field and sample, e.g. ``windows[2].psi_dot[17]``.
    """
    arrays, measured = _collect(window, prefix=prefix, settings=settings)
    _check_geometry(arrays, prefix=prefix)
    dt = _sampling_interval(window, prefix=prefix)
    if bounds is not None:
        violation = check_window({**arrays, **measured}, dt, bounds)
        if violation is not None:
            index = f"[{violation.index}]" if violation.index is not None else ""
            raise InvalidInput(
                f"{prefix}{violation.field}{index}",
                f"{violation.message} for this model's shovel ({bounds_note(violation.field)})",
            )
    return PreparedWindow(arrays=arrays, measured=measured, dt=dt, window=window)


def prepare_windows(
    windows: Sequence[WindowIn], *, batch: bool, settings: Settings, bounds: WindowBounds | None
) -> list[PreparedWindow]:
    """:func:`prepare_window` of every window of a request (``batch``: fields prefixed
    ``windows[i].``), with the sample checks — geometry and bounds — made in one numpy pass
    over the concatenated samples of all windows instead of ~15 small passes per window
    (every check is elementwise, so the concatenation passes exactly when each window
    does). Only when that pass finds a bad value (or windows differ in the arrays they
    send) are the windows checked one by one, so a refusal names the same first window,
    field and sample as :func:`prepare_window` in order would."""

    def prefix(i: int) -> str:
        return f"windows[{i}]." if batch else ""

    def one_by_one() -> list[PreparedWindow]:
        return [
            prepare_window(w, prefix=prefix(i), settings=settings, bounds=bounds)
            for i, w in enumerate(windows)
        ]

    if len(windows) < 2:
        return one_by_one()
    uniform = _collect_uniform(windows, settings)
    if uniform is not None:
        collected, dts = uniform
    else:
        try:
            collected = [
                _collect(w, prefix=prefix(i), settings=settings) for i, w in enumerate(windows)
            ]
            dts = [_sampling_interval(w, prefix=prefix(i)) for i, w in enumerate(windows)]
        except InvalidInput:  # the first refusal in window order (a sample check may be first)
            return one_by_one()
    names = {(*a, *m) for a, m in collected}
    if len(names) != 1 or not _samples_pass(collected, dts, bounds):
        return one_by_one()
    return [
        PreparedWindow(arrays=a, measured=m, dt=dt, window=w)
        for (a, m), dt, w in zip(collected, dts, windows, strict=True)
    ]


_SAMPLED = (*ARRAY_FIELDS, "hoist_force", "crowd_force", "t")


def _collect_uniform(
    windows: Sequence[WindowIn], settings: Settings
) -> tuple[list[tuple[dict[str, FloatArray], dict[str, FloatArray]]], list[float]] | None:
    """What :func:`_collect` and :func:`_sampling_interval` give for every window, for a batch
    whose windows all send the same arrays and ``dt`` (not ``t``) and pass the length checks:
    one tight loop over the windows' field values, the fields to read and the fewest samples
    found once from the first window. None when any window differs or fails a check (the
    caller then checks them one by one, naming the first refusal)."""
    first = windows[0].__dict__
    if first.get("dt") is None:
        return None
    given = tuple(name for name in _SAMPLED if first.get(name) is not None)
    absent = tuple(name for name in _SAMPLED if name not in given)
    inputs = tuple(name for name in given if name in ARRAY_FIELDS)
    measured = tuple(name for name in given if name not in ARRAY_FIELDS)
    if "t" in given:
        return None
    need, most = min_steps(windows[0]), settings.max_window_steps
    collected: list[tuple[dict[str, FloatArray], dict[str, FloatArray]]] = []
    dts: list[float] = []
    asarray, fromiter, f64 = np.asarray, np.fromiter, np.float64
    for window in windows:
        values = window.__dict__
        dt = values.get("dt")
        psi = values.get("psi")
        if dt is None or psi is None or any(values.get(name) is not None for name in absent):
            return None
        n = len(psi)
        if n < need or n > most:
            return None
        arrays: dict[str, FloatArray] = {}
        for name in inputs:
            value = values.get(name)
            if value is None or len(value) != n:
                return None
            # a list of the parsed numbers: np.fromiter, ~20 % faster than np.asarray
            arrays[name] = fromiter(value, f64, n) if type(value) is list else asarray(value, f64)
        forces: dict[str, FloatArray] = {}
        for name in measured:
            value = values.get(name)
            if value is None or len(value) != n:
                return None
            forces[name] = asarray(value, dtype=f64)
        collected.append((arrays, forces))
        dts.append(float(dt))
    return collected, dts


def _samples_pass(
    collected: Sequence[tuple[dict[str, FloatArray], dict[str, FloatArray]]],
    dts: Sequence[float],
    bounds: WindowBounds | None,
) -> bool:
    """Whether every sample of every window passes :func:`_check_geometry` and, with
    ``bounds``, :func:`hpinn.physics.bounds.check_window` (one pass over the concatenation)."""
    first_arrays, first_measured = collected[0]
    joined = {
        name: np.concatenate([(a if name in first_arrays else m)[name] for a, m in collected])
        for name in (*first_arrays, *first_measured)
    }
    with np.errstate(invalid="ignore"):
        if (
            (joined["r"] <= 0).any()
            or (np.abs(joined["psi"]) > np.pi).any()
            or (joined["depth"] < 0).any()
        ):
            return False
    if bounds is None:
        return True
    if not all(math.isfinite(dt) and bounds.dt_min <= dt <= bounds.dt_max for dt in dts):
        return False
    return check_window(joined, dts[0], bounds) is None


def _collect(
    window: WindowIn, *, prefix: str, settings: Settings
) -> tuple[dict[str, FloatArray], dict[str, FloatArray]]:
    """A window's length checks and its float64 arrays: (model inputs, measured forces)."""
    n = len(window.psi)
    need = min_steps(window)
    if n < need:
        detail = f"a window needs at least {need} samples, got {n}"
        if need > MIN_STEPS_WITH_DERIVATIVES:
            detail += (
                f" (the derivatives it lacks are computed by central differences over {need} "
                f"samples; send psi_dot, r_dot, psi_ddot and r_ddot for windows of "
                f"{MIN_STEPS_WITH_DERIVATIVES} samples)"
            )
        raise InvalidInput(f"{prefix}psi", detail)
    if n > settings.max_window_steps:
        raise InvalidInput(
            f"{prefix}psi",
            f"a window holds at most {settings.max_window_steps} samples "
            f"(HPINN_MAX_WINDOW_STEPS), got {n}",
        )
    arrays: dict[str, FloatArray] = {}
    measured: dict[str, FloatArray] = {}
    for name in (*ARRAY_FIELDS, "hoist_force", "crowd_force", "t"):
        value = getattr(window, name)
        if value is None:
            continue
        if len(value) != n:
            raise InvalidInput(
                f"{prefix}{name}",
                f"{name} has {len(value)} samples but psi has {n}; every array of a window "
                "must have the same length",
            )
        arr = np.asarray(value, dtype=np.float64)
        if name in ("hoist_force", "crowd_force"):
            measured[name] = arr
        elif name != "t":
            arrays[name] = arr
    return arrays, measured


def bounds_note(field: str) -> str:
    """Which setting widens the bound that ``field`` broke."""
    settings = {
        "r": "HPINN_BOUNDS_R_MAX_FACTOR",
        "psi": "HPINN_BOUNDS_PSI_MIN_DEG / HPINN_BOUNDS_PSI_MAX_DEG; psi is in rad",
        "depth": "HPINN_BOUNDS_DEPTH_FACTOR",
        "r_dot": "HPINN_BOUNDS_SPEED_FACTOR",
        "psi_dot": "HPINN_BOUNDS_SPEED_FACTOR",
        "r_ddot": "HPINN_BOUNDS_ACCEL_FACTOR",
        "psi_ddot": "HPINN_BOUNDS_ACCEL_FACTOR",
        "hoist_force": "HPINN_BOUNDS_FORCE_FACTOR",
        "crowd_force": "HPINN_BOUNDS_FORCE_FACTOR",
        "dt": "HPINN_BOUNDS_DT_MIN_S / HPINN_BOUNDS_DT_MAX_S",
    }
    return f"check the units; the bound is set by {settings.get(field, 'HPINN_BOUNDS_*')}"


def _check_geometry(arrays: dict[str, FloatArray], *, prefix: str) -> None:
    """Refuse configurations no shovel can take, whatever its size: r ≤ 0 (r is a distance
    from the crowd-gear axis O, conventions §1), |ψ| > π (ψ is an angle from the downward vertical
    in radians; a larger value is almost always degrees sent by mistake) and depth < 0."""
    r = arrays["r"]
    bad = np.flatnonzero(r <= 0)
    if bad.size:
        i = int(bad[0])
        raise InvalidInput(
            f"{prefix}r[{i}]",
            f"r[{i}] = {r[i]} m: the handle extension is the distance from the crowd-gear axis "
            "to the handle/dipper joint and must be > 0",
        )
    psi = arrays["psi"]
    bad = np.flatnonzero(np.abs(psi) > np.pi)
    if bad.size:
        i = int(bad[0])
        raise InvalidInput(
            f"{prefix}psi[{i}]",
            f"psi[{i}] = {psi[i]} rad lies outside [-π, π]: psi is the handle angle from the "
            "downward vertical in radians (convert degrees with × π/180)",
        )
    depth = arrays["depth"]
    negative = np.flatnonzero(depth < 0)
    if negative.size:
        i = int(negative[0])
        raise InvalidInput(
            f"{prefix}depth[{i}]",
            f"depth[{i}] = {depth[i]} m is negative; depth is measured below the "
            "pile surface and is 0 out of the pile",
        )

"""Feasibility of simulated cycles: workspace, path and the shovel's drive limits.

A candidate cycle is kept only if, at every sample:

* ``workspace``: the handle extension r lies in ``SceneConfig.extension_range`` × L_b;
* ``path``: the tip never moves back toward the machine (ẋ ≥ −0.002 √(g R)) and never goes
  below the floor (y ≥ y_f − 0.002 R); both tolerances are Froude-scaled (R = L_b + L_d);
* ``rope_angle``: the hoist rope keeps a lever on the handle, |sin ϑ| ≥ 0.05 (ϑ the rope
  angle of Eq. 17; at 0 the hoist force is undefined);
* ``slack_rope``: the hoist force is ≥ 0 (a rope cannot push);
* ``hoist_force``, ``crowd_force``: |F_r| ≤ ``hoist_force_max``, |F_h| ≤ ``crowd_force_max``
  (the crowd limit holds for crowding and retracting alike);
* ``hoist_speed``, ``hoist_accel``: the rope speed |ℓ̇| and acceleration |ℓ̈|, ℓ = |S − P_b|
  the rope length from the sheave to the bail point, within ``hoist_speed_max`` and
  ``hoist_accel_max``;
* ``crowd_speed``, ``crowd_accel``: |ṙ| and |r̈| within ``crowd_speed_max`` and
  ``crowd_accel_max``.

A drive limit that the shovel configuration leaves as None is not checked. The rope and handle
speeds are motion quantities of the trajectory: the motors must deliver them, so they are
limits of the same standing as the forces.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final

import torch
from torch import Tensor

from hpinn.physics.config import ShovelConfig
from hpinn.simulate.scene import SceneConfig, reach

__all__ = ["CHECKS", "DRIVE_QUANTITIES", "DriveReport", "check_cycles"]

#: Names of the checks, in report order.
CHECKS: Final = (
    "workspace",
    "path",
    "rope_angle",
    "slack_rope",
    "hoist_force",
    "crowd_force",
    "hoist_speed",
    "crowd_speed",
    "hoist_accel",
    "crowd_accel",
)
#: Drive quantities whose peaks are reported: name -> (ShovelConfig limit attribute, unit).
DRIVE_QUANTITIES: Final = {
    "hoist_force": ("hoist_force_max", "N"),
    "crowd_force": ("crowd_force_max", "N"),
    "hoist_speed": ("hoist_speed_max", "m/s"),
    "crowd_speed": ("crowd_speed_max", "m/s"),
    "hoist_accel": ("hoist_accel_max", "m/s^2"),
    "crowd_accel": ("crowd_accel_max", "m/s^2"),
}
MIN_SIN_ROPE_ANGLE: Final = 0.05


@dataclass(frozen=True)
class DriveReport:
    """Per-candidate outcome of the checks.

    Attributes:
        failed: ``(N, len(CHECKS))`` bool, True where candidate i failed check j.
        peaks: ``(N, len(DRIVE_QUANTITIES))`` float64, the candidate's peak |value| of each
            drive quantity (NaN where not computable).
        limits: the shovel's limit of each drive quantity (None when not set).
    """

    failed: Tensor
    peaks: Tensor
    limits: tuple[float | None, ...]

    @property
    def candidates(self) -> int:
        return int(self.failed.shape[0])

    @property
    def feasible(self) -> Tensor:
        """``(N,)`` bool: candidates that passed every check."""
        return ~self.failed.any(dim=1)

    def rejections(self) -> dict[str, int]:
        """Number of candidates that failed each check (a candidate may fail several)."""
        counts = self.failed.sum(dim=0).tolist()
        return {name: int(c) for name, c in zip(CHECKS, counts, strict=True)}

    def describe_rejections(self) -> str:
        total = max(self.candidates, 1)
        parts = [f"{k} {v} ({100.0 * v / total:.1f} %)" for k, v in self.rejections().items() if v]
        return ", ".join(parts) if parts else "none"

    def peak_values(self) -> dict[str, float]:
        """Peak |value| of each drive quantity over the feasible candidates (NaN if none)."""
        keep = self.peaks[self.feasible]
        out: dict[str, float] = {}
        for j, name in enumerate(DRIVE_QUANTITIES):
            out[name] = float(keep[:, j].max()) if keep.shape[0] else math.nan
        return out

    def limit_values(self) -> dict[str, float | None]:
        return dict(zip(DRIVE_QUANTITIES, self.limits, strict=True))

    def restricted(self, upto: int) -> DriveReport:
        """The report of the first ``upto`` candidates only."""
        return DriveReport(self.failed[:upto], self.peaks[:upto], self.limits)

    @classmethod
    def merge(cls, reports: Sequence[DriveReport]) -> DriveReport:
        if not reports:
            raise ValueError("DriveReport.merge needs at least one report")
        return cls(
            torch.cat([r.failed for r in reports]),
            torch.cat([r.peaks for r in reports]),
            reports[0].limits,
        )


def check_cycles(
    *,
    shovel: ShovelConfig,
    scene: SceneConfig,
    x: Tensor,
    x_dot: Tensor,
    y: Tensor,
    floor_y: float,
    r: Tensor,
    sin_rope_angle: Tensor,
    hoist_force: Tensor,
    crowd_force: Tensor,
    hoist_speed: Tensor,
    crowd_speed: Tensor,
    hoist_accel: Tensor,
    crowd_accel: Tensor,
    geometry_ok: Tensor,
) -> tuple[Tensor, DriveReport]:
    """Run every check of the module docstring on a block of candidates.

    All series are ``(B, T)`` in SI units (``x``, ``y`` the tip position in m, ``x_dot`` its
    horizontal speed in m/s, ``r`` in m, forces in N, speeds in m/s, accelerations in m/s²);
    ``geometry_ok`` (``(B,)``) marks candidates whose forces could be computed (NaN
    elsewhere).

    Returns:
        ``(feasible (B,) bool, DriveReport)``.
    """
    del x  # the path check needs only the horizontal speed
    length = reach(shovel)
    low, high = scene.extension_range
    workspace = ((r < low * shovel.handle_length) | (r > high * shovel.handle_length)).any(1)
    creep = 0.002 * math.sqrt(shovel.gravity * length)
    path = (x_dot < -creep).any(1) | (y < floor_y - 0.002 * length).any(1)
    rope = (sin_rope_angle.abs() < MIN_SIN_ROPE_ANGLE).any(1) | ~geometry_ok
    slack = (hoist_force < 0).any(1) | ~geometry_ok
    series = {
        "hoist_force": hoist_force,
        "crowd_force": crowd_force,
        "hoist_speed": hoist_speed,
        "crowd_speed": crowd_speed,
        "hoist_accel": hoist_accel,
        "crowd_accel": crowd_accel,
    }
    peaks = torch.stack([v.abs().amax(dim=1) for v in series.values()], dim=1)
    limits: list[float | None] = []
    over: list[Tensor] = []
    for j, (attribute, _) in enumerate(DRIVE_QUANTITIES.values()):
        limit = getattr(shovel, attribute)
        limits.append(limit)
        if limit is None:
            over.append(torch.zeros_like(workspace))
        else:
            over.append(~(peaks[:, j] <= limit))  # NaN peaks count as violations
    failed = torch.stack([workspace, path, rope, slack, *over], dim=1)
    report = DriveReport(failed=failed, peaks=peaks, limits=tuple(limits))
    return report.feasible, report

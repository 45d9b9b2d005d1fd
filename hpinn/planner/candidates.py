"""Candidate trajectories: what a candidate is, and its checks before scoring.

A candidate is joint space (ψ, r) or tip space (teeth positions, inverted with
:func:`hpinn.physics.kinematics.joints_from_tip`); :func:`prepare` checks it (finite 1-D arrays
of equal length ≥ 3, a finite dt > 0, |ψ| ≤ π, r > 0; a tip within reach) and returns its
joints, or raises :class:`CandidateError` naming the candidate, the field and the step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import torch

from hpinn.inference import MIN_WINDOW_STEPS
from hpinn.physics.config import ShovelConfig
from hpinn.physics.kinematics import joints_from_tip
from hpinn.planner.arrays import ArrayError, FloatArray, finite_1d

__all__ = ["Candidate", "CandidateError", "Prepared", "prepare"]


class CandidateError(ValueError):
    """A candidate is unusable: ``index`` (position in the list), ``id``, ``field`` (``"psi"``,
    ``"tip_x"``, ...) and ``step`` (sample index, or None for the whole field)."""

    def __init__(
        self, message: str, *, index: int, candidate_id: str, field: str, step: int | None = None
    ) -> None:
        super().__init__(f"candidate {index} (id {candidate_id!r}): {message}")
        self.index = index
        self.candidate_id = candidate_id
        self.field = field
        self.step = step
        self.detail = message


@dataclass(frozen=True)
class Candidate:
    """One candidate trajectory, uniformly sampled at ``dt`` (s).

    Give either joint space ``psi`` (rad) and ``r`` (m), or tip space ``tip_x``, ``tip_y`` (m,
    teeth position in the frame of O); 1-D arrays of equal length ≥ 3.
    """

    id: str
    dt: float
    psi: npt.ArrayLike | None = None
    r: npt.ArrayLike | None = None
    tip_x: npt.ArrayLike | None = None
    tip_y: npt.ArrayLike | None = None


@dataclass(frozen=True)
class Prepared:
    id: str
    dt: float
    psi: FloatArray
    r: FloatArray


def _array(value: npt.ArrayLike, *, index: int, cid: str, field: str) -> FloatArray:
    try:
        return finite_1d(value, field)
    except ArrayError as exc:
        raise CandidateError(
            str(exc), index=index, candidate_id=cid, field=field, step=exc.step
        ) from exc


def prepare(c: Candidate, index: int, shovel: ShovelConfig) -> Prepared:
    cid = c.id
    if isinstance(c.dt, bool) or not isinstance(c.dt, int | float) or not math.isfinite(c.dt):
        raise CandidateError(
            f"dt must be a finite number of seconds > 0, got {c.dt!r}",
            index=index,
            candidate_id=cid,
            field="dt",
        )
    if c.dt <= 0:
        raise CandidateError(
            f"dt must be > 0 s, got {c.dt}", index=index, candidate_id=cid, field="dt"
        )
    joint = c.psi is not None or c.r is not None
    tip = c.tip_x is not None or c.tip_y is not None
    if joint == tip:
        raise CandidateError(
            "give either psi and r (joint space) or tip_x and tip_y (tip space)",
            index=index,
            candidate_id=cid,
            field="psi" if joint else "tip_x",
        )
    names = ("psi", "r") if joint else ("tip_x", "tip_y")
    arrays: list[FloatArray] = []
    for name in names:
        value = getattr(c, name)
        if value is None:
            other = names[1 - names.index(name)]
            raise CandidateError(
                f"{name} is missing: {other} needs it", index=index, candidate_id=cid, field=name
            )
        arrays.append(_array(value, index=index, cid=cid, field=name))
    a, b = arrays
    if b.shape[0] != a.shape[0]:
        raise CandidateError(
            f"{names[1]} has {b.shape[0]} samples but {names[0]} has {a.shape[0]}; the arrays "
            "of a candidate must have the same length",
            index=index,
            candidate_id=cid,
            field=names[1],
        )
    if a.shape[0] < MIN_WINDOW_STEPS:
        raise CandidateError(
            f"{names[0]} has {a.shape[0]} samples; a candidate needs at least "
            f"{MIN_WINDOW_STEPS} (central differences)",
            index=index,
            candidate_id=cid,
            field=names[0],
        )
    if joint:
        psi, r = a, b
        bad = np.flatnonzero(np.abs(psi) > math.pi)
        if bad.size:
            i = int(bad[0])
            raise CandidateError(
                f"psi[{i}] = {psi[i]} rad lies outside [-π, π]: psi is the handle angle from the "
                "downward vertical in radians",
                index=index,
                candidate_id=cid,
                field="psi",
                step=i,
            )
        bad = np.flatnonzero(r <= 0)
        if bad.size:
            i = int(bad[0])
            raise CandidateError(
                f"r[{i}] = {r[i]} m: the handle extension must be > 0",
                index=index,
                candidate_id=cid,
                field="r",
                step=i,
            )
        return Prepared(id=cid, dt=float(c.dt), psi=psi, r=r)
    joints = joints_from_tip(torch.from_numpy(a), torch.from_numpy(b), shovel.dipper_length)
    psi, r = joints.psi.numpy(), joints.r.numpy()
    out = np.flatnonzero((r <= 0) | (r >= shovel.handle_length))
    if out.size:
        i = int(out[0])
        raise CandidateError(
            f"tip ({a[i]:.4g}, {b[i]:.4g}) m at step {i} is out of reach of shovel "
            f"{shovel.name!r}: it needs a handle extension r = {r[i]:.4g} m, and r must lie in "
            f"(0, {shovel.handle_length:g}) m (the handle, of length L_b, must pass through its "
            "saddle at O)",
            index=index,
            candidate_id=cid,
            field="tip_x",
            step=i,
        )
    return Prepared(id=cid, dt=float(c.dt), psi=psi, r=r)

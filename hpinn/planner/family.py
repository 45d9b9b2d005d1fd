"""The optimiser's trajectory family: the paper's Eq. 16, seven bounded parameters.

The tip path is a pair of sixth-order polynomials of normalised time τ = t/T ∈ [0, 1] fitted by
:func:`hpinn.simulate.trajectory.fit_sextic` — start at the toe B at rest with zero
acceleration, end at C with velocity v_C and zero acceleration, pass a via point M at τ = ½.
Each parameter is a logistic map of an unconstrained θ_k into its box (so every iterate lies in
the family and the end region):

* C = (x, y) inside the end region ``[x_min, x_max] × [y_min, y_max]``;
* M = chord(½) + (δ, −s)·|C − B|, δ ∈ [−0.15, 0.15] the via point's shift along x, s ∈
  [0, 0.25] its sag below the chord B–C (how deep the cut bows into the pile);
* v_C = e·(|C − B| / T)·(cos α, sin α), e ∈ [0, 1], α ∈ [0, π/2] (leave the bank upward);
* T ∈ [min_duration, max_duration] (s): the time law is uniform sampling with N fixed samples,
  Δt = T / (N − 1), so the duration is a continuous parameter.

:class:`OptimizeProblem` holds the start, the end region and the constraints;
:func:`random_candidates` draws members uniformly in the boxes (the acceptance's baseline).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from hpinn.physics.config import ShovelConfig
from hpinn.physics.kinematics import joints_from_tip
from hpinn.planner.candidates import Candidate
from hpinn.simulate.trajectory import fit_sextic

__all__ = [
    "PARAMETERS",
    "OptimizeProblem",
    "ProblemError",
    "family_paths",
    "parameter_values",
    "pool_theta",
    "random_candidates",
    "to_candidates",
]

#: The family's parameters, in θ order.
PARAMETERS = ("end_x", "end_y", "via_shift", "via_sag", "exit_speed", "exit_angle", "duration")
_VIA_TIME = 0.5
_VIA_SHIFT = (-0.15, 0.15)
_VIA_SAG = (0.0, 0.25)
_EXIT_SPEED = (0.0, 1.0)
_EXIT_ANGLE = (0.0, 0.5 * math.pi)


class ProblemError(ValueError):
    """An unusable optimisation problem; ``field`` names the request field."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field


@dataclass(frozen=True)
class OptimizeProblem:
    """Start (tip at the toe, m), end region (m), constraints (kg, s) and samples N."""

    start: tuple[float, float]
    end_x: tuple[float, float]
    end_y: tuple[float, float]
    min_payload: float
    max_duration: float
    min_duration: float
    steps: int = 121

    def check(self, shovel: ShovelConfig) -> None:
        """Raise :class:`ProblemError` naming the field of an inconsistent problem."""
        values = (*self.start, *self.end_x, *self.end_y, self.min_payload, self.max_duration)
        if not all(math.isfinite(v) for v in values):
            raise ProblemError("constraints", "every number must be finite")
        if not self.end_x[0] <= self.end_x[1]:
            raise ProblemError("end.x_max", "x_max must be >= x_min")
        if not self.end_y[0] <= self.end_y[1]:
            raise ProblemError("end.y_max", "y_max must be >= y_min")
        if not 0 < self.min_duration <= self.max_duration:
            raise ProblemError(
                "constraints.min_duration", "need 0 < min_duration <= max_duration (s)"
            )
        if self.steps < 11:
            raise ProblemError("steps", "a trajectory needs at least 11 samples")
        if self.min_payload < 0:
            raise ProblemError("constraints.min_payload", "must be >= 0 kg")
        r = math.hypot(*self.start) - shovel.dipper_length
        if not 0 < r < shovel.handle_length:
            raise ProblemError(
                "start.x",
                f"the start tip ({self.start[0]:g}, {self.start[1]:g}) m is out of reach: it "
                f"needs r = {r:.4g} m, outside (0, {shovel.handle_length:g}) m",
            )


def _box(problem: OptimizeProblem) -> tuple[Tensor, Tensor]:
    low = [
        problem.end_x[0],
        problem.end_y[0],
        _VIA_SHIFT[0],
        _VIA_SAG[0],
        _EXIT_SPEED[0],
        _EXIT_ANGLE[0],
        problem.min_duration,
    ]
    high = [
        problem.end_x[1],
        problem.end_y[1],
        _VIA_SHIFT[1],
        _VIA_SAG[1],
        _EXIT_SPEED[1],
        _EXIT_ANGLE[1],
        problem.max_duration,
    ]
    return torch.tensor(low, dtype=torch.float64), torch.tensor(high, dtype=torch.float64)


def parameter_values(theta: Tensor, problem: OptimizeProblem) -> Tensor:
    """Parameter values (B, 7) in their boxes from unconstrained θ (B, 7)."""
    low, high = _box(problem)
    return low + (high - low) * torch.sigmoid(theta)


def family_paths(values: Tensor, problem: OptimizeProblem) -> tuple[Tensor, Tensor, Tensor]:
    """Tip paths of parameter values ``(B, 7)``: x, y (m) ``(B, N)`` and Δt (s) ``(B,)``."""
    n = values.shape[0]
    start = torch.tensor(problem.start, dtype=values.dtype).expand(n, 2)
    end = values[:, 0:2]
    chord = end - start
    length = torch.linalg.vector_norm(chord, dim=-1, keepdim=True)
    mid = start + _VIA_TIME * chord
    via = mid + length * torch.stack([values[:, 2], -values[:, 3]], dim=-1)
    duration = values[:, 6]
    angle = values[:, 5]
    # fit_sextic in τ (duration 1): the end-velocity condition p′(1) = T v_C = e |C − B| (cos, sin)
    exit_tau = values[:, 4:5] * length * torch.stack([torch.cos(angle), torch.sin(angle)], dim=-1)
    path = fit_sextic(
        start,
        end,
        exit_tau,
        via,
        torch.full((n,), _VIA_TIME, dtype=values.dtype),
        1.0,
    )
    tau = torch.linspace(0.0, 1.0, problem.steps, dtype=values.dtype).expand(n, -1)
    p = path.position(tau)
    return p[..., 0], p[..., 1], duration / (problem.steps - 1)


def to_candidates(
    values: Tensor, problem: OptimizeProblem, shovel: ShovelConfig, prefix: str
) -> list[Candidate]:
    with torch.no_grad():
        x, y, dt = family_paths(values, problem)
        joints = joints_from_tip(x, y, shovel.dipper_length)
    return [
        Candidate(
            id=f"{prefix}{i}",
            dt=float(dt[i]),
            psi=joints.psi[i].numpy().copy(),
            r=joints.r[i].numpy().copy(),
        )
        for i in range(values.shape[0])
    ]


def random_candidates(
    problem: OptimizeProblem,
    n: int,
    shovel: ShovelConfig,
    *,
    seed: int = 0,
    prefix: str = "random-",
) -> list[Candidate]:
    """``n`` random members of the family (parameters uniform in their boxes), joint space.

    Joint space so that a member whose handle leaves (0, L_b) is scored as a ``reach``
    violation rather than refused.
    """
    gen = torch.Generator().manual_seed(seed)
    low, high = _box(problem)
    values = low + (high - low) * torch.rand(
        (n, len(PARAMETERS)), generator=gen, dtype=torch.float64
    )
    return to_candidates(values, problem, shovel, prefix)


def pool_theta(n: int, seed: int) -> Tensor:
    """θ of :func:`random_candidates`' members (the logit of their uniform draws)."""
    gen = torch.Generator().manual_seed(seed)
    u = torch.rand((n, len(PARAMETERS)), generator=gen, dtype=torch.float64)
    u = u.clamp(1e-6, 1 - 1e-6)
    return torch.log(u / (1 - u))

"""Score candidate dig trajectories against a pile surface with a loaded load model.

For each candidate (joint space ψ, r, or tip space: teeth positions inverted with
:func:`hpinn.physics.kinematics.joints_from_tip`):

1. tip position p = (r + L_d) u(ψ) (:func:`hpinn.physics.kinematics.tip_position`) and dig depth
   d = max(0, y_s(x_tip) − y_tip) on the given surface (conventions §1);
2. missing derivatives ψ̇, ṙ, ψ̈, r̈ by the library's central differences
   (:func:`hpinn.inference.complete_derivatives`, as the service and the dataset files);
3. ONE batched forward pass of the model (:meth:`hpinn.inference.Predictor.predict`, the call
   behind ``POST /v1/predictions:batch``): hoist and crowd forces, latent resistances, loaded
   mass;
4. the rope motion ℓ, ℓ̇, ℓ̈ (:func:`hpinn.physics.power.rope_motion`), motor powers
   P_hoist = F_r·(−ℓ̇), P_crowd = F_h·ṙ, energy E = ∫ max(0, P_hoist + P_crowd) dt and net energy
   (:func:`hpinn.physics.power.cycle_energy`, trapezoidal rule);
5. payload m_t(t_end) (kg, the model's loaded mass at the last step), fill = payload / (γ V_cap),
   energy per tonne E / (payload / 1000 kg) (J/t), peaks, duration (T − 1)·Δt;
6. violations of every drive limit the shovel configuration sets (|F_r|, |F_h|, rope speed
   |ℓ̇| and acceleration |ℓ̈|, handle speed |ṙ| and acceleration |r̈|), a slack rope (F_r < 0),
   a handle outside its saddle (r outside (0, L_b)), and a trajectory that never enters the pile;
7. the ranking: feasible candidates first by the objective (ascending), then the infeasible
   ones by the objective; candidates without a value (no payload) last within their group.

Nothing here assumes a trajectory family, a cycle duration or a particular shovel.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Final, Literal, get_args

import numpy as np
import numpy.typing as npt
import torch

from hpinn.inference import WindowInput, WindowPrediction, complete_derivatives
from hpinn.physics.config import MaterialConfig, ShovelConfig
from hpinn.physics.kinematics import tip_position, tip_velocity
from hpinn.physics.loading import loaded_mass as swept_loaded_mass
from hpinn.physics.power import crowd_power, cycle_energy, hoist_power, rope_motion
from hpinn.planner.arrays import FloatArray
from hpinn.planner.candidates import Candidate, CandidateError, prepare
from hpinn.planner.surface import Surface, dig_depth

__all__ = [
    "OBJECTIVES",
    "SERIES",
    "VIOLATION_KINDS",
    "Candidate",
    "CandidateError",
    "CandidateScore",
    "Objective",
    "PredictFn",
    "ScoreResult",
    "Violation",
    "objective_value",
    "rank",
    "score_candidates",
]

Objective = Literal["energy_per_tonne", "energy", "duration", "peak_hoist_force"]
OBJECTIVES: Final[tuple[str, ...]] = get_args(Objective)
PredictFn = Callable[[Sequence[WindowInput]], list[WindowPrediction]]

#: Violation kinds, in report order: the drive quantity -> the ShovelConfig limit attribute.
_DRIVE_LIMITS: Final = {
    "hoist_force": "hoist_force_max",
    "crowd_force": "crowd_force_max",
    "hoist_speed": "hoist_speed_max",
    "crowd_speed": "crowd_speed_max",
    "hoist_accel": "hoist_accel_max",
    "crowd_accel": "crowd_accel_max",
}
VIOLATION_KINDS: Final[tuple[str, ...]] = (
    *_DRIVE_LIMITS,
    "slack_rope",
    "reach",
    "never_enters_pile",
)
#: Per-step series of a scored candidate (``CandidateScore.series``).
SERIES: Final[tuple[str, ...]] = (
    "depth",
    "hoist_force",
    "crowd_force",
    "tangential_resistance",
    "normal_resistance",
    "loaded_mass",
    "hoist_power",
    "crowd_power",
)


@dataclass(frozen=True)
class Violation:
    """A broken limit: ``kind`` (one of VIOLATION_KINDS), the first offending step, the
    candidate's worst value of the quantity (SI units; |·| for drive limits, the lowest hoist
    force for ``slack_rope``, the extreme r for ``reach``, the deepest depth for
    ``never_enters_pile``) and the limit."""

    kind: str
    first_step: int
    value: float
    limit: float


@dataclass(frozen=True)
class CandidateScore:
    """Scalars of one scored candidate (SI units) and its per-step series.

    ``energy_per_tonne`` is None when the payload is not positive. ``series`` maps each name of
    SERIES (and ``psi``, ``r``, ``tip_x``, ``tip_y``) to a ``(T,)`` array; the latent ones
    are None for a model that does not estimate them.
    """

    id: str
    feasible: bool
    violations: tuple[Violation, ...]
    payload: float
    fill: float
    energy: float
    net_energy: float
    energy_per_tonne: float | None
    peak_hoist_force: float
    peak_crowd_force: float
    duration: float
    series: dict[str, FloatArray | None]

    def array(self, name: str) -> FloatArray:
        """The series ``name`` (KeyError when absent or not estimated by the model)."""
        value = self.series.get(name)
        if value is None:
            raise KeyError(f"candidate {self.id!r} has no series {name!r}")
        return value


@dataclass(frozen=True)
class ScoreResult:
    """Scored candidates (input order) and the ranking (candidate ids, best first)."""

    candidates: list[CandidateScore]
    ranking: list[str]
    objective: str


def _pad(parts: Sequence[FloatArray], steps: int) -> FloatArray:
    """Stack 1-D arrays into ``(B, steps)``, end padding repeating each last value."""
    out = np.empty((len(parts), steps), dtype=np.float64)
    for i, p in enumerate(parts):
        out[i, : p.shape[0]] = p
        out[i, p.shape[0] :] = p[-1]
    return out


def _first_over(flags: FloatArray | npt.NDArray[np.bool_]) -> npt.NDArray[np.int64]:
    """Index of the first True per row (meaningful where the row has one)."""
    return np.asarray(np.argmax(flags, axis=1), dtype=np.int64)


def objective_value(score: CandidateScore, objective: str) -> float | None:
    """The value of ``objective`` for ``score`` (lower is better; None when undefined)."""
    if objective == "energy_per_tonne":
        return score.energy_per_tonne
    if objective == "energy":
        return score.energy
    if objective == "duration":
        return score.duration
    if objective == "peak_hoist_force":
        return score.peak_hoist_force
    raise ValueError(f"unknown objective {objective!r}; choose one of {', '.join(OBJECTIVES)}")


def rank(scores: Sequence[CandidateScore], objective: str) -> list[str]:
    """Candidate ids: feasible first by the objective, then infeasible by the objective
    (ascending; undefined values last within each group; ties keep the input order)."""

    def key(i: int) -> tuple[bool, bool, float, int]:
        value = objective_value(scores[i], objective)
        return (not scores[i].feasible, value is None, value if value is not None else 0.0, i)

    return [scores[i].id for i in sorted(range(len(scores)), key=key)]


def score_candidates(
    predict: PredictFn,
    candidates: Sequence[Candidate],
    surface: Surface,
    *,
    shovel: ShovelConfig,
    material: MaterialConfig,
    objective: str = "energy_per_tonne",
) -> ScoreResult:
    """Score and rank ``candidates`` on ``surface`` (module docstring).

    Args:
        predict: the batched forward pass, e.g. ``Predictor.predict`` (one call for all).
        candidates: the candidates (ids should be unique; the ranking lists ids).
        surface: the pile surface in the digging plane.
        shovel: the model's shovel (geometry, drive limits).
        material: the model's material (density for the fill, and the swept-volume payload of
            a model without a loaded-mass estimate).
        objective: one of OBJECTIVES.

    Raises:
        CandidateError: an unusable candidate (index, id, field, step).
        ValueError: an unknown objective.
    """
    if objective not in OBJECTIVES:
        raise ValueError(f"unknown objective {objective!r}; choose one of {', '.join(OBJECTIVES)}")
    prepared = [prepare(c, i, shovel) for i, c in enumerate(candidates)]
    if not prepared:
        return ScoreResult(candidates=[], ranking=[], objective=objective)
    lengths = np.array([p.psi.shape[0] for p in prepared])
    steps = int(lengths.max())
    mask = np.arange(steps)[None, :] < lengths[:, None]
    dts = np.array([p.dt for p in prepared])
    psi = torch.from_numpy(_pad([p.psi for p in prepared], steps))
    r = torch.from_numpy(_pad([p.r for p in prepared], steps))
    tip = tip_position(psi, r, shovel.dipper_length)
    depth = dig_depth(surface, tip[..., 0], tip[..., 1]).numpy()
    filled = complete_derivatives(
        [{"psi": p.psi, "r": p.r} for p in prepared], [p.dt for p in prepared]
    )
    windows = [
        WindowInput(
            psi=p.psi,
            r=p.r,
            depth=depth[i, : lengths[i]],
            dt=p.dt,
            psi_dot=f["psi_dot"],
            r_dot=f["r_dot"],
            psi_ddot=f["psi_ddot"],
            r_ddot=f["r_ddot"],
        )
        for i, (p, f) in enumerate(zip(prepared, filled, strict=True))
    ]
    predictions = predict(windows)

    def padded(name: str) -> FloatArray:
        return _pad([f[name] for f in filled], steps)

    psi_d, r_d, psi_dd, r_dd = (padded(n) for n in ("psi_dot", "r_dot", "psi_ddot", "r_ddot"))
    hoist = _pad([p.hoist_force for p in predictions], steps)
    crowd = _pad([p.crowd_force for p in predictions], steps)
    rope = rope_motion(
        psi,
        r,
        torch.from_numpy(psi_d),
        torch.from_numpy(r_d),
        torch.from_numpy(psi_dd),
        torch.from_numpy(r_dd),
        shovel.sheave_x,
        shovel.sheave_y,
    )
    p_hoist = hoist_power(torch.from_numpy(hoist), rope.speed)
    p_crowd = crowd_power(torch.from_numpy(crowd), torch.from_numpy(r_d))
    mask_t = torch.from_numpy(mask)
    energies = cycle_energy(p_hoist + p_crowd, torch.from_numpy(dts), mask_t)
    energy, net = energies.energy.numpy(), energies.net_energy.numpy()

    masses: list[FloatArray | None] = [p.loaded_mass for p in predictions]
    if any(m is None for m in masses):  # a model without a loaded-mass estimate (lstm)
        speed = np.linalg.norm(
            _tip_velocity(psi.numpy(), r.numpy(), psi_d, r_d, shovel.dipper_length), axis=-1
        )
        for i, m in enumerate(masses):
            if m is None:
                n = int(lengths[i])
                est = swept_loaded_mass(
                    torch.from_numpy(depth[i, :n]),
                    torch.from_numpy(speed[i, :n]),
                    float(dts[i]),
                    width=shovel.dipper_width,
                    density=material.density,
                    capacity=shovel.dipper_capacity,
                )
                masses[i] = est.mass.numpy()
    payload = np.array([float(m[-1]) for m in masses if m is not None])
    capacity_mass = material.density * shovel.dipper_capacity

    quantities: dict[str, FloatArray] = {
        "hoist_force": np.abs(hoist),
        "crowd_force": np.abs(crowd),
        "hoist_speed": np.abs(rope.speed.numpy()),
        "crowd_speed": np.abs(r_d),
        "hoist_accel": np.abs(rope.accel.numpy()),
        "crowd_accel": np.abs(r_dd),
    }
    found: list[list[Violation]] = [[] for _ in prepared]
    for kind, attribute in _DRIVE_LIMITS.items():
        limit = getattr(shovel, attribute)
        if limit is None:
            continue
        values = np.where(mask, quantities[kind], 0.0)
        over = values > limit
        rows = np.flatnonzero(over.any(axis=1))
        first = _first_over(over)
        peak = values.max(axis=1)
        for row in rows.tolist():
            found[row].append(Violation(kind, int(first[row]), float(peak[row]), float(limit)))
    slack = (hoist < 0) & mask
    low = np.where(mask, hoist, np.inf).min(axis=1)
    slack_first = _first_over(slack)
    for row in np.flatnonzero(slack.any(axis=1)).tolist():
        found[row].append(Violation("slack_rope", int(slack_first[row]), float(low[row]), 0.0))
    r_np = r.numpy()
    outside = ((r_np <= 0) | (r_np >= shovel.handle_length)) & mask
    outside_first = _first_over(outside)
    for row in np.flatnonzero(outside.any(axis=1)).tolist():
        j = int(outside_first[row])
        found[row].append(Violation("reach", j, float(r_np[row, j]), float(shovel.handle_length)))
    deepest = np.where(mask, depth, 0.0).max(axis=1)
    for row in np.flatnonzero(deepest <= 0.0).tolist():
        found[row].append(Violation("never_enters_pile", 0, float(deepest[row]), 0.0))

    peak_hoist = np.where(mask, np.abs(hoist), 0.0).max(axis=1)
    peak_crowd = np.where(mask, np.abs(crowd), 0.0).max(axis=1)
    scores: list[CandidateScore] = []
    p_h, p_c = p_hoist.numpy(), p_crowd.numpy()
    tip_np = tip.numpy()
    for i, (p, pred) in enumerate(zip(prepared, predictions, strict=True)):
        n = int(lengths[i])
        m = masses[i]
        assert m is not None
        series: dict[str, FloatArray | None] = {
            "psi": p.psi,
            "r": p.r,
            "tip_x": tip_np[i, :n, 0].copy(),
            "tip_y": tip_np[i, :n, 1].copy(),
            "depth": depth[i, :n].copy(),
            "hoist_force": pred.hoist_force,
            "crowd_force": pred.crowd_force,
            "tangential_resistance": pred.tangential_resistance,
            "normal_resistance": pred.normal_resistance,
            "loaded_mass": m,
            "hoist_power": p_h[i, :n].copy(),
            "crowd_power": p_c[i, :n].copy(),
        }
        mass = float(payload[i])
        scores.append(
            CandidateScore(
                id=p.id,
                feasible=not found[i],
                violations=tuple(found[i]),
                payload=mass,
                fill=mass / capacity_mass,
                energy=float(energy[i]),
                net_energy=float(net[i]),
                energy_per_tonne=float(energy[i]) / (mass / 1000.0) if mass > 0 else None,
                peak_hoist_force=float(peak_hoist[i]),
                peak_crowd_force=float(peak_crowd[i]),
                duration=(n - 1) * p.dt,
                series=series,
            )
        )
    return ScoreResult(candidates=scores, ranking=rank(scores, objective), objective=objective)


def _tip_velocity(
    psi: FloatArray, r: FloatArray, psi_d: FloatArray, r_d: FloatArray, dipper_length: float
) -> FloatArray:
    v = tip_velocity(
        torch.from_numpy(psi),
        torch.from_numpy(r),
        torch.from_numpy(psi_d),
        torch.from_numpy(r_d),
        dipper_length,
    )
    out: FloatArray = v.numpy()
    return out

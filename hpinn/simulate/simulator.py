"""Synthetic dig cycles: trajectory -> kinematics -> depth -> load -> resistance -> motor forces.

One module (over 400 lines): the configuration, the block pipeline below and its result are one
procedure whose stages already live elsewhere (`scene`, `trajectory`, the hidden law).

For each cycle (vectorised over a block of cycles, torch float64):

1. draw a pile surface and the path's end points (`hpinn.simulate.scene`), fit the sextic tip
   path of Eq. 16 (`hpinn.simulate.trajectory`);
2. sample it at t = 0, Δt, …, T and map it to the joints with the inverse kinematics
   (`physics.kinematics.joints_from_tip`); velocities and accelerations are exact derivatives
   of that map (automatic differentiation in t, no finite differences);
3. depth below the pile surface, d = max(0, y_s(x) − y);
4. tangential resistance F_t (`physics.soil.mckyes_resistance`, at the tip speed |ṗ|);
5. loaded mass m_t and its rate ṁ_t from the swept volume (`physics.loading`);
6. the hidden normal resistance F_n (`hpinn.simulate._hidden`);
7. hoist and crowd forces from the inverse dynamics with the growing load
   (`physics.dynamics.motor_forces_from_motion`);
8. the feasibility check (`hpinn.simulate.feasibility`): a draw that leaves the workspace,
   slackens the rope or exceeds a drive limit of the shovel is rejected and resampled;
9. noise (conventions §4) on positions, velocities, accelerations and motor forces.

With ``SimulationConfig.field`` (the ``field`` scenario, `hpinn.simulate.field`), steps 4, 5
and 7 gain what the classical method does not model: material varying along the face and
fragments in F_t, a fill law with spillage and bulking, drive friction in the motor forces,
and a sensor lag of the measured motor forces (before the noise; the clean truth is unlagged).

With ``SimulationConfig.trajectory_family="crowd-first"`` step 1 draws the minimum-jerk paths of
`hpinn.simulate.families` instead, each cycle with a duration of its own (its samples stop
there; the checks of step 8 see only them); with ``normal_law="lip-bearing"`` step 6 is that
module's F_n law, which is not proportional to F_t.

Determinism: candidates are drawn in blocks of `BLOCK` cycles, block k from its own generator
seeded by (seed, k); the dataset is the first ``n_cycles`` feasible candidates in order. The
same seed therefore gives the same cycles (and the same file bytes) whatever else changes, a
smaller run is a prefix of a larger one, and the clean cycles are the same at every noise
level (the noise has its own generator).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Final, NamedTuple

import numpy as np
import torch
from torch import Tensor

import hpinn
from hpinn.data import Dataset, DatasetMeta, make_split
from hpinn.physics import loading
from hpinn.physics.config import MaterialConfig, ShovelConfig
from hpinn.physics.dynamics import ShovelMasses, motor_forces_from_motion
from hpinn.physics.kinematics import bail_point, joints_from_tip, rope_angle
from hpinn.physics.soil import mckyes_forces_at, mckyes_resistance
from hpinn.simulate import _hidden
from hpinn.simulate import families as _families
from hpinn.simulate import field as _field
from hpinn.simulate.feasibility import DriveReport, check_cycles
from hpinn.simulate.noise import NOISY_COLUMNS, apply_noise
from hpinn.simulate.scene import PileSurface, SceneConfig, draw_piles, reach
from hpinn.simulate.trajectory import TipTrajectory, fit_sextic

__all__ = [
    "BLOCK",
    "GENERATOR_VERSION",
    "SimulationConfig",
    "SimulationError",
    "SimulationResult",
    "block_generator",
    "simulate",
    "simulate_block",
]

#: Recorded in every dataset's metadata; bump when the simulator's output changes.
GENERATOR_VERSION: Final = f"hpinn.simulate {hpinn.__version__}"
#: Candidates drawn per block (fixes the random streams; see the module docstring).
BLOCK: Final = 256
_DTYPE: Final = torch.float64


class SimulationError(RuntimeError):
    """No feasible cycles could be drawn (the message lists the limits that rejected them)."""


@dataclass(frozen=True)
class SimulationConfig:
    """Everything that determines a synthetic dataset.

    Attributes:
        shovel: the shovel (geometry, masses, drive limits).
        material: the dug material.
        n_cycles: number of cycles (≥ 1).
        duration: T, duration of a cycle (s); the paper's 12 s by default. A whole multiple
            of ``dt``.
        dt: sampling interval Δt (s); the paper's 0.1 s.
        noise: noise amplitude a as a fraction in [0, 1) (0.10 = ±10 %, conventions §4).
        seed: seed of every random draw.
        test_fraction: share of cycles in the recorded test split (paper: 200 of 1000).
        scene: ranges of the random scenes and paths.
        max_candidates_per_cycle: give up (SimulationError) when more than this many
            candidates per requested cycle (plus one block) have been rejected.
        field: the field effects (`hpinn.simulate.field.FieldEffects`; the ``field``
            scenario), or None for the classical physics.
        trajectory_family: ``"sextic"`` (Eq. 16, every cycle ``duration`` long; default) or
            ``"crowd-first"`` (`hpinn.simulate.families`: minimum-jerk paths through a
            crowd-first and a hoist-dominant via point, each cycle a duration of its own of at
            most ``duration``).
        normal_law: the hidden F_n law, ``"fill-compaction"`` (`hpinn.simulate._hidden`;
            default) or ``"lip-bearing"`` (`hpinn.simulate.families`, not proportional to F_t).
        crowd_first: the ranges of the ``crowd-first`` family (unused by ``sextic``).
    """

    shovel: ShovelConfig
    material: MaterialConfig
    n_cycles: int = 1000
    duration: float = 12.0
    dt: float = 0.1
    noise: float = 0.0
    seed: int = 0
    test_fraction: float = 0.2
    scene: SceneConfig = field(default_factory=SceneConfig)
    max_candidates_per_cycle: int = 50
    field: _field.FieldEffects | None = None
    trajectory_family: str = "sextic"
    normal_law: str = "fill-compaction"
    crowd_first: _families.CrowdFirstConfig = dataclasses.field(
        default_factory=_families.CrowdFirstConfig
    )

    def __post_init__(self) -> None:
        if self.trajectory_family not in _families.TRAJECTORY_FAMILIES:
            raise ValueError(
                f"SimulationConfig.trajectory_family: unknown {self.trajectory_family!r}; "
                f"choose one of {', '.join(_families.TRAJECTORY_FAMILIES)}"
            )
        if self.normal_law not in _families.NORMAL_LAWS:
            raise ValueError(
                f"SimulationConfig.normal_law: unknown {self.normal_law!r}; "
                f"choose one of {', '.join(_families.NORMAL_LAWS)}"
            )
        if self.n_cycles < 1:
            raise ValueError(f"SimulationConfig.n_cycles must be >= 1, got {self.n_cycles}")
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"SimulationConfig.dt must be > 0 s, got {self.dt}")
        if not (math.isfinite(self.duration) and self.duration > 0):
            raise ValueError(f"SimulationConfig.duration must be > 0 s, got {self.duration}")
        steps = round(self.duration / self.dt)
        if abs(steps * self.dt - self.duration) > 1e-9 * self.duration:
            raise ValueError(
                f"SimulationConfig.duration ({self.duration} s) must be a whole multiple of dt "
                f"({self.dt} s)"
            )
        if steps < 2:
            raise ValueError(
                "SimulationConfig: a cycle needs at least 3 samples (duration/dt >= 2)"
            )
        if not 0.0 <= self.noise < 1.0:
            raise ValueError(
                f"SimulationConfig.noise is a fraction in [0, 1) (0.10 = ±10 %), got {self.noise}"
            )
        if not 0.0 < self.test_fraction < 1.0:
            raise ValueError(
                f"SimulationConfig.test_fraction must lie in (0, 1), got {self.test_fraction}"
            )
        if self.max_candidates_per_cycle < 1:
            raise ValueError("SimulationConfig.max_candidates_per_cycle must be >= 1")

    @property
    def n_samples(self) -> int:
        """Samples per cycle, T/Δt + 1 (both ends included)."""
        return round(self.duration / self.dt) + 1


class CycleBlock(NamedTuple):
    """Clean simulated channels of a block of candidate cycles, each ``(B, T)`` float64 (SI).

    ``feasible`` (``(B,)`` bool) marks the candidates that passed every check; ``report``
    says which checks the others failed and the peak drive values of the feasible ones;
    ``pile`` holds the candidates' pile surfaces; ``samples`` (``(B,)`` int64) is each
    cycle's own number of samples (the ``crowd-first`` family: samples after it hold the
    cycle's last motion at rest and are not part of the cycle; ``sextic``: all ``T``).
    """

    t: Tensor
    x: Tensor
    y: Tensor
    psi: Tensor
    r: Tensor
    psi_dot: Tensor
    r_dot: Tensor
    psi_ddot: Tensor
    r_ddot: Tensor
    depth: Tensor
    surface_y: Tensor
    speed: Tensor
    tangential_resistance: Tensor
    normal_resistance: Tensor
    loaded_mass: Tensor
    loaded_mass_rate: Tensor
    hoist_force: Tensor
    crowd_force: Tensor
    rope_speed: Tensor
    rope_accel: Tensor
    feasible: Tensor
    report: DriveReport
    pile: PileSurface
    samples: Tensor


@dataclass(frozen=True)
class SimulationResult:
    """A simulated dataset and how it was drawn.

    Attributes:
        dataset: the validated dataset (metadata with shovel, material, dt, noise, seed,
            generator version and the train/test split).
        candidates: cycles drawn until ``n_cycles`` were feasible.
        resamples: infeasible draws that were replaced (``candidates − n_cycles``).
        report: rejections per check and the peak drive values of the kept cycles.
        elapsed_s: wall-clock time of the simulation (s).
    """

    dataset: Dataset
    candidates: int
    resamples: int
    report: DriveReport
    elapsed_s: float

    @property
    def resample_rate(self) -> float:
        """Share of drawn candidates that were rejected."""
        return self.resamples / self.candidates


def block_generator(seed: int, stream: int, block: int) -> torch.Generator:
    """The generator of random stream ``stream`` (0: scenes and paths, 1: noise), block ``block``.

    Seeded from numpy's SeedSequence([seed, stream, block]), so streams never overlap.
    """
    state = np.random.SeedSequence([seed, stream, block]).generate_state(2, dtype=np.uint32)
    gen = torch.Generator()
    gen.manual_seed(int(state[0]) << 32 | int(state[1]))
    return gen


def _uniform(bounds: tuple[float, float], n: int, gen: torch.Generator) -> Tensor:
    low, high = bounds
    return low + (high - low) * torch.rand(n, generator=gen, dtype=_DTYPE)


def _derivatives(
    f: Callable[[Tensor], tuple[Tensor, ...]], t: Tensor
) -> tuple[tuple[Tensor, ...], tuple[Tensor, ...], tuple[Tensor, ...]]:
    """Values, first and second time derivatives of an elementwise function of ``t``.

    Each output sample depends on its own time sample only, so the gradient of the sum of an
    output with respect to ``t`` is its elementwise derivative (reverse-mode automatic
    differentiation, twice): exact to rounding, no finite differences.
    """
    s = t.detach().clone().requires_grad_(True)
    values = f(s)
    first = tuple(
        torch.autograd.grad(v.sum(), s, create_graph=True, retain_graph=True)[0] for v in values
    )
    second = tuple(torch.autograd.grad(d.sum(), s, retain_graph=True)[0] for d in first)
    return (
        tuple(v.detach() for v in values),
        tuple(d.detach() for d in first),
        tuple(d.detach() for d in second),
    )


def draw_paths(
    n: int, config: SimulationConfig, gen: torch.Generator
) -> tuple[TipTrajectory, PileSurface]:
    """Draw ``n`` scenes and their sextic tip paths (see `hpinn.simulate.scene`)."""
    scene, shovel = config.scene, config.shovel
    length = reach(shovel)
    piles = draw_piles(n, scene, shovel, gen)
    start = torch.stack([piles.toe_x, piles.floor_y.expand(n)], dim=-1)
    end_x = piles.crest_x + _uniform(scene.crest_overshoot, n, gen) * length
    end = torch.stack([end_x, piles.height_at(end_x)], dim=-1)
    via_time = _uniform(scene.via_time, n, gen)
    chord = start + via_time.unsqueeze(-1) * (end - start)
    headroom = chord[:, 1] - piles.floor_y
    sag = torch.minimum(_uniform(scene.via_sag, n, gen) * length, 0.8 * headroom)
    via = torch.stack([chord[:, 0], chord[:, 1] - sag], dim=-1)
    mean_speed = torch.linalg.vector_norm(end - start, dim=-1) / config.duration
    exit_speed = _uniform(scene.exit_speed, n, gen) * mean_speed
    exit_angle = torch.deg2rad(_uniform(scene.exit_angle_deg, n, gen))
    end_velocity = exit_speed.unsqueeze(-1) * torch.stack(
        [torch.cos(exit_angle), torch.sin(exit_angle)], dim=-1
    )
    path = fit_sextic(start, end, end_velocity, via, via_time, config.duration)
    return path, piles


def simulate_block(config: SimulationConfig, gen: torch.Generator, n: int = BLOCK) -> CycleBlock:
    """Simulate ``n`` candidate cycles (clean, float64) and check their feasibility."""
    shovel, material = config.shovel, config.material
    path: _families.TipPath
    if config.trajectory_family == "crowd-first":
        path, piles, samples = _families.draw_crowd_first(
            n, config.scene, config.crowd_first, shovel, config.duration, config.dt, gen
        )
    else:
        path, piles = draw_paths(n, config, gen)
        samples = torch.full((n,), config.n_samples, dtype=torch.int64)
    t = (torch.arange(config.n_samples, dtype=_DTYPE) * config.dt).expand(n, -1).contiguous()
    sheave = torch.tensor([shovel.sheave_x, shovel.sheave_y], dtype=_DTYPE)
    length_d = shovel.dipper_length

    def chain(s: Tensor) -> tuple[Tensor, ...]:
        p = path.position(s)
        joints = joints_from_tip(p[..., 0], p[..., 1], length_d)
        rope = torch.linalg.vector_norm(sheave - bail_point(joints.psi, joints.r), dim=-1)
        return p[..., 0], p[..., 1], joints.psi, joints.r, rope

    (x, y, psi, r, _), (xd, yd, psi_d, r_d, rope_d), (_, _, psi_dd, r_dd, rope_dd) = _derivatives(
        chain, t
    )
    speed = torch.sqrt(xd * xd + yd * yd)
    surface = piles.height_at(x)
    depth = torch.clamp(surface - y, min=0.0)
    mck = mckyes_resistance(depth, speed, material, shovel.dipper_width, gravity=shovel.gravity)
    f_t = mck.total
    density: float | Tensor = material.density
    fill_density: float | Tensor = material.density
    capacity: float | Tensor = shovel.dipper_capacity
    fx = config.field
    if fx is not None:  # field scenario: hpinn.simulate.field, items 1 and 2
        length = reach(shovel)
        varied = _field.material_along_face(x, material, fx, length, gen)
        f_t = mckyes_forces_at(
            mck.failure_angle, depth, speed, varied, shovel.dipper_width, gravity=shovel.gravity
        ).total * _field.fragments(x, fx, length, gen)
        in_pile = (depth > 0).to(_DTYPE)
        density = (varied.density * in_pile).sum(1, keepdim=True) / in_pile.sum(
            1, keepdim=True
        ).clamp(min=1.0)
        eff = _uniform(fx.fill_efficiency, n, gen).unsqueeze(-1)
        bulk = _uniform(fx.bulking, n, gen).unsqueeze(-1)
        fill_density = eff * density
        capacity = shovel.dipper_capacity / (eff * bulk)
    load = loading.loaded_mass(
        depth,
        speed,
        config.dt,
        width=shovel.dipper_width,
        density=fill_density,
        capacity=capacity,
    )
    m_t, m_t_dot = load.mass, load.rate
    if config.normal_law == "lip-bearing":
        f_n = _families.lip_bearing_normal_resistance(
            depth,
            speed,
            m_t,
            material=material,
            density=fill_density,
            capacity=capacity,
            dipper_width=shovel.dipper_width,
            dipper_length=length_d,
            gravity=shovel.gravity,
        )
    else:
        f_n = _hidden.normal_resistance(
            f_t,
            depth,
            m_t,
            dt=config.dt,
            density=fill_density,
            capacity=capacity,
            dipper_width=shovel.dipper_width,
            dipper_length=length_d,
            gravity=shovel.gravity,
        )
    q = torch.stack([psi, r], dim=-1)
    qd = torch.stack([psi_d, r_d], dim=-1)
    qdd = torch.stack([psi_dd, r_dd], dim=-1)

    # Geometry first: the motor-force inversion is singular where the rope is parallel to the
    # handle, so rows that fail the geometric checks get a harmless stand-in motion.
    sin_rope = torch.sin(rope_angle(psi, r, shovel.sheave_x, shovel.sheave_y))
    geometry_ok = (sin_rope.abs() > 1e-3).all(dim=1) & (r > 0).all(dim=1)
    safe = geometry_ok.nonzero().flatten()
    hoist = torch.full_like(t, math.nan)
    crowd = torch.full_like(t, math.nan)
    if safe.numel():
        masses = ShovelMasses.from_config(shovel, loaded_mass=m_t[safe])
        forces = motor_forces_from_motion(
            q[safe],
            qd[safe],
            qdd[safe],
            masses,
            (shovel.sheave_x, shovel.sheave_y),
            f_t[safe],
            f_n[safe],
            m_t_dot[safe],
        )
        hoist[safe] = forces.hoist
        crowd[safe] = forces.crowd
    if fx is not None:  # item 3: drive and mechanism friction (hoisting shortens the rope)
        f0_h = fx.friction_coulomb * (
            shovel.hoist_force_max or float(hoist.nan_to_num().abs().max())
        )
        f0_c = fx.friction_coulomb * (
            shovel.crowd_force_max or float(crowd.nan_to_num().abs().max())
        )
        hoist = hoist + _field.drive_friction(hoist, -rope_d, f0_h, fx)
        crowd = crowd + _field.drive_friction(crowd, r_d, f0_c, fx)
    # the checks see each cycle's own samples only (held after its end: no new extreme)
    last = (samples - 1).unsqueeze(-1)
    within = torch.arange(config.n_samples).unsqueeze(0) <= last

    def own(v: Tensor) -> Tensor:
        return torch.where(within, v, torch.gather(v, 1, last))

    feasible, report = check_cycles(
        shovel=shovel,
        scene=config.scene,
        x=own(x),
        x_dot=own(xd),
        y=own(y),
        floor_y=float(piles.floor_y),
        r=own(r),
        sin_rope_angle=own(sin_rope),
        hoist_force=own(hoist),
        crowd_force=own(crowd),
        hoist_speed=own(rope_d),
        crowd_speed=own(r_d),
        hoist_accel=own(rope_dd),
        crowd_accel=own(r_dd),
        geometry_ok=geometry_ok,
    )
    return CycleBlock(
        t=t,
        x=x,
        y=y,
        psi=psi,
        r=r,
        psi_dot=psi_d,
        r_dot=r_d,
        psi_ddot=psi_dd,
        r_ddot=r_dd,
        depth=depth,
        surface_y=surface,
        speed=speed,
        tangential_resistance=f_t,
        normal_resistance=f_n,
        loaded_mass=m_t,
        loaded_mass_rate=m_t_dot,
        hoist_force=hoist,
        crowd_force=crowd,
        rope_speed=rope_d,
        rope_accel=rope_dd,
        feasible=feasible,
        report=report,
        pile=piles,
        samples=samples,
    )


_SAVED: Final = (
    "t",
    "psi",
    "r",
    "psi_dot",
    "r_dot",
    "psi_ddot",
    "r_ddot",
    "depth",
    "hoist_force",
    "crowd_force",
    "tangential_resistance",
    "normal_resistance",
    "loaded_mass",
)


def simulate(
    config: SimulationConfig,
    progress: Callable[[int, int], None] | None = None,
    *,
    threads: int | None = 1,
) -> SimulationResult:
    """Simulate a dataset of ``config.n_cycles`` feasible cycles.

    Args:
        config: the `SimulationConfig`.
        progress: called as ``progress(done, total)`` after each block of candidates.
        threads: torch intra-op threads while simulating (the caller's setting is restored
            afterwards); None leaves torch's setting alone. The default 1 is the fastest: the
            simulator runs many small tensor operations (1000 WK-55 cycles: 2-3 s on one
            thread, 10-40 s on two threads of the busy 2-core build machine). The result does
            not depend on it.

    Raises:
        SimulationError: the feasible cycles are too rare (more than
            ``max_candidates_per_cycle`` candidates per cycle rejected); the message gives the
            rejections per drive limit.
    """
    if threads is None:
        return _simulate(config, progress)
    if threads < 1:
        raise ValueError(f"simulate: threads must be >= 1 or None, got {threads}")
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        return _simulate(config, progress)
    finally:
        torch.set_num_threads(before)


def _simulate(
    config: SimulationConfig, progress: Callable[[int, int], None] | None
) -> SimulationResult:
    start_time = time.perf_counter()
    kept: dict[str, list[Tensor]] = {name: [] for name in _SAVED}
    kept_samples: list[Tensor] = []
    have = 0
    candidates = 0
    reports: list[DriveReport] = []
    budget = config.max_candidates_per_cycle * config.n_cycles + BLOCK
    block = 0
    while have < config.n_cycles:
        if candidates >= budget:
            total = DriveReport.merge(reports)
            raise SimulationError(
                f"only {have} of {config.n_cycles} cycles feasible after {candidates} "
                f"candidates for shovel {config.shovel.name!r}; rejections: "
                f"{total.describe_rejections()}. Relax the scene ranges (SceneConfig) or the "
                "duration, or check the shovel's drive limits"
            )
        out = simulate_block(config, block_generator(config.seed, 0, block))
        block += 1
        index = out.feasible.nonzero().flatten()
        need = config.n_cycles - have
        if index.numel() >= need:
            last = int(index[need - 1])  # candidates after the last one used are not counted
            index = index[:need]
            candidates += last + 1
            reports.append(out.report.restricted(last + 1))
        else:
            candidates += BLOCK
            reports.append(out.report)
        for name in _SAVED:
            kept[name].append(getattr(out, name)[index])
        kept_samples.append(out.samples[index])
        have += int(index.numel())
        if progress is not None:
            progress(have, config.n_cycles)
    clean = {name: torch.cat(parts)[: config.n_cycles] for name, parts in kept.items()}
    measured = {name: clean[name] for name in NOISY_COLUMNS}
    if config.field is not None and config.field.sensor_lag > 0:  # field item 4: sensor lag
        for name in ("hoist_force", "crowd_force"):
            measured[name] = _field.first_order_lag(clean[name], config.dt, config.field.sensor_lag)
    noisy = apply_noise(measured, config.noise, block_generator(config.seed, 1, 0))
    n = config.n_cycles
    lengths = torch.cat(kept_samples)[:n]
    within = torch.arange(config.n_samples).unsqueeze(0) < lengths.unsqueeze(-1)  # (n, T)
    columns: dict[str, np.ndarray] = {
        "cycle_id": np.repeat(np.arange(n, dtype=np.int64), lengths.numpy())
    }
    for name in _SAVED:
        source = noisy[name] if name in noisy else clean[name]
        columns[name] = source[within].numpy()
    columns["hoist_force_clean"] = clean["hoist_force"][within].numpy()
    columns["crowd_force_clean"] = clean["crowd_force"][within].numpy()
    report = DriveReport.merge(reports)
    ids = [str(i) for i in range(n)]
    meta = DatasetMeta(
        shovel=config.shovel,
        material=config.material,
        dt=config.dt,
        noise=config.noise,
        seed=config.seed,
        generator_version=GENERATOR_VERSION,
        split=make_split(ids, config.test_fraction, config.seed),
        extra={
            "duration": config.duration,
            "n_cycles": n,
            "scene": config.scene.to_dict(),
            "candidates": candidates,
            "resamples": candidates - n,
            "hidden_normal_law": (
                "hpinn.simulate.families lip-bearing v1"
                if config.normal_law == "lip-bearing"
                else "hpinn.simulate._hidden v1"
            ),
            # the second family's keys only where chosen: the default files keep their bytes
            **(
                {}
                if config.trajectory_family == "sextic"
                else {
                    "trajectory_family": config.trajectory_family,
                    "crowd_first": config.crowd_first.to_dict(),
                }
            ),
            **({} if config.normal_law == "fill-compaction" else {"normal_law": config.normal_law}),
            **(
                {}
                if config.field is None
                else {"scenario": "field", "field": config.field.to_dict()}
            ),
        },
    )
    dataset = Dataset.from_frame(columns, meta, source="<simulator>")
    return SimulationResult(
        dataset=dataset,
        candidates=candidates,
        resamples=candidates - n,
        report=report,
        elapsed_s=time.perf_counter() - start_time,
    )
